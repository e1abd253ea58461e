//! Encoders whose weights are designed, not learned: stand-ins for a pretrained SigLIP or T5
//! where none can be downloaded. Each is the official architecture with set weights, named as in
//! an HF checkpoint, so it is saved and loaded (strictly) like any encoder file and runs through
//! the same forward as real weights.
//!
//! - [`pixel_cell_weights`]: every token is the mean colour of a grid of cells over its patch.
//! - [`colour_centroid_weights`]: the same tokens (or zeros, [`CentroidTokens::Only`]), and three
//!   of them carry where the red, green and blue cube is in the image, computed by the tower's
//!   own layers (below).
//! - [`language::instruction_word_weights`]: a T5 encoder whose every token states which task
//!   words (colour, arm, action) the instruction holds.

use super::error::{EncoderError, TensorContext};
use super::siglip::{expected_weights, validate, VisionConfig};
use candle_core::{Device, Tensor};
use candle_nn::Activation;

pub mod language;

/// The tensors of a tower under construction, all zero until set, in HF names and shapes.
struct Params(Vec<(String, Vec<usize>, Vec<f32>)>);

impl Params {
    /// Zero tensors of the given names and shapes (an encoder's `expected_weights`).
    fn zeros(expected: Vec<(String, Vec<usize>)>) -> Self {
        Self(
            expected
                .into_iter()
                .map(|(name, shape)| {
                    let n = shape.iter().product();
                    (name, shape, vec![0f32; n])
                })
                .collect(),
        )
    }

    /// The one tensor whose name ends with `suffix`, and its second dimension (the input width
    /// of a weight matrix, 1 for a vector).
    fn get(&mut self, suffix: &str) -> (&mut [f32], usize) {
        let (_, shape, data) = self
            .0
            .iter_mut()
            .find(|(name, _, _)| name.ends_with(suffix))
            .unwrap_or_else(|| panic!("the encoder shape has a tensor ending {suffix}"));
        (data, shape.get(1).copied().unwrap_or(1))
    }

    /// Adds `v` at `(row, col)` of the weight matrix (or vector, `col` 0) ending with `suffix`.
    fn add(&mut self, suffix: &str, row: usize, col: usize, v: f32) {
        let (data, cols) = self.get(suffix);
        data[row * cols + col] += v;
    }

    /// Sets every layer norm (`layer_norm1`, `layer_norm2`, `post_layernorm`) weight to `w`.
    fn layer_norm_weights(&mut self, w: f32) {
        for (name, _, data) in &mut self.0 {
            if (name.contains("layer_norm") || name.contains("layernorm"))
                && name.ends_with(".weight")
            {
                data.fill(w);
            }
        }
    }

    fn into_tensors(self, what: &'static str) -> Result<Vec<(String, Tensor)>, EncoderError> {
        self.0
            .into_iter()
            .map(|(name, shape, data)| {
                Tensor::from_vec(data, shape, &Device::Cpu)
                    .map(|t| (name, t))
                    .ctx(what)
            })
            .collect()
    }
}

/// Writes into the patch embedding the mean colour of each of `cells` x `cells` cells of a patch:
/// channel `cell * C + c` for pixel channel `c`, cells in row-major order. `neg`, if given, gets
/// minus their sum.
fn embed_cells(p: &mut Params, cfg: &VisionConfig, cells: usize, neg: Option<usize>) {
    let (c, ps) = (cfg.num_channels, cfg.patch_size);
    let side = ps / cells;
    let w = 1.0 / (side * side) as f32;
    let (embed, _) = p.get("patch_embedding.weight");
    for y in 0..ps {
        for x in 0..ps {
            let cell = (y / side) * cells + x / side;
            for ch in 0..c {
                let pixel = (ch * ps + y) * ps + x;
                embed[((cell * c + ch) * c * ps * ps) + pixel] = w;
                if let Some(neg) = neg {
                    embed[neg * c * ps * ps + pixel] = -w;
                }
            }
        }
    }
}

fn check_cells(cfg: &VisionConfig, cells: usize, channels: usize) -> Result<(), EncoderError> {
    let (h, c, p) = (cfg.hidden_size, cfg.num_channels, cfg.patch_size);
    if cells == 0 || !p.is_multiple_of(cells) || channels > h {
        return Err(EncoderError::Config {
            what: "designed tower",
            reason: format!(
                "{cells} x {cells} cells of {c} channels need a patch side ({p}) divisible by {cells} and {channels} of the {h} token channels"
            ),
        });
    }
    Ok(())
}

