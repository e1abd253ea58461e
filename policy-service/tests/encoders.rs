//! Behaviour of the encoders beyond the golden parity: Pillow-exact resizing on odd sizes,
//! missing cameras, bad input, strict weight loading, the T5 mask, the tokenizer against
//! `transformers`, RDT's `.pt` embedding files, and the caches.
//!
//! Fixtures in `tests/encoders_fixtures/` come from `make_fixtures.py` there (Pillow 13,
//! sentencepiece, transformers 4.41); the model weights come from `golden/encoders.safetensors`.

use candle_core::{DType, Device, Tensor};
use policy_service::encoders::*;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests")
}

fn fixture(name: &str) -> PathBuf {
    dir().join("encoders_fixtures").join(name)
}

fn golden_path() -> PathBuf {
    dir().join("golden/encoders.safetensors")
}

fn load(path: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &Device::Cpu).unwrap()
}

fn golden_meta(key: &str) -> String {
    let bytes = std::fs::read(golden_path()).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    meta.metadata().as_ref().unwrap()[key].clone()
}

fn rgb(t: &Tensor) -> RgbImage {
    let (h, w, _) = t.dims3().unwrap();
    RgbImage::new(w, h, t.flatten_all().unwrap().to_vec1::<u8>().unwrap()).unwrap()
}

