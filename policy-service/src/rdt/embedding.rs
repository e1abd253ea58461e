//! Timestep / control-frequency embedders and the sin-cos construction of the position tables.
//!
//! The embedders are GLIDE style: a 256-dim sinusoid ordered `[cos, sin]`, then
//! Linear-SiLU-Linear. The position tables are MAE style, ordered `[sin, cos]`; in a checkpoint
//! they are trained parameters, so the construction here is used only for random weights.

use candle_core::{DType, Device, Tensor};

use super::config::{PosEntry, PosSize, RdtConfig};
use super::error::Result;
use super::linear::Linear;
use crate::kernels::Gemm;
use crate::weights::VarPath;

/// Width of the sinusoid fed to the embedder MLP.
pub const FREQ_EMBED_DIM: usize = 256;
const MAX_PERIOD: f64 = 10000.0;

/// `TimestepEmbedder`: scalar (diffusion step or control frequency in Hz) -> hidden vector.
#[derive(Debug, Clone)]
pub struct TimestepEmbedder {
    fc1: Linear,
    fc2: Linear,
}

impl TimestepEmbedder {
    /// Loads `mlp.0` (256 -> H) and `mlp.2` (H -> H) under `vp`.
    pub fn new(vp: &VarPath, hidden: usize, gemm: Gemm) -> Result<TimestepEmbedder> {
        Ok(TimestepEmbedder {
            fc1: Linear::new(&vp.pp("mlp.0"), FREQ_EMBED_DIM, hidden, true, gemm)?,
            fc2: Linear::new(&vp.pp("mlp.2"), hidden, hidden, true, gemm)?,
        })
    }

    /// Embeds `t` of shape (N,) (any float dtype) into (N, H).
    pub fn forward(&self, t: &Tensor) -> Result<Tensor> {
        let values = t.to_dtype(DType::F32)?.to_vec1::<f32>()?;
        let emb = timestep_sinusoid(&values, t.device())?.to_dtype(self.fc1.dtype())?;
        let h = self.fc1.forward(&emb)?.silu()?;
        self.fc2.forward(&h)
    }
}

/// `[cos(t * f_i), sin(t * f_i)]` with f_i = exp(-ln(10000) * i / 128), computed in f32 step by
/// step as torch does, so large t (999) rounds the same way.
pub fn timestep_sinusoid(t: &[f32], device: &Device) -> Result<Tensor> {
    let half = FREQ_EMBED_DIM / 2;
    let c = -(MAX_PERIOD.ln()) as f32;
    let freqs: Vec<f32> = (0..half)
        .map(|i| ((c * i as f32) / half as f32).exp())
        .collect();
    let mut out = Vec::with_capacity(t.len() * FREQ_EMBED_DIM);
    for &tv in t {
        out.extend(freqs.iter().map(|f| (tv * f).cos()));
        out.extend(freqs.iter().map(|f| (tv * f).sin()));
    }
    Ok(Tensor::from_vec(out, (t.len(), FREQ_EMBED_DIM), device)?)
}

/// MAE's `get_1d_sincos_pos_embed_from_grid`: rows `[sin(p w), cos(p w)]`, w_i = 10000^(-i/(D/2)).
fn sincos_1d(dim: usize, pos: f64, out: &mut [f64]) {
    let half = dim / 2;
    for i in 0..half {
        let omega = 1.0 / MAX_PERIOD.powf(i as f64 / (dim as f64 / 2.0));
        let a = pos * omega;
        out[i] += a.sin();
        out[half + i] += a.cos();
    }
}

/// `get_nd_sincos_pos_embed_from_grid` for one token at `coords` of a grid whose axes of size <= 1
/// get no embedding; the width is split evenly (and made even) among the other axes.
fn sincos_nd(dim: usize, sizes: &[usize], coords: &[usize], out: &mut [f64]) {
    let valid = sizes.iter().filter(|&&s| s > 1).count();
    if valid == 0 {
        // The official code divides by zero here; such a grid has nothing to embed.
        return;
    }
    let mut each = dim / valid;
    if !each.is_multiple_of(2) {
        each -= 1;
    }
    let mut v = 0;
    for (axis, &size) in sizes.iter().enumerate() {
        if size <= 1 {
            continue;
        }
        sincos_1d(
            each,
            coords[axis] as f64,
            &mut out[v * each..(v + 1) * each],
        );
        v += 1;
    }
}