/// A tower whose features are designed, not learned: each token is the mean colour of every
/// cell of a `cells` x `cells` grid over its patch, plus a constant channel, passed unchanged
/// through the encoder layers (their attention and MLP outputs are zero) to `post_layernorm`.
/// A cube's colour and place stay linearly readable, which a random tower's mixing buries.
pub fn pixel_cell_weights(
    cfg: &VisionConfig,
    cells: usize,
) -> Result<Vec<(String, Tensor)>, EncoderError> {
    validate(cfg)?;
    let h = cfg.hidden_size;
    check_cells(cfg, cells, cells * cells * cfg.num_channels + 1)?;
    let mut p = Params::zeros(expected_weights(cfg));
    embed_cells(&mut p, cfg, cells, None);
    p.add("patch_embedding.bias", h - 1, 0, 1.0);
    p.layer_norm_weights(1.0);
    p.into_tensors("pixel-cell tower")
}

/// The cube colours the centroid tower looks for: a linear score of a pixel's RGB in `[0, 1]`
/// and the score a 4 x 4 px cell's mean must pass to count. The scores are negative on the sim's
/// table (warm wood), arms and sky (greys) under any lighting, since they scale with it, and
/// positive on the cube of their colour only.
const CUBE_COLOURS: [([f32; 3], f32); 3] = [
    ([1.0, -1.2, -0.3], 0.03),
    ([-0.6, 1.0, -0.6], 0.03),
    ([-0.6, -0.6, 1.0], 0.03),
];

/// How steep a cell's colour test is: 1/200 of a score past the threshold is fully counted.
const DETECT_GAIN: f32 = 200.0;
/// The most a cell counts for (its score past the threshold saturates here): the cube's cells
/// weigh alike, and a view full of one colour stays within the last MLP's gate.
const CELL_CAP: f32 = 0.1;
/// Attention temperature on a patch's colour mass: small, so `exp` stays nearly linear.
const MASS_ATTENTION: f32 = 0.2;
/// The weight of the mass against the moments in a summary token (see below).
const SUMMARY_MASS: f32 = 4.0;
/// A mass floor (in mean cell scores per frame) so that an absent cube reads as centroid 0.
const MASS_FLOOR: f32 = 1e-5;
/// The anchor channels' magnitude, which fixes every layer norm's scale (see below).
const ANCHOR: f32 = 1e4;
/// Scale of the summary channels, large enough that they alone set their token's norm.
const SUMMARY_GAIN: f32 = 1e10;
/// Gate of the last MLP: input gain, offset into GELU's linear range, and the gate's depth.
const GATE: (f32, f32, f32) = (20.0, 12.0, 30.0);

/// Token channels of the centroid tower after the `cells` x `cells` x 3 colour channels.
struct Channels {
    base: usize,
    h: usize,
}

impl Channels {
    fn new(cfg: &VisionConfig, cells: usize) -> Self {
        Self {
            base: cells * cells * cfg.num_channels,
            h: cfg.hidden_size,
        }
    }

