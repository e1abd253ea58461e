//! `small`: the built-in demo model, which needs no downloaded file.
//!
//! It is the official RDT architecture at toy sizes: a 6-block DiT (hidden 256), a 2-layer
//! SigLIP tower on 96 px images (36 patches per frame), and a 2-layer T5 encoder behind a
//! character-level tokenizer built here. All weights are seeded random, so its chunks are
//! untrained noise and every status says so; what it shows is the system: the wire protocol,
//! the caches, batching and latency, on a laptop CPU, with the same code paths that serve RDT-1B.

use crate::encoders::siglip::VisionConfig;
use crate::encoders::{EncoderError, T5Config, T5Tokenizer};
use crate::rdt::config::{PosEntry, PosSize, RunnerConfig};

/// The name that selects this model in `model.config`, `vision.config` and `--random-weights`.
pub const NAME: &str = "small";

/// Width of the vision tower, which is also the RDT image token width.
const VISION_HIDDEN: usize = 128;
/// Width of the T5 encoder, which is also the RDT language token width.
const TEXT_HIDDEN: usize = 128;
/// Frames per request: two time steps of three cameras.
const FRAMES: usize = 6;

/// The tiny SigLIP tower: 96 px, patch 16, so 36 tokens per frame.
pub fn vision_config() -> VisionConfig {
    let mut cfg = VisionConfig::paligemma_3b_224();
    cfg.image_size = 96;
    cfg.patch_size = 16;
    cfg.hidden_size = VISION_HIDDEN;
    cfg.intermediate_size = 256;
    cfg.num_hidden_layers = 2;
    cfg.num_attention_heads = 4;
    cfg
}

/// Cells per patch side of the small tower's designed stand-ins ([`crate::encoders::designed`]):
/// 4 px cells of its 16 px patches.
pub const PIXEL_CELLS: usize = 4;

/// Name of [`so400m_shape`] in `vision.config`.
pub const SO400M_SHAPE: &str = "so400m-shape";

/// A tower with so400m's widths and token grid (27 x 27 patches of 1152, patch 14) on 378 px
/// inputs: what so400m computes on 384 px (its patch convolution drops the last 6 px), for random
/// stand-in towers beside real-sized RDT models.
pub fn so400m_shape() -> VisionConfig {
    let mut cfg = VisionConfig::paligemma_3b_224();
    cfg.image_size = 378;
    cfg
}

/// The RDT runner: official layout (adaptors, scheduler, 64-step horizon, 128-d unified space)
/// at hidden 256, depth 6, 8 heads, with token counts matching the tiny encoders.
pub fn runner_config() -> RunnerConfig {
    let mut cfg = RunnerConfig::official(256, 6, 8);
    let v = vision_config();
    let patches = (v.image_size / v.patch_size).pow(2);
    cfg.img_token_dim = VISION_HIDDEN;
    cfg.lang_token_dim = TEXT_HIDDEN;
    cfg.model.img_cond_len = FRAMES * patches;
    cfg.model.img_pos_embed_config = Some(vec![PosEntry {
        modality: "image".into(),
        size: PosSize::Grid(vec![2, 3, -(patches as i64)]),
    }]);
    cfg
}

/// Characters the tokenizer knows (printable ASCII); anything else becomes `<unk>`.
fn alphabet() -> impl Iterator<Item = char> {
    (0x20u8..0x7f).map(char::from)
}

/// The tiny T5 encoder of `small`.
pub fn t5_config() -> T5Config {
    builtin_t5(TEXT_HIDDEN, 2)
}

/// An untrained T5 encoder (gated GELU, like t5-v1_1) of the given width behind [`tokenizer`]:
/// the `builtin` language path, which stands in for T5-XXL when a model runs with random weights.
pub fn builtin_t5(width: usize, layers: usize) -> T5Config {
    let d_kv = if width <= 256 { 32 } else { 64 };
    T5Config {
        vocab_size: 3 + alphabet().count(),
        d_model: width,
        d_kv,
        d_ff: 2 * width,
        num_layers: layers,
        num_heads: (width / d_kv).max(1),
        relative_attention_num_buckets: 32,
        relative_attention_max_distance: 128,
        layer_norm_epsilon: 1e-6,
        feed_forward_proj: "gated-gelu".into(),
        pad_token_id: 0,
    }
}