/// `get_multimodal_cond_pos_embed`: rows for each `(modality, size)` entry in order. With
/// `embed_modality` the first half of each row encodes the modality index and the second half
/// the position inside it. Negative sizes (and negative grid axes) give tokens with no positional
/// variation along them.
pub fn multimodal_pos_embed(dim: usize, entries: &[PosEntry], embed_modality: bool) -> Vec<f64> {
    let pos_dim = if embed_modality { dim / 2 } else { dim };
    let mut rows: Vec<f64> = Vec::new();
    for (idx, e) in entries.iter().enumerate() {
        let start = rows.len();
        let n = e.token_count();
        rows.resize(start + n * dim, 0.0);
        let block = &mut rows[start..];
        match &e.size {
            PosSize::Grid(g) => {
                let all: Vec<usize> = g.iter().map(|x| x.unsigned_abs() as usize).collect();
                let embed: Vec<usize> = g
                    .iter()
                    .map(|&x| if x > 0 { x as usize } else { 1 })
                    .collect();
                let mut coords = vec![0usize; all.len()];
                for tok in 0..n {
                    let mut rem = tok;
                    for a in (0..all.len()).rev() {
                        coords[a] = rem % all[a];
                        rem /= all[a];
                    }
                    let row = &mut block[tok * dim..(tok + 1) * dim];
                    sincos_nd(pos_dim, &embed, &coords, &mut row[dim - pos_dim..]);
                }
            }
            PosSize::Len(len) => {
                for tok in 0..n {
                    let p = if *len > 0 { tok as f64 } else { 0.0 };
                    sincos_1d(
                        pos_dim,
                        p,
                        &mut block[tok * dim + dim - pos_dim..(tok + 1) * dim],
                    );
                }
            }
        }
        if embed_modality {
            let mut m = vec![0.0; dim / 2];
            sincos_1d(dim / 2, idx as f64, &mut m);
            for tok in 0..n {
                for (r, mv) in block[tok * dim..tok * dim + dim / 2].iter_mut().zip(&m) {
                    *r += mv;
                }
            }
        }
    }
    rows
}

fn table(rows: Vec<f64>, dim: usize) -> Result<Tensor> {
    let n = rows.len() / dim;
    let v: Vec<f32> = rows.into_iter().map(|x| x as f32).collect();
    Ok(Tensor::from_vec(v, (1, n, dim), &Device::Cpu)?)
}

/// The official initial value of `x_pos_embed`: [timestep, ctrl_freq, state, action x horizon].
pub fn x_pos_embed_init(cfg: &RdtConfig) -> Result<Tensor> {
    let entries = [
        ("timestep", 1),
        ("ctrl_freq", 1),
        ("state", 1),
        ("action", cfg.horizon as i64),
    ]
    .map(|(m, n)| PosEntry {
        modality: m.into(),
        size: PosSize::Len(n),
    });
    table(
        multimodal_pos_embed(cfg.hidden_size, &entries, true),
        cfg.hidden_size,
    )
}

/// The official initial value of a condition position table (`lang_cond_pos_embed` or
/// `img_cond_pos_embed`): from its config, or 1-D sin-cos over `len` tokens without one.
pub fn cond_pos_embed_init(dim: usize, len: usize, config: Option<&[PosEntry]>) -> Result<Tensor> {
    match config {
        Some(entries) => table(multimodal_pos_embed(dim, entries, false), dim),
        None => {
            let mut rows = vec![0.0; len * dim];
            for (p, row) in rows.chunks_mut(dim).enumerate() {
                sincos_1d(dim, p as f64, row);
            }
            table(rows, dim)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timestep_sinusoid_is_cos_then_sin() {
        let e = timestep_sinusoid(&[0.0, 1.0], &Device::Cpu)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert!(e[0][..128].iter().all(|&v| v == 1.0) && e[0][128..].iter().all(|&v| v == 0.0));
        // frequency 0 is exp(0) = 1: cos(1), sin(1).
        assert_eq!(e[1][0], 1f32.cos());
        assert_eq!(e[1][128], 1f32.sin());
    }

    #[test]
    fn lang_rows_are_zeros_then_ones() {
        let e = [PosEntry {
            modality: "lang".into(),
            size: PosSize::Len(-3),
        }];
        let t = cond_pos_embed_init(8, 3, Some(&e))
            .unwrap()
            .to_vec3::<f32>()
            .unwrap();
        for row in &t[0] {
            assert_eq!(row, &vec![0., 0., 0., 0., 1., 1., 1., 1.]);
        }
    }

    #[test]
    fn image_rows_encode_history_and_camera_only() {
        let e = [PosEntry {
            modality: "image".into(),
            size: PosSize::Grid(vec![2, 3, -4]),
        }];
        let t = cond_pos_embed_init(8, 24, Some(&e))
            .unwrap()
            .to_vec3::<f32>()
            .unwrap();
        let rows = &t[0];
        // All 4 patches of one frame share a row; frames differ.
        assert_eq!(rows[0], rows[3]);
        assert_ne!(rows[0], rows[4]);
        // Row of frame (h=1, c=2): first half sincos_4(1), second half sincos_4(2).
        let r = &rows[(3 + 2) * 4];
        let w1 = 1.0 / 10000f64.powf(0.5);
        let want = [
            1f64.sin(),
            w1.sin(),
            1f64.cos(),
            w1.cos(),
            2f64.sin(),
            (2. * w1).sin(),
            2f64.cos(),
            (2. * w1).cos(),
        ];
        for (a, b) in r.iter().zip(want) {
            assert!((*a as f64 - b).abs() < 1e-6);
        }
    }
}