fn golden_jpeg(i: usize) -> Vec<u8> {
    load(&golden_path())[&format!("preprocess.{i}.jpeg")]
        .to_vec1::<u8>()
        .unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    values(a)
        .iter()
        .zip(values(b))
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

// ---- preprocessing -------------------------------------------------------------------------

#[test]
fn bicubic_resize_is_pillow_bit_for_bit_on_odd_sizes() {
    let cases = load(&fixture("pillow_resize.safetensors"));
    let mut n = 0;
    for i in 0.. {
        let Some(input) = cases.get(&format!("case{i}.input")) else {
            break;
        };
        let input = rgb(input);
        for (key, img) in [
            ("resized", input.clone()),
            ("square_resized", input.expand_to_square(RDT_BACKGROUND)),
        ] {
            let want = rgb(&cases[&format!("case{i}.{key}")]);
            let ours = img.resize_bicubic(want.width(), want.height()).unwrap();
            let differing = ours
                .data()
                .iter()
                .zip(want.data())
                .filter(|(a, b)| a != b)
                .count();
            assert_eq!(
                differing,
                0,
                "case {i} {key}: {}x{} -> {}x{}",
                input.width(),
                input.height(),
                want.width(),
                want.height()
            );
            n += 1;
        }
    }
    assert!(n >= 14, "only {n} resize cases found");
}

#[test]
fn expand_to_square_centres_on_the_long_side() {
    let img = RgbImage::filled(4, 2, [200, 10, 20]).unwrap();
    let sq = img.expand_to_square(RDT_BACKGROUND);
    assert_eq!((sq.width(), sq.height()), (4, 4));
    // w > h: pasted at (0, (w - h) // 2) = row 1; rows 0 and 3 are background.
    let row = |y: usize| &sq.data()[y * 12..(y + 1) * 12];
    assert!(row(0).chunks(3).all(|p| p == RDT_BACKGROUND));
    assert!(row(1).chunks(3).all(|p| p == [200, 10, 20]));
    assert!(row(2).chunks(3).all(|p| p == [200, 10, 20]));
    assert!(row(3).chunks(3).all(|p| p == RDT_BACKGROUND));
    // h > w: pasted at ((h - w) // 2, 0); 3 wide in 6 -> columns 1..4.
    let tall = RgbImage::filled(3, 6, [1, 2, 3])
        .unwrap()
        .expand_to_square(RDT_BACKGROUND);
    let px = |x: usize, y: usize| &tall.data()[(y * 6 + x) * 3..(y * 6 + x) * 3 + 3];
    assert_eq!(px(0, 2), RDT_BACKGROUND);
    assert_eq!(px(1, 2), [1, 2, 3]);
    assert_eq!(px(3, 5), [1, 2, 3]);
    assert_eq!(px(4, 0), RDT_BACKGROUND);
}

#[test]
fn missing_camera_is_a_solid_grey_image() {
    let pre = ImagePreprocessor::rdt(56);
    let grey = pre.missing().unwrap();
    assert_eq!(grey.size(), 56);
    assert_eq!(grey.data().len(), 3 * 56 * 56);
    let want = (127.0f32 / 255.0 - 0.5) / 0.5;
    assert!(
        grey.data().iter().all(|&v| (v - want).abs() < 1e-7),
        "grey value {want}"
    );
    // The same as preprocessing a grey frame of any size.
    let frame = RgbImage::filled(64, 48, RDT_BACKGROUND).unwrap();
    assert_eq!(pre.preprocess(&frame).unwrap(), grey);
}

#[test]
fn golden_tolerances_catch_padding_and_background_mistakes() {
    // Evidence that the README's mean tolerance would flag a wrong preprocessing.
    let g = load(&golden_path());
    let img = rgb(&g["preprocess.0.decoded_rgb"]);
    let want = values(&g["preprocess.0.pixel_values"]);
    let mean_err = |ours: &PixelValues| {
        ours.data()
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .sum::<f32>()
            / want.len() as f32
    };
    let pre = ImagePreprocessor::rdt(384);
    assert!(mean_err(&pre.preprocess(&img).unwrap()) < 1e-6);
    let unpadded = pre
        .normalize(&img.resize_bicubic(384, 384).unwrap())
        .unwrap();
    assert!(
        mean_err(&unpadded) > 0.01,
        "no padding should be far off: {}",
        mean_err(&unpadded)
    );
    let black = ImagePreprocessor {
        background: [0, 0, 0],
        ..pre.clone()
    };
    assert!(mean_err(&black.preprocess(&img).unwrap()) > 0.01);
}

#[test]
fn bad_jpeg_bytes_are_a_typed_error() {
    let pre = ImagePreprocessor::rdt(56);
    let good = golden_jpeg(2);
    for (what, bytes) in [
        ("empty", Vec::new()),
        ("not a jpeg", b"\x89PNG\r\n\x1a\nhello".to_vec()),
        ("header only", good[..200].to_vec()),
    ] {
        match pre.preprocess_jpeg(&bytes) {
            Err(EncoderError::Jpeg { len, .. }) => assert_eq!(len, bytes.len(), "{what}"),
            other => panic!("{what}: expected a JPEG error, got {other:?}"),
        }
    }
    assert!(pre.preprocess_jpeg(&good).is_ok());
}

#[test]
fn bad_image_buffers_are_typed_errors() {
    assert!(matches!(
        RgbImage::new(2, 2, vec![0; 11]),
        Err(EncoderError::InvalidImage { .. })
    ));
    assert!(matches!(
        RgbImage::new(0, 5, vec![]),
        Err(EncoderError::InvalidImage { .. })
    ));
    let img = RgbImage::filled(3, 3, [1, 2, 3]).unwrap();
    assert!(matches!(
        img.resize_bicubic(0, 4),
        Err(EncoderError::InvalidImage { .. })
    ));
}

// ---- SigLIP --------------------------------------------------------------------------------

fn tiny_siglip_config() -> siglip::VisionConfig {
    siglip::parse_vision_config(&golden_meta("siglip_config")).unwrap()
}

fn load_siglip(cfg: &siglip::VisionConfig) -> Result<SiglipVision, EncoderError> {
    let w = WeightFiles::open(&[golden_path()]).unwrap();
    SiglipVision::load(cfg, w, "siglip.weights.", &Device::Cpu, DType::F32)
}

#[test]
fn siglip_weights_load_strictly() {
    assert!(load_siglip(&tiny_siglip_config()).is_ok());
    let mut deeper = tiny_siglip_config();
    deeper.num_hidden_layers = 3;
    match load_siglip(&deeper) {
        Err(EncoderError::Weights {
            missing,
            unexpected,
            mismatched,
            ..
        }) => {
            assert!(
                missing.iter().all(|n| n.contains("layers.2.")) && missing.len() == 16,
                "{missing:?}"
            );
            assert!(unexpected.is_empty() && mismatched.is_empty());
        }
        other => panic!("expected missing layer 2, got {:?}", other.err()),
    }
    let mut shallower = tiny_siglip_config();
    shallower.num_hidden_layers = 1;
    match load_siglip(&shallower) {
        Err(EncoderError::Weights { unexpected, .. }) => {
            assert_eq!(unexpected.len(), 16);
            assert!(unexpected.iter().all(|n| n.contains("layers.1.")));
        }
        other => panic!("expected unexpected layer 1, got {:?}", other.err()),
    }
    let mut wider = tiny_siglip_config();
    wider.intermediate_size = 128;
    match load_siglip(&wider) {
        Err(EncoderError::Weights { mismatched, .. }) => {
            assert!(mismatched
                .iter()
                .any(|(n, want, got)| n.ends_with("mlp.fc1.weight")
                    && want == &[128, 64]
                    && got == &[160, 64]))
        }
        other => panic!("expected shape mismatch, got {:?}", other.err()),
    }
}

#[test]
fn siglip_rejects_wrong_input_shapes() {
    let tower = load_siglip(&tiny_siglip_config()).unwrap();
    for dims in [
        vec![1, 3, 48, 48],
        vec![1, 1, 56, 56],
        vec![3, 56, 56],
        vec![0, 3, 56, 56],
    ] {
        let x = Tensor::zeros(dims.as_slice(), DType::F32, &Device::Cpu).unwrap();
        assert!(
            matches!(tower.forward(&x), Err(EncoderError::BadInput { .. })),
            "{dims:?}"
        );
    }
    let x = Tensor::zeros((2, 3, 56, 56), DType::F32, &Device::Cpu).unwrap();
    assert_eq!(tower.forward(&x).unwrap().dims(), &[2, 16, 64]);
}

#[test]
fn so400m_config_gives_729_tokens_of_1152() {
    let cfg = siglip::so400m_patch14_384();
    assert_eq!(
        (cfg.num_patches(), cfg.hidden_size, cfg.num_hidden_layers),
        (729, 1152, 27)
    );
    // An HF SiglipConfig JSON with a nested vision_config parses to the same tower.
    let json = r#"{"model_type": "siglip", "text_config": {"hidden_size": 1152},
        "vision_config": {"hidden_size": 1152, "image_size": 384, "intermediate_size": 4304,
        "model_type": "siglip_vision_model", "num_attention_heads": 16, "num_hidden_layers": 27, "patch_size": 14}}"#;
    let parsed = siglip::parse_vision_config(json).unwrap();
    assert_eq!(
        siglip::expected_weights(&parsed),
        siglip::expected_weights(&cfg)
    );
    assert!(matches!(
        siglip::parse_vision_config(r#"{"hidden_size": 100, "num_attention_heads": 16}"#),
        Err(EncoderError::Config { .. })
    ));
}

// ---- T5 ------------------------------------------------------------------------------------

fn golden_t5() -> T5Encoder {
    let cfg = T5Config::from_json(&golden_meta("t5_config")).unwrap();
    T5Encoder::load(
        &cfg,
        WeightFiles::open(&[golden_path()]).unwrap(),
        "t5.weights.",
        &Device::Cpu,
        DType::F32,
    )
    .unwrap()
}

fn rows<T: TryFrom<i64>>(t: &Tensor) -> Vec<Vec<T>>
where
    T::Error: std::fmt::Debug,
{
    t.to_vec2::<i64>()
        .unwrap()
        .into_iter()
        .map(|r| r.into_iter().map(|v| T::try_from(v).unwrap()).collect())
        .collect()
}

#[test]
fn t5_attention_mask_hides_padding() {
    let g = load(&golden_path());
    let ids: Vec<Vec<u32>> = rows(&g["t5.inputs.input_ids"]);
    let mask: Vec<Vec<u8>> = rows(&g["t5.inputs.attention_mask"]);
    let want = &g["t5.outputs.last_hidden_state"];
    let t5 = golden_t5();
    let masked = t5.forward(&ids, Some(&mask)).unwrap();
    let unmasked = t5.forward(&ids, None).unwrap();
    let row = |t: &Tensor, i: usize| t.get(i).unwrap();
    assert!(max_diff(&row(&masked, 1), &row(want, 1)) < 1e-4);
    // Without the mask row 1 attends to its padding and leaves the golden; row 0 has none.
    assert!(max_diff(&row(&unmasked, 1), &row(want, 1)) > 1e-2);
    assert!(max_diff(&row(&unmasked, 0), &row(want, 0)) < 1e-4);
}

#[test]
fn t5_rejects_bad_token_batches() {
    let t5 = golden_t5();
    let bad = |ids: &[Vec<u32>], mask: Option<&[Vec<u8>]>| {
        matches!(t5.forward(ids, mask), Err(EncoderError::BadInput { .. }))
    };
    assert!(bad(&[vec![5, 100]], None), "id == vocab size");
    assert!(bad(&[], None));
    assert!(bad(&[vec![]], None));
    assert!(bad(&[vec![1, 2], vec![1]], None));
    assert!(bad(&[vec![1, 2]], Some(&[vec![1]])));
    assert!(bad(&[vec![1, 2]], Some(&[vec![0, 0]])), "fully masked row");
    assert_eq!(
        t5.forward(&[vec![1, 2, 3]], None).unwrap().dims(),
        &[1, 3, 32]
    );
}

#[test]
fn t5_config_reads_hf_json() {
    let cfg = T5Config::from_json(&golden_meta("t5_config")).unwrap();
    assert_eq!(
        (cfg.d_model, cfg.num_layers, cfg.feed_forward_proj.as_str()),
        (32, 2, "gated-gelu")
    );
    let xxl = T5Config::t5_v1_1_xxl();
    assert_eq!(t5::expected_weights(&xxl).len(), 1 + 24 * 9 + 1 + 1);
    let json = r#"{"vocab_size": 10, "d_model": 8, "d_kv": 2, "d_ff": 16, "num_layers": 1, "num_heads": 4,
        "feed_forward_proj": "gated-swish"}"#;
    assert!(matches!(
        T5Config::from_json(json),
        Err(EncoderError::Config { .. })
    ));
}

