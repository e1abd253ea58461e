//! Real-time chunking (Black, Galliker, Levine 2025) for RDT's sampler: the new chunk is
//! inpainted so that it continues what the robot is already executing.
//!
//! The robot sends the actions it will still execute (the committed prefix: the first `d` ticks,
//! which run before the reply can arrive, then the rest of its queue). Every DPM-Solver++ step
//! moves the network's x0 prediction towards that target with RTC's soft mask `W`: 1 on the
//! committed steps, decaying exponentially over the rest of the overlap, 0 after it. RDT predicts
//! x0 (`prediction_type = sample`), so the guidance acts on the prediction before the solver
//! step. Two forms: with the identity Jacobian (`J = I`) it is `x0 + W (Y - x0)`, a few
//! element-wise operations per step; with the true Jacobian `J = d x0 / d x_t` it is
//! `x0 + J^T (W (Y - x0))`, one backward pass through the network per step ([`VjpGuide`]).

use candle_core::{Device, Tensor};

use super::error::Result;

/// RTC's soft mask over a chunk of `horizon` steps for `committed` frozen steps and a target
/// that ends at step `overlap`: 1 for `i < committed`; `c (e^c - 1) / (e - 1)` with
/// `c = (overlap - i) / (overlap - committed + 1)` for `committed <= i < overlap`; 0 after.
pub fn soft_mask(horizon: usize, committed: usize, overlap: usize) -> Vec<f32> {
    let overlap = overlap.min(horizon);
    let e = std::f32::consts::E;
    (0..horizon)
        .map(|i| {
            if i < committed {
                1.0
            } else if i < overlap {
                let c = (overlap - i) as f32 / (overlap - committed + 1) as f32;
                c * (c.exp() - 1.0) / (e - 1.0)
            } else {
                0.0
            }
        })
        .collect()
}

/// The guidance form `[model] rtc_guidance` selects.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GuidanceForm {
    /// `x0 + W (Y - x0)`.
    #[default]
    Identity,
    /// `x0 + J^T (W (Y - x0))` through a differentiable forward.
    Vjp,
}

/// The vector-Jacobian form's x0: the fused inference layers have no backward pass, so a
/// differentiable forward of the same network computes the prediction and its gradient.
pub trait VjpGuide {
    /// `x0 + J^T (W (Y - x0))` at noisy actions `x_t` (B, horizon, action_dim) and training
    /// timestep `t`, `J = d x0 / d x_t`.
    fn guided_x0(&self, x_t: &Tensor, t: usize, guidance: &Guidance) -> Result<Tensor>;
}

/// What a batch's chunks should continue, per item (items without a prefix have zero weights).
#[derive(Debug, Clone)]
pub struct Guidance {
    /// (B, horizon, action_dim): the prefix the robot will execute, zeros after it.
    pub target: Tensor,
    /// (B, horizon, 1): the soft mask of each item.
    pub weights: Tensor,
}

/// One batch item's prefix for [`Guidance::new`].
#[derive(Debug, Clone, Copy)]
pub struct PrefixTarget<'a> {
    /// `steps x action_dim` row-major, step `j` being the action of tick `j`.
    pub values: &'a [f32],
    pub steps: usize,
    pub committed: usize,
}

impl Guidance {
    /// The batch's target and soft masks; `None` items are not guided. A prefix longer than the
    /// horizon is cut to it.
    pub fn new(
        items: &[Option<PrefixTarget<'_>>],
        horizon: usize,
        action_dim: usize,
        device: &Device,
    ) -> Result<Guidance> {
        let b = items.len();
        let mut target = vec![0f32; b * horizon * action_dim];
        let mut weights = vec![0f32; b * horizon];
        for (i, item) in items.iter().enumerate() {
            let Some(p) = item else { continue };
            let steps = p.steps.min(horizon);
            let n = steps * action_dim;
            let at = i * horizon * action_dim;
            target[at..at + n].copy_from_slice(&p.values[..n]);
            weights[i * horizon..(i + 1) * horizon].copy_from_slice(&soft_mask(
                horizon,
                p.committed,
                steps,
            ));
        }
        Ok(Guidance {
            target: Tensor::from_vec(target, (b, horizon, action_dim), device)?,
            weights: Tensor::from_vec(weights, (b, horizon, 1), device)?,
        })
    }

    /// The identity-Jacobian guidance on an x0 prediction: `x0 + W (Y - x0)`.
    pub fn identity(&self, x0: &Tensor) -> Result<Tensor> {
        Ok((x0 + self.residual(x0)?)?)
    }

    /// `W (Y - x0)`: what the guidance pulls towards, in `x0`'s dtype.
    pub fn residual(&self, x0: &Tensor) -> candle_core::Result<Tensor> {
        let dt = x0.dtype();
        let y = self.target.to_dtype(dt)?;
        let w = self.weights.to_dtype(dt)?;
        (y - x0)?.broadcast_mul(&w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn soft_mask_is_one_on_the_committed_steps_decays_and_ends_at_the_overlap() {
        let w = soft_mask(10, 3, 7);
        assert_eq!(&w[..3], &[1.0, 1.0, 1.0]);
        assert!(w[3] < 1.0 && w[3] > w[4] && w[4] > w[5] && w[5] > w[6] && w[6] > 0.0);
        assert_eq!(&w[7..], &[0.0, 0.0, 0.0]);
        // The paper's form at i = d: c = (n - d) / (n - d + 1).
        let c = 4.0f32 / 5.0;
        assert!((w[3] - c * (c.exp() - 1.0) / (std::f32::consts::E - 1.0)).abs() < 1e-6);
    }

    #[test]
    fn identity_guidance_pins_the_committed_steps_and_leaves_the_rest() {
        let dev = Device::Cpu;
        let values = [5f32, 5.0, 7.0, 7.0];
        let g = Guidance::new(
            &[
                Some(PrefixTarget {
                    values: &values,
                    steps: 2,
                    committed: 1,
                }),
                None,
            ],
            3,
            2,
            &dev,
        )
        .unwrap();
        let x0 = Tensor::zeros((2, 3, 2), candle_core::DType::F32, &dev).unwrap();
        let out = g.identity(&x0).unwrap().to_vec3::<f32>().unwrap();
        assert_eq!(out[0][0], vec![5.0, 5.0]);
        assert!(out[0][1][0] > 0.0 && out[0][1][0] < 7.0);
        assert_eq!(out[0][2], vec![0.0, 0.0]);
        assert_eq!(out[1], vec![vec![0.0; 2]; 3]);
    }
}