    /// Patch centre, x and y in `[-1, 1]` of the image.
    fn px(&self) -> usize {
        self.base
    }
    fn py(&self) -> usize {
        self.base + 1
    }
    /// 1 on token `c` (the summary token of colour `c`), 0 elsewhere.
    fn token(&self, c: usize) -> usize {
        self.base + 2 + c
    }
    /// This patch's colour-`c` mass (`f` 0), and its x (1) and y (2) moments about the patch
    /// centre: layer 0's MLP.
    fn patch(&self, c: usize, f: usize) -> usize {
        self.base + 5 + 3 * c + f
    }
    /// The frame's colour-`c` moments about the image centre, x (0) and y (1), and mass (2),
    /// each per patch: layer 1's attention.
    fn frame(&self, c: usize, f: usize) -> usize {
        self.base + 14 + 3 * c + f
    }
    /// Colour `c`'s summary channel `f` (x, y, mass) and its mirror: the last MLP, on summary
    /// token `c` only. Each colour has channels of its own: the DiT's image position embedding
    /// does not tell the patches of a frame apart (`("image", (2, 3, -36))`), so shared channels
    /// would make the three summary tokens indistinguishable to it.
    fn summary(&self, c: usize, f: usize) -> usize {
        self.base + 23 + 3 * c + f
    }
    fn summary_mirror(&self, c: usize, f: usize) -> usize {
        self.base + 32 + 3 * c + f
    }
    fn end(&self) -> usize {
        self.base + 41
    }
    /// Minus the sum of every channel above, so a token's mean is exactly 0.
    fn neg(&self) -> usize {
        self.h - 3
    }
    /// `+ANCHOR` and `-ANCHOR`: they fix each token's norm, so every layer norm is (to 1e-6) a
    /// fixed scale, and the `+ANCHOR` channel stands in for biases (scaled like the rest).
    fn anchor(&self) -> usize {
        self.h - 2
    }
    fn anchor_mirror(&self) -> usize {
        self.h - 1
    }
}