// ---- tokenizer -----------------------------------------------------------------------------

#[test]
fn tokenizer_json_matches_transformers_t5_tokenizer_fast() {
    check_tokenizer(|max| T5Tokenizer::from_file(&fixture("t5_tokenizer.json"), max).unwrap());
}

#[test]
fn spiece_model_converts_like_transformers() {
    check_tokenizer(|max| {
        T5Tokenizer::from_spiece_model(&fixture("t5_spiece.model"), 100, max).unwrap()
    });
}

/// The ids `transformers`' converted T5TokenizerFast gave for the fixture texts.
fn check_tokenizer(load: impl Fn(usize) -> T5Tokenizer) {
    let cases: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("t5_tokenizer_cases.json")).unwrap())
            .unwrap();
    let tok = load(RDT_MAX_TOKENS);
    let ids = |v: &serde_json::Value| -> Vec<u32> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as u32)
            .collect()
    };
    for case in cases["cases"].as_array().unwrap() {
        let text = case["text"].as_str().unwrap();
        assert_eq!(tok.encode(text).unwrap(), ids(&case["ids"]), "{text:?}");
    }
    let texts: Vec<&str> = cases["batch_texts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_str().unwrap())
        .collect();
    let (batch, mask) = tok.encode_batch(&texts).unwrap();
    let want: Vec<Vec<u32>> = cases["batch_ids"]
        .as_array()
        .unwrap()
        .iter()
        .map(ids)
        .collect();
    let want_mask: Vec<Vec<u8>> = cases["batch_mask"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| ids(r).into_iter().map(|v| v as u8).collect())
        .collect();
    assert_eq!(batch, want);
    assert_eq!(mask, want_mask);
    let short = load(cases["truncate_max"].as_u64().unwrap() as usize);
    assert_eq!(
        short
            .encode(cases["truncate_text"].as_str().unwrap())
            .unwrap(),
        ids(&cases["truncate_ids"])
    );
    assert_eq!(
        tok.vocab_size() as u64,
        cases["vocab_size"].as_u64().unwrap()
    );
}

