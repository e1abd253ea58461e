//! Condition adaptors (`build_condition_adapter` in `rdt_runner.py`): project language (4096),
//! image (1152) and state (128 values ++ 128 mask) tokens into the hidden size.

use candle_core::Tensor;

use super::config::AdaptorKind;
use super::error::Result;
use super::linear::Linear;
use crate::kernels::{Act, Gemm};
use crate::weights::VarPath;

/// `nn.Linear`, or `nn.Sequential(Linear, GELU(tanh), Linear, ...)` with Linear at indices 0, 2, 4...
#[derive(Debug, Clone)]
pub struct Adaptor {
    layers: Vec<Linear>,
}

impl Adaptor {
    /// Loads the adaptor under `vp` (e.g. `img_adaptor`).
    pub fn new(
        vp: &VarPath,
        kind: AdaptorKind,
        in_dim: usize,
        out_dim: usize,
        gemm: Gemm,
    ) -> Result<Adaptor> {
        let layers = match kind {
            AdaptorKind::Linear => vec![Linear::new(vp, in_dim, out_dim, true, gemm)?],
            AdaptorKind::MlpGelu(n) => (0..n)
                .map(|i| {
                    let d_in = if i == 0 { in_dim } else { out_dim };
                    Linear::new(&vp.pp(2 * i), d_in, out_dim, true, gemm)
                })
                .collect::<Result<_>>()?,
        };
        Ok(Adaptor { layers })
    }

    /// Applies the adaptor to the last dimension of `x`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // GELU follows every layer but the last: fuse it into the layer before it.
        let last = self.layers.len() - 1;
        let mut y = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            let act = if i < last { Act::Gelu } else { Act::Identity };
            y = l.forward_fused(&y, act, None)?;
        }
        Ok(y)
    }
}