/// A tower that finds the three cubes. Every token is the pixel-cell token (mean colours of
/// `cells` x `cells` cells), except tokens 0, 1 and 2 (the top-left patches, which the square
/// padding of a 4:3 frame fills with grey): they carry the centroid of the red, green and blue
/// cube's pixels in image coordinates (x, y in `[-1, 1]`, compressed by
/// `K / sqrt(K^2 + x^2 + y^2)`, K = 4), each colour in channels of its own (x, y and a mass
/// channel that marks the token's colour), within 0.05 of 0 when that colour is not in view,
/// and the rest of their token at a twentieth of its scale or less. Computed as:
///
/// 1. patch embedding: cell colours; position embedding: the patch centre and token flags;
/// 2. layer 0 MLP: per cell and colour, how far the cell's colour score passes the threshold
///    (ReLU-like GELUs, capped at 0.1), summed into the patch's mass and moments;
/// 3. layer 1 attention, one head per colour: scores proportional to the patch's mass, so the
///    near-uniform weights `1 + b m_j` read out `sum m_j x_j` from the patch centres and the
///    moments from the values, over the whole frame;
/// 4. layer 1 MLP: on token c only (a gate on its flag), the moments and mass of colour c, in
///    colour c's channels, at a gain that makes them dominate that token, so `post_layernorm`
///    divides them by the mass.
///
/// Each layer norm sees two anchor channels of +-1e4 and a channel holding minus the sum of the
/// rest, so it is a fixed scale; the tower needs f32.
///
/// With [`CentroidTokens::Only`], `post_layernorm` keeps the summary channels alone: tokens 0-2
/// carry their centroid and every other token is exactly zero.
pub fn colour_centroid_weights(
    cfg: &VisionConfig,
    cells: usize,
    tokens: CentroidTokens,
) -> Result<Vec<(String, Tensor)>, EncoderError> {
    validate(cfg)?;
    let (h, heads) = (cfg.hidden_size, cfg.num_attention_heads);
    let ch = Channels::new(cfg, cells);
    check_cells(cfg, cells, ch.end() + 3)?;
    let side = cfg.image_size / cfg.patch_size;
    let units = (2 * CUBE_COLOURS.len() * cells * cells).max(6 * CUBE_COLOURS.len());
    let unfit = if cfg.num_channels != 3 {
        Some("it reads RGB".to_string())
    } else if heads < 4 || h / heads < 3 {
        Some(format!(
            "it needs 4 heads of width 3, not {heads} of {}",
            h / heads
        ))
    } else if cfg.num_hidden_layers < 2 {
        Some("it needs 2 layers".into())
    } else if cfg.intermediate_size < units {
        Some(format!("it needs {units} MLP units"))
    } else if side * side < 3 {
        Some("it needs 3 patches".into())
    } else if cfg.hidden_act != Activation::GeluPytorchTanh {
        Some("its gates are designed for the tanh GELU".into())
    } else {
        None
    };
    if let Some(reason) = unfit {
        return Err(EncoderError::Config {
            what: "colour-centroid tower",
            reason,
        });
    }
    let mut p = Params::zeros(expected_weights(cfg));
    let (neg, anchor) = (ch.neg(), ch.anchor());
    let per_cell = 1.0 / (cells * cells) as f32;

    // 1. Embeddings.
    embed_cells(&mut p, cfg, cells, Some(neg));
    p.add("patch_embedding.bias", anchor, 0, ANCHOR);
    p.add("patch_embedding.bias", ch.anchor_mirror(), 0, -ANCHOR);
    let pos = "position_embedding.weight";
    for j in 0..side * side {
        let centre = |i: usize| (2 * i + 1) as f32 / side as f32 - 1.0;
        let (x, y) = (centre(j % side), centre(j / side));
        p.add(pos, j, ch.px(), x);
        p.add(pos, j, ch.py(), y);
        p.add(pos, j, neg, -x - y);
        if j < 3 {
            p.add(pos, j, ch.token(j), 1.0);
            p.add(pos, j, neg, -1.0);
        }
    }

    // 2. Layer 0 MLP: colour mass per cell (the score past the threshold, capped, as the
    // difference of two units), summed into the patch's mass and moments.
    let (fc1, fc2) = ("layers.0.mlp.fc1.weight", "layers.0.mlp.fc2.weight");
    let patch_side = 2.0 / side as f32;
    for (c, (score, threshold)) in CUBE_COLOURS.iter().enumerate() {
        for cell in 0..cells * cells {
            let unit = 2 * (c * cells * cells + cell);
            let offset = 0.5 * score.iter().sum::<f32>() - threshold;
            for (u, cap) in [(unit, 0.0), (unit + 1, CELL_CAP)] {
                // The cell channels hold 2 * rgb - 1; the score is on rgb.
                for (k, w) in score.iter().enumerate() {
                    p.add(fc1, u, cell * 3 + k, DETECT_GAIN * 0.5 * w);
                }
                p.add(fc1, u, anchor, DETECT_GAIN * (offset - cap) / ANCHOR);
            }
            let centre = |i: usize| ((i as f32 + 0.5) / cells as f32 - 0.5) * patch_side;
            let (dx, dy) = (centre(cell % cells), centre(cell / cells));
            let w = per_cell / DETECT_GAIN;
            for (u, sign) in [(unit, 1.0), (unit + 1, -1.0)] {
                for (f, v) in [(0, w), (1, w * dx), (2, w * dy)] {
                    p.add(fc2, ch.patch(c, f), u, sign * v);
                    p.add(fc2, neg, u, -sign * v);
                }
            }
        }
    }

    // 3. Layer 1 attention: per colour, the frame's moments and mass.
    let d = h / heads;
    let b = MASS_ATTENTION;
    let v = "layers.1.self_attn.v_proj.weight";
    for c in 0..CUBE_COLOURS.len() {
        let head = c * d;
        p.add(
            "layers.1.self_attn.q_proj.weight",
            head,
            anchor,
            1.0 / ANCHOR,
        );
        p.add(
            "layers.1.self_attn.k_proj.weight",
            head,
            ch.patch(c, 0),
            b * (d as f32).sqrt(),
        );
        p.add(v, head, ch.px(), 1.0);
        p.add(v, head, ch.patch(c, 1), b);
        p.add(v, head + 1, ch.py(), 1.0);
        p.add(v, head + 1, ch.patch(c, 2), b);
        p.add(v, head + 2, ch.patch(c, 0), 1.0);
        let out = "layers.1.self_attn.out_proj.weight";
        // Head 3 attends uniformly to the patch centres: what head c reads where colour c is
        // absent, rounding included, so the difference is exactly 0 there.
        for (f, dim, w, uniform) in [
            (0, 0, 1.0 / b, true),
            (1, 1, 1.0 / b, true),
            (2, 2, 1.0, false),
        ] {
            p.add(out, ch.frame(c, f), head + dim, w);
            p.add(out, neg, head + dim, -w);
            if uniform {
                p.add(out, ch.frame(c, f), 3 * d + dim, -w);
                p.add(out, neg, 3 * d + dim, w);
            }
        }
    }
    p.add(v, 3 * d, ch.px(), 1.0);
    p.add(v, 3 * d + 1, ch.py(), 1.0);

    // 4. Layer 1 MLP: on token c, colour c's moments and mass at SUMMARY_GAIN (mirrored, so the
    // token's mean stays 0). Each value is the difference of two gated units, both in GELU's
    // linear range on token c and far below 0 elsewhere.
    let (fc1, fc2) = ("layers.1.mlp.fc1.weight", "layers.1.mlp.fc2.weight");
    let (gain, lift, depth) = GATE;
    for c in 0..CUBE_COLOURS.len() {
        for f in 0..3 {
            let (u1, u2) = (2 * (3 * c + f), 2 * (3 * c + f) + 1);
            let (weight, floor) = if f == 2 {
                (SUMMARY_MASS, MASS_FLOOR)
            } else {
                (1.0, 0.0)
            };
            p.add(fc1, u1, ch.frame(c, f), gain * weight);
            p.add(fc1, u1, anchor, (gain * floor + lift - depth) / ANCHOR);
            p.add(fc1, u2, anchor, (lift - depth) / ANCHOR);
            for u in [u1, u2] {
                p.add(fc1, u, ch.token(c), depth);
            }
            for (u, sign) in [(u1, 1.0), (u2, -1.0)] {
                p.add(fc2, ch.summary(c, f), u, sign * SUMMARY_GAIN / gain);
                p.add(fc2, ch.summary_mirror(c, f), u, -sign * SUMMARY_GAIN / gain);
            }
        }
    }

    // Layer norms: a fixed scale that maps the anchors' norm to themselves. The output keeps
    // the content channels, drops the bookkeeping ones, and scales the summary so that the
    // centroid comes out in image coordinates.
    let sigma = ANCHOR * (2.0 / h as f32).sqrt();
    p.layer_norm_weights(sigma);
    let post = "post_layernorm.weight";
    let (data, _) = p.get(post);
    let norm = (h as f32 / 2.0).sqrt();
    match tokens {
        CentroidTokens::WithCells => {
            for i in [neg, anchor, ch.anchor_mirror()] {
                data[i] = 0.0;
            }
        }
        CentroidTokens::Only => data.fill(0.0),
    }
    for c in 0..CUBE_COLOURS.len() {
        for f in 0..3 {
            let w = if f == 2 { 1.0 } else { SUMMARY_MASS } / norm;
            data[ch.summary(c, f)] = w;
            data[ch.summary_mirror(c, f)] = w;
        }
    }
    p.into_tensors("colour-centroid tower")
}