#[test]
fn tokenizer_file_errors_are_typed() {
    assert!(matches!(
        T5Tokenizer::from_file(&fixture("missing.json"), 8),
        Err(EncoderError::File { .. })
    ));
    // A file that is not a SentencePiece model (the tokenizer.json) and a truncated one.
    assert!(matches!(
        T5Tokenizer::from_spiece_model(&fixture("t5_tokenizer.json"), 100, 8),
        Err(EncoderError::File { .. })
    ));
    let tmp = std::env::temp_dir().join(format!("enc-spiece-{}.model", std::process::id()));
    let bytes = std::fs::read(fixture("t5_spiece.model")).unwrap();
    std::fs::write(&tmp, &bytes[..bytes.len() / 3]).unwrap();
    assert!(matches!(
        T5Tokenizer::from_spiece_model(&tmp, 100, 8),
        Err(EncoderError::File { .. })
    ));
    std::fs::remove_file(&tmp).ok();
    assert!(matches!(
        T5Tokenizer::from_bytes(b"{\"not\": 1}", 8),
        Err(EncoderError::Tokenizer(_))
    ));
}

// ---- instruction embeddings ----------------------------------------------------------------

/// The values `make_fixtures.py` stores (exact in bf16).
fn fixture_values(n: usize) -> Vec<f32> {
    (0..n).map(|i| ((i * 7) % 33) as f32 / 8.0 - 2.0).collect()
}