/// A character-level tokenizer with T5's conventions: `<pad>` = 0, `</s>` = 1 appended to every
/// sequence, `<unk>` = 2, then one token per printable ASCII character.
pub fn tokenizer() -> Result<T5Tokenizer, EncoderError> {
    T5Tokenizer::from_bytes(tokenizer_json().as_bytes(), crate::encoders::RDT_MAX_TOKENS)
}

/// [`tokenizer`] as a Hugging Face `tokenizer.json`.
pub fn tokenizer_json() -> String {
    let special = |id: u32, content: &str| {
        serde_json::json!({"id": id, "content": content, "single_word": false, "lstrip": false,
                           "rstrip": false, "normalized": false, "special": true})
    };
    let mut vocab = vec![
        serde_json::json!(["<pad>", 0.0]),
        serde_json::json!(["</s>", 0.0]),
        serde_json::json!(["<unk>", 0.0]),
    ];
    vocab.extend(alphabet().map(|c| serde_json::json!([c.to_string(), -1.0])));
    let json = serde_json::json!({
        "version": "1.0",
        "truncation": null,
        "padding": null,
        "added_tokens": [special(0, "<pad>"), special(1, "</s>"), special(2, "<unk>")],
        "normalizer": null,
        "pre_tokenizer": null,
        "post_processor": {
            "type": "TemplateProcessing",
            "single": [{"Sequence": {"id": "A", "type_id": 0}}, {"SpecialToken": {"id": "</s>", "type_id": 0}}],
            "pair": [{"Sequence": {"id": "A", "type_id": 0}}, {"SpecialToken": {"id": "</s>", "type_id": 0}},
                     {"Sequence": {"id": "B", "type_id": 0}}, {"SpecialToken": {"id": "</s>", "type_id": 0}}],
            "special_tokens": {"</s>": {"id": "</s>", "ids": [1], "tokens": ["</s>"]}}
        },
        "decoder": null,
        "model": {"type": "Unigram", "unk_id": 2, "vocab": vocab, "byte_fallback": false}
    });
    json.to_string()
}

/// Writes the designed instruction encoder ([`crate::encoders::designed::language`]) of the
/// small model's width as a T5 directory (`config.json`, `tokenizer.json`, `model.safetensors`)
/// that `[language] kind = "t5"` loads; returns the number of tensors.
pub fn write_instruction_word_encoder(dir: &std::path::Path) -> Result<usize, EncoderError> {
    let cfg = t5_config();
    let tensors =
        crate::encoders::designed::language::instruction_word_weights(&cfg, &tokenizer()?)?;
    let failed = |path: &std::path::Path, reason: String| EncoderError::File {
        path: path.to_path_buf(),
        reason,
    };
    std::fs::create_dir_all(dir).map_err(|e| failed(dir, e.to_string()))?;
    let config = serde_json::to_string_pretty(&cfg).map_err(|e| failed(dir, e.to_string()))?;
    for (name, text) in [
        ("config.json", config),
        ("tokenizer.json", tokenizer_json()),
    ] {
        let path = dir.join(name);
        std::fs::write(&path, text).map_err(|e| failed(&path, e.to_string()))?;
    }
    let weights = dir.join("model.safetensors");
    crate::weights::save_safetensors_requiring(&tensors, &weights, candle_core::DType::F32)
        .map_err(|e| failed(&weights, e.to_string()))?;
    Ok(tensors.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokenizer_is_per_character_with_eos() {
        let tok = tokenizer().unwrap();
        let ids = tok.encode("ab c").unwrap();
        assert_eq!(ids.len(), 5, "{ids:?}");
        assert_eq!(*ids.last().unwrap(), 1, "ends in </s>");
        assert_ne!(ids[0], ids[1]);
        assert_eq!(ids[0], tok.encode("a").unwrap()[0]);
        assert_eq!(
            tok.encode("é").unwrap(),
            vec![2, 1],
            "unknown characters are <unk>"
        );
        assert!(tok.vocab_size() <= t5_config().vocab_size);
    }

    #[test]
    fn sizes_fit_together() {
        let r = runner_config();
        r.model.validate("small").unwrap();
        assert_eq!(r.model.img_cond_len, 6 * 36);
        assert_eq!(r.model.frame_layout(), (36, 6));
        assert_eq!(r.img_token_dim, vision_config().hidden_size);
        assert_eq!(r.lang_token_dim, t5_config().d_model);
    }
}