/// What a [`colour_centroid_weights`] tower's tokens other than the three summary tokens hold.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CentroidTokens {
    /// The pixel cells of their patch.
    WithCells,
    /// Nothing (zero). The DiT's cross-attention then has 18 tokens that matter among 216
    /// (2 frames x 3 cameras x 36 patches), and the key of a zero token is only its frame and
    /// camera embedding: six distinct keys to look past, not 210 patches of colour.
    Only,
}

/// The summary channels of colour `c` (token `c`) of a [`colour_centroid_weights`] tower's
/// output: x, y.
pub fn centroid_channels(cfg: &VisionConfig, cells: usize, c: usize) -> [usize; 2] {
    let ch = Channels::new(cfg, cells);
    [ch.summary(c, 0), ch.summary(c, 1)]
}

/// The cube colour an instruction names: the index (as in the centroid tower's colours) of the
/// first colour word of [`language::WORD_GROUPS`] among its words, if any.
pub fn colour_named(instruction: &str) -> Option<usize> {
    instruction
        .split(|c: char| !c.is_ascii_alphabetic())
        .find_map(|w| {
            language::WORD_GROUPS[0]
                .iter()
                .position(|colour| w.eq_ignore_ascii_case(colour))
        })
}

/// Grounding for a [`colour_centroid_weights`] tower (`[vision] ground = "named-colour"`): its
/// colour channels reordered so that the colour the instruction names fills colour 0's channels
/// and the other two follow in cyclic order (green: green, blue, red). The DiT then finds the
/// named cube in the same channels whatever its colour, and the colour word is read here, by
/// design, like an open-vocabulary detector told what to find; an instruction without a colour
/// word leaves the tokens unchanged.
#[derive(Debug, Clone)]
pub struct NamedColourGrounding {
    /// Per named colour 1 and 2, the input channel each output channel reads (`index_select`),
    /// on the device the tokens are on.
    orders: [Tensor; 2],
}