#[test]
fn pt_dict_format_of_encode_lang() {
    let pt = read_pt_embedding(&fixture("instruction_dict.pt")).unwrap();
    assert_eq!(pt.instruction.as_deref(), Some("pour water into the cup"));
    assert_eq!(pt.embeddings.dims(), &[1, 5, 8]);
    assert_eq!(pt.embeddings.dtype(), DType::BF16);
    assert_eq!(values(&pt.embeddings), fixture_values(40));
}

#[test]
fn pt_bare_tensor_view_of_encode_lang_batch() {
    let pt = read_pt_embedding(&fixture("instruction_view.pt")).unwrap();
    assert_eq!(pt.instruction, None);
    assert_eq!(pt.embeddings.dims(), &[3, 8]);
    // A view starting one row into its 4-row storage.
    assert_eq!(values(&pt.embeddings), fixture_values(32)[8..].to_vec());
}

#[test]
fn pt_errors_are_typed() {
    // A real torch.save file, but a state dict rather than an embedding.
    let state_dict = dir().join("golden/rdt_tiny_runner_bf16.bin");
    assert!(matches!(
        read_pt_embedding(&state_dict),
        Err(EncoderError::File { .. })
    ));
    let tmp = std::env::temp_dir().join(format!("enc-bad-{}.pt", std::process::id()));
    let bytes = std::fs::read(fixture("instruction_dict.pt")).unwrap();
    for cut in [0, 10, bytes.len() / 2, bytes.len() - 30] {
        std::fs::write(&tmp, &bytes[..cut]).unwrap();
        assert!(
            matches!(read_pt_embedding(&tmp), Err(EncoderError::File { .. })),
            "cut at {cut}"
        );
    }
    std::fs::remove_file(&tmp).ok();
    assert!(matches!(
        read_pt_embedding(&fixture("nope.pt")),
        Err(EncoderError::File { .. })
    ));
}