impl NamedColourGrounding {
    /// The reordering for towers of `cfg` built with `cells` (the centroid tower's layout),
    /// whose tokens are on `device`.
    pub fn new(cfg: &VisionConfig, cells: usize, device: &Device) -> Result<Self, EncoderError> {
        let ch = Channels::new(cfg, cells);
        check_cells(cfg, cells, ch.end() + 3)?;
        let colours = CUBE_COLOURS.len();
        let order = |named: usize| {
            let mut from: Vec<u32> = (0..cfg.hidden_size as u32).collect();
            for k in 0..colours {
                let c = (named + k) % colours;
                from[ch.token(k)] = ch.token(c) as u32;
                for f in 0..3 {
                    for group in [
                        Channels::patch,
                        Channels::frame,
                        Channels::summary,
                        Channels::summary_mirror,
                    ] {
                        from[group(&ch, k, f)] = group(&ch, c, f) as u32;
                    }
                }
            }
            Tensor::new(from, device).ctx("named-colour grounding")
        };
        Ok(Self {
            orders: [order(1)?, order(2)?],
        })
    }

    /// `tokens` (`(..., hidden)`) as grounded for the colour an instruction names
    /// ([`colour_named`]; 0 and `None` leave the tokens as they are).
    pub fn ground(&self, tokens: &Tensor, named: Option<usize>) -> Result<Tensor, EncoderError> {
        let Some(order) = named
            .and_then(|c| c.checked_sub(1))
            .map(|i| &self.orders[i])
        else {
            return Ok(tokens.clone());
        };
        let last = tokens.rank().saturating_sub(1);
        tokens
            .index_select(order, last)
            .ctx("named-colour grounding")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoders::{SiglipVision, WeightFiles};
    use crate::weights::save_safetensors;
    use candle_core::DType;

    /// `tensors` saved to a file named after `name` and loaded back by `load` (an encoder's
    /// strict loader), as a user's file would be.
    pub(super) fn through_a_file<T>(
        tensors: &[(String, Tensor)],
        name: &str,
        load: impl FnOnce(WeightFiles) -> T,
    ) -> T {
        let path = std::env::temp_dir().join(format!("{name}-{}.safetensors", std::process::id()));
        save_safetensors(tensors, &path).unwrap();
        let loaded = load(WeightFiles::open(&[&path]).unwrap());
        std::fs::remove_file(&path).unwrap();
        loaded
    }

    fn load(cfg: &VisionConfig, tensors: &[(String, Tensor)], name: &str) -> SiglipVision {
        through_a_file(tensors, name, |w| {
            SiglipVision::load(cfg, w, "", &Device::Cpu, DType::F32).unwrap()
        })
    }

    /// A red cell in one patch of a grey image: that patch's token is largest in the red channel
    /// of that cell, every other patch gives the same token, and the file loads strictly.
    #[test]
    fn a_pixel_cell_tower_keeps_colour_and_place() {
        let mut cfg = VisionConfig::paligemma_3b_224();
        (cfg.image_size, cfg.patch_size, cfg.hidden_size) = (32, 8, 64);
        (cfg.intermediate_size, cfg.num_hidden_layers) = (32, 2);
        cfg.num_attention_heads = 4;
        let tower = load(&cfg, &pixel_cell_weights(&cfg, 4).unwrap(), "pixel-cells");
        // Pixels in [-1, 1]; patch (0, 1) (row 0, column 1), cell (1, 2) of its 2 px cells is red.
        let mut px = vec![0f32; 3 * 32 * 32];
        for y in 2..4 {
            for x in 8 + 4..8 + 6 {
                px[y * 32 + x] = 1.0;
            }
        }
        let image = Tensor::from_vec(px, (1, 3, 32, 32), &Device::Cpu).unwrap();
        let tokens = tower.forward(&image).unwrap().squeeze(0).unwrap();
        let lit: Vec<f32> = tokens.get(1).unwrap().to_vec1().unwrap();
        // The 48 cell channels (the last of the 64 is the constant one).
        let argmax = (0..48).max_by(|&a, &b| lit[a].total_cmp(&lit[b])).unwrap();
        assert_eq!(argmax, (4 + 2) * 3, "red channel of cell (1, 2): {lit:?}");
        assert!(lit[argmax] > 10.0 * lit[(4 + 2) * 3 + 1].abs(), "{lit:?}");
        let grey: Vec<f32> = tokens.get(0).unwrap().to_vec1().unwrap();
        assert_ne!(lit, grey);
        for i in 2..16 {
            assert_eq!(
                tokens.get(i).unwrap().to_vec1::<f32>().unwrap(),
                grey,
                "patch {i}"
            );
        }
        assert!(
            pixel_cell_weights(&cfg, 3).is_err(),
            "8 px patches do not split in 3"
        );
    }

    /// A 96 px image of the sim's table colour with cubes of given colour, centre and side.
    fn scene(cubes: &[(usize, f32, f32, f32)]) -> Tensor {
        const TABLE: [f32; 3] = [0.62, 0.47, 0.32];
        const CUBES: [[f32; 3]; 3] = [[0.85, 0.08, 0.08], [0.10, 0.70, 0.15], [0.10, 0.20, 0.90]];
        let s = 96;
        let mut px = vec![0f32; 3 * s * s];
        for y in 0..s {
            for x in 0..s {
                // Light falling off across the table, as the sim's shading does.
                let light = 0.7 + 0.3 * x as f32 / s as f32;
                let mut rgb = TABLE.map(|v| v * light);
                for &(c, cx, cy, side) in cubes {
                    let (fx, fy) = (x as f32 + 0.5 - cx, y as f32 + 0.5 - cy);
                    if fx.abs() < side / 2.0 && fy.abs() < side / 2.0 {
                        rgb = CUBES[c].map(|v| v * light);
                    }
                }
                for (k, v) in rgb.iter().enumerate() {
                    px[(k * s + y) * s + x] = 2.0 * v - 1.0;
                }
            }
        }
        Tensor::from_vec(px, (1, 3, s, s), &Device::Cpu).unwrap()
    }

    /// The small tower finds each cube where it is, whatever its size, and reads an absent one
    /// as the image centre; the other tokens keep the pixel cells, or are zero in the
    /// centroids-only variant.
    #[test]
    fn a_colour_centroid_tower_finds_each_cube() {
        for tokens in [CentroidTokens::WithCells, CentroidTokens::Only] {
            centroid_tower_finds_each_cube(tokens);
        }
    }

    fn centroid_tower_finds_each_cube(tokens: CentroidTokens) {
        let cfg = crate::serve::small::vision_config();
        let cells = crate::serve::small::PIXEL_CELLS;
        let tower = load(
            &cfg,
            &colour_centroid_weights(&cfg, cells, tokens).unwrap(),
            "centroids",
        );
        let token = |image: &Tensor, j: usize| -> Vec<f32> {
            let tokens = tower.forward(image).unwrap().squeeze(0).unwrap();
            tokens.get(j).unwrap().to_vec1().unwrap()
        };
        // Token c's centroid, read from colour c's channels; the other colours' channels of
        // that token stay empty, so the three tokens differ in which channels they fill.
        let read = |image: &Tensor, c: usize| {
            let t = token(image, c);
            for other in (0..3).filter(|&o| o != c) {
                for ch in centroid_channels(&cfg, cells, other) {
                    assert!(
                        t[ch].abs() < 1e-3,
                        "token {c}, colour {other}'s channel: {}",
                        t[ch]
                    );
                }
            }
            let [cx, cy] = centroid_channels(&cfg, cells, c);
            (t[cx], t[cy])
        };
        // Expected: the centre in [-1, 1], compressed as documented.
        let expect = |x: f32, y: f32| {
            let (x, y) = (x / 48.0 - 1.0, y / 48.0 - 1.0);
            let k = SUMMARY_MASS / (SUMMARY_MASS.powi(2) + x * x + y * y).sqrt();
            (x * k, y * k)
        };
        for (red, green) in [
            ((30.3, 61.7), (70.0, 40.5)),
            ((75.2, 20.0), (12.5, 80.0)),
            ((50.0, 50.0), (48.0, 33.3)),
        ] {
            for side in [5.0, 6.0, 8.0] {
                let image = scene(&[(0, red.0, red.1, side), (1, green.0, green.1, side)]);
                for (c, at) in [(0, red), (1, green)] {
                    let (x, y) = read(&image, c);
                    let (ex, ey) = expect(at.0, at.1);
                    assert!(
                        // The sim's cubes are about 5 px here. 0.03 is 1.4 px: a cell the cube
                        // barely covers falls under the threshold.
                        (x - ex).abs() < 0.03 && (y - ey).abs() < 0.03,
                        "colour {c} side {side} at {at:?}: read ({x}, {y}), want ({ex}, {ey})"
                    );
                }
                // An absent colour divides rounding (about 1e-6 of the largest mass) by the
                // mass floor.
                let (x, y) = read(&image, 2);
                assert!(x.abs() < 0.05 && y.abs() < 0.05, "no blue cube: ({x}, {y})");
            }
        }
        // A patch away from the summary tokens keeps its cell colours (2 rgb - 1), or is zero.
        let image = scene(&[(0, 40.0, 40.0, 8.0)]);
        let t = token(&image, 2 * 6 + 2);
        match tokens {
            CentroidTokens::WithCells => {
                // Patch (2, 2) spans 32..48; cell (2, 2) of it is 40..44 x 40..44, all red.
                let light = 0.7 + 0.3 * 42.0 / 96.0;
                let red = 2.0 * 0.85 * light - 1.0;
                assert!((t[(2 * 4 + 2) * 3] - red).abs() < 0.01, "{t:?}");
            }
            CentroidTokens::Only => assert!(t.iter().all(|&v| v == 0.0), "{t:?}"),
        }
    }

    #[test]
    fn the_colour_an_instruction_names_is_its_first_colour_word() {
        assert_eq!(colour_named("lift the red cube with the left arm"), Some(0));
        assert_eq!(colour_named("Lift the GREEN cube, right arm"), Some(1));
        assert_eq!(colour_named("blue. then red"), Some(2));
        assert_eq!(colour_named("hand it to the left arm"), None);
        // Whole words only: "redo" and "bluest" are not colours.
        assert_eq!(colour_named("redo it bluest"), None);
        assert_eq!(colour_named(""), None);
    }

    /// Grounded for a colour, the centroid tower's first colour channels hold that cube and the
    /// other two follow in cyclic order; red and a colourless instruction change nothing.
    #[test]
    fn named_colour_grounding_puts_the_named_cube_first() {
        let cfg = crate::serve::small::vision_config();
        let cells = crate::serve::small::PIXEL_CELLS;
        let tower = load(
            &cfg,
            &colour_centroid_weights(&cfg, cells, CentroidTokens::Only).unwrap(),
            "grounded-centroids",
        );
        let cubes = [(30.3, 61.7), (70.0, 40.5), (50.0, 20.0)];
        let image = scene(&[
            (0, cubes[0].0, cubes[0].1, 6.0),
            (1, cubes[1].0, cubes[1].1, 6.0),
            (2, cubes[2].0, cubes[2].1, 6.0),
        ]);
        let tokens = tower.forward(&image).unwrap().squeeze(0).unwrap();
        let grounding = NamedColourGrounding::new(&cfg, cells, &Device::Cpu).unwrap();
        // The centroid in colour k's channels, wherever the token: the summary tokens fill
        // disjoint channels and every other token is zero.
        let read = |t: &Tensor, k: usize| -> (f32, f32) {
            let summed: Vec<f32> = t.sum(0).unwrap().to_vec1().unwrap();
            let [cx, cy] = centroid_channels(&cfg, cells, k);
            (summed[cx], summed[cy])
        };
        for (instruction, named) in [
            ("lift the green cube with the left arm", 1),
            ("lift the blue cube with the right arm", 2),
        ] {
            let found = colour_named(instruction);
            assert_eq!(found, Some(named));
            let grounded = grounding.ground(&tokens, found).unwrap();
            for k in 0..3 {
                assert_eq!(
                    read(&grounded, k),
                    read(&tokens, (named + k) % 3),
                    "{instruction}: channels of colour {k}"
                );
            }
            assert_ne!(read(&grounded, 0), read(&tokens, 0));
        }
        for instruction in ["lift the red cube with the left arm", "hand it over"] {
            let same = grounding
                .ground(&tokens, colour_named(instruction))
                .unwrap();
            let diff = (same - &tokens).unwrap().abs().unwrap().max_all().unwrap();
            assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0, "{instruction}");
        }
    }
}