#[test]
fn precomputed_table_from_pt_and_safetensors() {
    let dev = Device::Cpu;
    let mut table = PrecomputedEmbeddings::new(&dev, DType::F32);
    assert_eq!(
        table.load_pt(&fixture("instruction_dict.pt")).unwrap(),
        "pour water into the cup"
    );
    assert_eq!(
        table.load_pt(&fixture("instruction_view.pt")).unwrap(),
        "instruction_view"
    );
    let tmp = std::env::temp_dir().join(format!("enc-table-{}.safetensors", std::process::id()));
    let extra: HashMap<String, Tensor> = [
        (
            "open the drawer".to_string(),
            Tensor::ones((4, 8), DType::F32, &dev).unwrap(),
        ),
        (
            "close it".to_string(),
            Tensor::zeros((1, 2, 8), DType::BF16, &dev).unwrap(),
        ),
    ]
    .into();
    candle_core::safetensors::save(&extra, &tmp).unwrap();
    assert_eq!(table.load_file(&tmp).unwrap(), 2);
    std::fs::remove_file(&tmp).ok();
    assert_eq!((table.len(), table.dim()), (4, Some(8)));

    let enc = CachedInstructionEncoder::new(InstructionEncoder::Precomputed(table), 8, usize::MAX);
    let e = enc.encode("pour water into the cup").unwrap();
    assert_eq!((e.dims(), e.dtype()), (&[1, 5, 8][..], DType::F32));
    assert_eq!(
        enc.encode("  open the drawer ").unwrap().dims(),
        &[1, 4, 8],
        "keys are trimmed"
    );
    enc.encode("pour water into the cup").unwrap();
    match enc.encode("dance") {
        Err(EncoderError::UnknownInstruction { text, known }) => {
            assert_eq!((text.as_str(), known), ("dance", 4))
        }
        other => panic!("{other:?}"),
    }
    let s = enc.cache_stats();
    assert_eq!((s.hits, s.misses, s.len), (1, 3, 2));
}

#[test]
fn precomputed_table_rejects_bad_embeddings() {
    let dev = Device::Cpu;
    let mut table = PrecomputedEmbeddings::new(&dev, DType::F32);
    table
        .insert("a", &Tensor::zeros((2, 8), DType::F32, &dev).unwrap())
        .unwrap();
    let bad = |t: Tensor, table: &mut PrecomputedEmbeddings| {
        matches!(table.insert("b", &t), Err(EncoderError::BadInput { .. }))
    };
    assert!(
        bad(Tensor::zeros((2, 4), DType::F32, &dev).unwrap(), &mut table),
        "other width"
    );
    assert!(
        bad(
            Tensor::zeros((2, 2, 8), DType::F32, &dev).unwrap(),
            &mut table
        ),
        "batch of 2"
    );
    assert!(
        bad(Tensor::zeros((0, 8), DType::F32, &dev).unwrap(), &mut table),
        "empty"
    );
    assert!(
        bad(Tensor::new(&[[f32::NAN; 8]], &dev).unwrap(), &mut table),
        "NaN"
    );
    assert_eq!(table.len(), 1);
}

#[test]
fn t5_instruction_encoder_tokenizes_encodes_and_caches() {
    let tok = T5Tokenizer::from_file(&fixture("t5_tokenizer.json"), RDT_MAX_TOKENS).unwrap();
    let mut cfg = T5Config::from_json(&golden_meta("t5_config")).unwrap();
    cfg.vocab_size = tok.vocab_size();
    let model = T5Encoder::random(&cfg, 3, &Device::Cpu, DType::F32).unwrap();
    let text = "pour water into the cup until one-third full";
    let ids = tok.encode(text).unwrap();
    let direct = model.forward(std::slice::from_ref(&ids), None).unwrap();
    let enc = CachedInstructionEncoder::new(
        InstructionEncoder::T5 {
            model: Box::new(model),
            tokenizer: tok,
        },
        4,
        usize::MAX,
    );
    let a = enc.encode(text).unwrap();
    let b = enc.encode(text).unwrap();
    assert_eq!(a.dims(), &[1, ids.len(), 32]);
    assert_eq!(max_diff(&a, &direct), 0.0);
    assert_eq!(max_diff(&a, &b), 0.0);
    assert_eq!((enc.cache_stats().hits, enc.cache_stats().misses), (1, 1));
}

// ---- caches --------------------------------------------------------------------------------

#[test]
fn a_flood_of_unique_instructions_stays_under_the_byte_bound() {
    // Each instruction's embedding is (1, tokens, 32) f32: 128 bytes per token plus the text.
    let tok = T5Tokenizer::from_file(&fixture("t5_tokenizer.json"), RDT_MAX_TOKENS).unwrap();
    let mut cfg = T5Config::from_json(&golden_meta("t5_config")).unwrap();
    cfg.vocab_size = tok.vocab_size();
    let model = T5Encoder::random(&cfg, 3, &Device::Cpu, DType::F32).unwrap();
    let max_bytes = 16 * 1024;
    // The count bound alone (256, the service default) would hold the whole flood.
    let enc = CachedInstructionEncoder::new(
        InstructionEncoder::T5 {
            model: Box::new(model),
            tokenizer: tok,
        },
        256,
        max_bytes,
    );
    let mut peak = 0;
    for i in 0..60 {
        let text = format!(
            "pick up the cube number {i} {}",
            "and put it back ".repeat(i % 7)
        );
        enc.encode(&text).unwrap();
        let s = enc.cache_stats();
        assert!(
            s.bytes <= max_bytes,
            "instruction {i}: {} bytes cached",
            s.bytes
        );
        peak = peak.max(s.bytes);
    }
    let s = enc.cache_stats();
    assert_eq!(s.misses, 60);
    assert!(s.evictions > 0 && s.len > 1, "{s:?}");
    assert!(
        peak > max_bytes / 2,
        "the bound is used, not avoided: peak {peak}"
    );
    // The most recent instruction is still served from the cache.
    enc.encode(&format!(
        "pick up the cube number 59 {}",
        "and put it back ".repeat(59 % 7)
    ))
    .unwrap();
    assert_eq!(enc.cache_stats().hits, 1);
}

#[test]
fn lru_cache_evicts_least_recently_used() {
    let c: LruCache<u32, &str> = LruCache::new(2);
    c.insert(1, "a");
    c.insert(2, "b");
    assert_eq!(c.get(&1), Some("a"));
    c.insert(3, "c");
    assert_eq!(c.get(&2), None, "2 was least recently used");
    assert_eq!(c.get(&1), Some("a"));
    assert_eq!(c.get(&3), Some("c"));
    let s = c.stats();
    assert_eq!(
        (s.hits, s.misses, s.evictions, s.len, s.capacity),
        (3, 1, 1, 2, 2)
    );
    let off: LruCache<u32, u32> = LruCache::new(0);
    off.insert(1, 1);
    assert_eq!(off.get(&1), None);
}

#[test]
fn image_cache_skips_the_previous_requests_frames() {
    let tower = SiglipVision::random(&tiny_siglip_config(), 11, &Device::Cpu, DType::F32).unwrap();
    let reference =
        SiglipVision::random(&tiny_siglip_config(), 11, &Device::Cpu, DType::F32).unwrap();
    let enc = ImageEncoder::new(tower, 16);
    let (j0, j1, j2) = (golden_jpeg(0), golden_jpeg(1), golden_jpeg(2));
    let (j0, j1, j2) = (j0.as_slice(), j1.as_slice(), j2.as_slice());
    fn cams<'a>(ext: &'a [u8], right: &'a [u8]) -> CameraFrames<'a> {
        CameraFrames {
            exterior: Some(Frame::jpeg("cam_high", ext)),
            right_wrist: Some(Frame::jpeg("cam_right_wrist", right)),
            left_wrist: None,
        }
    }
    let first_prev = cams(j0, j1);
    let first_now = cams(j2, j0);
    let out1 = enc.encode_observation(&first_prev, &first_now).unwrap();
    assert_eq!(out1.dims(), &[1, 6 * 16, 64]);
    let s = enc.cache_stats();
    // Five distinct frames (the grey stand-in once for both missing left cameras).
    assert_eq!((s.hits, s.misses, s.len), (0, 5, 5));

    let second_now = cams(j1, j2);
    let out2 = enc.encode_observation(&first_now, &second_now).unwrap();
    let s = enc.cache_stats();
    assert_eq!(
        (s.hits, s.misses),
        (3, 7),
        "t-1 frames and the grey image come from the cache"
    );

    // Same tokens as encoding all six images in RDT's order without any cache.
    let pre = reference.preprocessor();
    let grey = pre.missing().unwrap();
    let imgs = [j2, j0]
        .iter()
        .map(|b| pre.preprocess_jpeg(b).unwrap())
        .collect::<Vec<_>>();
    let now = [j1, j2]
        .iter()
        .map(|b| pre.preprocess_jpeg(b).unwrap())
        .collect::<Vec<_>>();
    let order = vec![
        imgs[0].clone(),
        imgs[1].clone(),
        grey.clone(),
        now[0].clone(),
        now[1].clone(),
        grey,
    ];
    let want = reference
        .encode(&order)
        .unwrap()
        .reshape((1, 96, 64))
        .unwrap();
    assert!(max_diff(&out2, &want) < 1e-5, "{}", max_diff(&out2, &want));
}

#[test]
fn image_cache_is_bounded_and_unkeyed_frames_bypass_it() {
    let tower = SiglipVision::random(&tiny_siglip_config(), 5, &Device::Cpu, DType::F32).unwrap();
    let enc = ImageEncoder::new(tower, 2);
    let img = RgbImage::filled(30, 20, [10, 200, 30]).unwrap();
    let unkeyed = Frame {
        key: None,
        source: FrameSource::Rgb(&img),
    };
    let keyed = |k: u128| {
        Some(Frame {
            key: Some(FrameKey(k)),
            source: FrameSource::Rgb(&img),
        })
    };
    let out = enc
        .encode_frames(&[Some(unkeyed), keyed(7), keyed(8), keyed(9), None])
        .unwrap();
    assert_eq!(out.dims(), &[5, 16, 64]);
    // Identical pixels give identical features whatever the key.
    assert_eq!(max_diff(&out.get(0).unwrap(), &out.get(3).unwrap()), 0.0);
    let s = enc.cache_stats();
    assert_eq!((s.misses, s.len, s.evictions), (4, 2, 2));
    assert!(matches!(
        enc.encode_frames(&[]),
        Err(EncoderError::BadInput { .. })
    ));
    let broken = Frame {
        key: Some(FrameKey(1)),
        source: FrameSource::Jpeg(b"nope"),
    };
    assert!(matches!(
        enc.encode_frames(&[Some(broken)]),
        Err(EncoderError::Jpeg { .. })
    ));
}

#[test]
fn frame_keys_depend_on_camera_and_content() {
    let a = golden_jpeg(0);
    assert_eq!(
        FrameKey::of_jpeg("cam_high", &a),
        FrameKey::of_jpeg("cam_high", &a.clone())
    );
    assert_ne!(
        FrameKey::of_jpeg("cam_high", &a),
        FrameKey::of_jpeg("cam_left_wrist", &a)
    );
    let mut b = a.clone();
    b[1000] ^= 1;
    assert_ne!(
        FrameKey::of_jpeg("cam_high", &a),
        FrameKey::of_jpeg("cam_high", &b)
    );
}

#[test]
fn bf16_t5_stays_close_to_f32_and_cpu_siglip_refuses_bf16() {
    let g = load(&golden_path());
    let cfg = tiny_siglip_config();
    let w = WeightFiles::open(&[golden_path()]).unwrap();
    // candle's CPU conv2d has no bf16 kernel: a clear error at load time, not a failed request.
    assert!(matches!(
        SiglipVision::load(&cfg, w, "siglip.weights.", &Device::Cpu, DType::BF16),
        Err(EncoderError::Config { .. })
    ));

    let t5cfg = T5Config::from_json(&golden_meta("t5_config")).unwrap();
    let w = WeightFiles::open(&[golden_path()]).unwrap();
    let t5 = T5Encoder::load(&t5cfg, w, "t5.weights.", &Device::Cpu, DType::BF16).unwrap();
    let ids: Vec<Vec<u32>> = rows(&g["t5.inputs.input_ids"]);
    let mask: Vec<Vec<u8>> = rows(&g["t5.inputs.attention_mask"]);
    let out = t5.forward(&ids, Some(&mask)).unwrap();
    assert_eq!(out.dtype(), DType::BF16);
    // bf16 keeps ~3 significant digits through two blocks: a sanity bound (measured 4% of the
    // largest activation), not a parity check; a wrong computation is off by ~100%.
    let want = &g["t5.outputs.last_hidden_state"];
    let scale = values(want).iter().fold(0f32, |m, v| m.max(v.abs()));
    let err = max_diff(&out, want);
    assert!(
        err < 0.1 * scale,
        "t5 bf16 vs f32 golden: {err} (max |golden| {scale})"
    );
}
