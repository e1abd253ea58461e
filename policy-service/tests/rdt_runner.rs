//! The runner's behaviour beyond the golden files: weights written by `init-weights` load through
//! the user path, the per-frame cache gives the same chunk as the plain path, batches equal their
//! items run alone, and bad input is a typed error.

use std::path::PathBuf;
use std::process::Command;

use candle_core::{DType, Device, Tensor};
use policy_service::rdt::{
    Conditions, Frame, FrameId, Guidance, ImageInput, InitialNoise, InputError, PrefixTarget,
    RdtError, RdtRunner, RunnerConfig,
};

/// A tiny model with the official layout: 2 x 3 frames of 8 patches, real token widths.
fn tiny() -> RunnerConfig {
    let json = r#"{"action_dim":128,"pred_horizon":64,"state_token_dim":128,"lang_token_dim":4096,"img_token_dim":1152,
      "max_lang_cond_len":16,"img_cond_len":48,
      "img_pos_embed_config":[["image",[2,3,-8]]],"lang_pos_embed_config":[["lang",-16]],
      "lang_adaptor":"mlp2x_gelu","img_adaptor":"mlp2x_gelu","state_adaptor":"mlp3x_gelu",
      "noise_scheduler":{"num_train_timesteps":1000,"num_inference_timesteps":5},
      "rdt":{"hidden_size":64,"depth":4,"num_heads":4}}"#;
    RunnerConfig::from_json_str(json, "tiny").unwrap()
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("rdt-runner-test-{}-{name}", std::process::id()))
}

fn randn(shape: &[usize], seed: u64) -> Tensor {
    use rand::SeedableRng;
    use rand_distr::Distribution;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|_| rand_distr::StandardNormal.sample(&mut rng))
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// Batch-`b` inputs with per-item language lengths `lens` (padded to the longest).
fn inputs(cfg: &RunnerConfig, lens: &[usize], seed: u64) -> Conditions {
    let b = lens.len();
    let l = *lens.iter().max().unwrap();
    let mask: Vec<f32> = lens
        .iter()
        .flat_map(|&n| (0..l).map(move |i| if i < n { 1.0 } else { 0.0 }))
        .collect();
    let amask: Vec<f32> = (0..b * 128)
        .map(|i| if i % 128 < 14 { 1.0 } else { 0.0 })
        .collect();
    Conditions {
        lang_tokens: randn(&[b, l, cfg.lang_token_dim], seed),
        lang_mask: Some(Tensor::from_vec(mask, (b, l), &Device::Cpu).unwrap()),
        images: ImageInput::Tokens(randn(
            &[b, cfg.model.img_cond_len, cfg.img_token_dim],
            seed + 1,
        )),
        state: randn(&[b, 1, 128], seed + 2),
        action_mask: Tensor::from_vec(amask, (b, 1, 128), &Device::Cpu).unwrap(),
        ctrl_freqs: Tensor::from_vec(
            (0..b).map(|i| 25.0 - i as f32).collect::<Vec<_>>(),
            b,
            &Device::Cpu,
        )
        .unwrap(),
        noise: InitialNoise::Tensor(randn(&[b, 64, 128], seed + 3)),
    }
}

fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

#[test]
fn init_weights_file_loads_through_the_user_path() {
    let cfg = tiny();
    let path = tmp("init.safetensors");
    let n = RdtRunner::init_weights(cfg.clone(), 42, &path).unwrap();
    // embedders 8, position tables 3, 21 per block, final layer 5, adaptors 4 + 4 + 6.
    assert_eq!(n, 8 + 3 + 21 * 4 + 5 + 14);
    let loaded = RdtRunner::load(cfg.clone(), &path, &Device::Cpu, DType::F32).unwrap();
    let random = RdtRunner::random(cfg.clone(), 42, &Device::Cpu, DType::F32).unwrap();
    let other = RdtRunner::random(cfg.clone(), 43, &Device::Cpu, DType::F32).unwrap();
    let c = inputs(&cfg, &[5], 1);
    let a = loaded.predict(&c).unwrap();
    assert_eq!(max_abs(&a, &random.predict(&c).unwrap()), 0.0);
    assert!(max_abs(&a, &other.predict(&c).unwrap()) > 1e-3);
    let _ = std::fs::remove_file(path);
}

#[test]
fn cli_init_weights_and_verify() {
    let exe = env!("CARGO_BIN_EXE_policy-service");
    let cfg_path = tmp("config.json");
    std::fs::write(&cfg_path, tiny().to_hf_json()).unwrap();
    let out = tmp("cli.safetensors");
    let st = Command::new(exe)
        .args([
            "init-weights",
            "--model",
            cfg_path.to_str().unwrap(),
            "--seed",
            "3",
            "--out",
            out.to_str().unwrap(),
        ])
        .status()
        .unwrap();
    assert!(st.success());
    RdtRunner::load(tiny(), &out, &Device::Cpu, DType::F32).unwrap();
    // `verify` exits 0 on a golden file and non-zero on something that is not one.
    let golden = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/golden/dpm_solver_schedule.safetensors"
    );
    let ok = Command::new(exe)
        .args(["verify", "--golden", golden])
        .output()
        .unwrap();
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stdout)
    );
    assert!(String::from_utf8_lossy(&ok.stdout).contains("step4.prev_sample"));
    let bad = Command::new(exe)
        .args(["verify", "--golden", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    let _ = std::fs::remove_file(out);
    let _ = std::fs::remove_file(cfg_path);
}

#[test]
fn frame_cache_matches_the_token_path_and_hits_in_steady_state() {
    let cfg = tiny();
    let runner = RdtRunner::random(cfg.clone(), 7, &Device::Cpu, DType::F32).unwrap();
    let (per, slots) = cfg.model.frame_layout();
    assert_eq!((per, slots), (8, 6));
    let frames: Vec<Tensor> = (0..9)
        .map(|i| randn(&[per, cfg.img_token_dim], 100 + i))
        .collect();
    let request = |ids: &[usize]| {
        let fr: Vec<Frame> = ids
            .iter()
            .map(|&i| Frame {
                id: Some(FrameId(i as u64)),
                tokens: frames[i].clone(),
            })
            .collect();
        let toks: Vec<&Tensor> = ids.iter().map(|&i| &frames[i]).collect();
        let tokens = Tensor::cat(&toks, 0).unwrap().unsqueeze(0).unwrap();
        let mut c = inputs(&cfg, &[4], 9);
        c.images = ImageInput::Tokens(tokens);
        let plain = runner.predict(&c).unwrap();
        c.images = ImageInput::Frames(vec![fr]);
        (plain, runner.predict(&c).unwrap())
    };
    let (plain, cached) = request(&[0, 1, 2, 3, 4, 5]);
    assert!(
        max_abs(&plain, &cached) < 1e-5,
        "{}",
        max_abs(&plain, &cached)
    );
    assert_eq!(runner.frame_cache_stats().misses, 6);
    // Next request: the t frames (3, 4, 5) move to the t-1 slots.
    let (plain, cached) = request(&[3, 4, 5, 6, 7, 8]);
    assert!(max_abs(&plain, &cached) < 1e-5);
    let s = runner.frame_cache_stats();
    assert_eq!((s.hits, s.misses), (3, 9));
    // Frames without an id are computed but not cached.
    let mut c = inputs(&cfg, &[4], 9);
    c.images = ImageInput::Frames(vec![(0..6)
        .map(|i| Frame {
            id: None,
            tokens: frames[i].clone(),
        })
        .collect()]);
    runner.predict(&c).unwrap();
    assert_eq!(runner.frame_cache_stats().hits, 3);
}

#[test]
fn a_batch_equals_its_items_run_alone() {
    let cfg = tiny();
    let runner = RdtRunner::random(cfg.clone(), 8, &Device::Cpu, DType::F32).unwrap();
    let c = inputs(&cfg, &[7, 3], 5);
    let both = runner.predict(&c).unwrap();
    for (i, len) in [(0usize, 7usize), (1, 3)] {
        let item = |t: &Tensor| t.narrow(0, i, 1).unwrap();
        let mut ci = c.clone();
        ci.lang_tokens = item(&c.lang_tokens).narrow(1, 0, len).unwrap();
        ci.lang_mask = None;
        ci.images = match &c.images {
            ImageInput::Tokens(t) => ImageInput::Tokens(item(t)),
            ImageInput::Frames(_) => unreachable!(),
        };
        ci.state = item(&c.state);
        ci.action_mask = item(&c.action_mask);
        ci.ctrl_freqs = item(&c.ctrl_freqs);
        ci.noise = match &c.noise {
            InitialNoise::Tensor(t) => InitialNoise::Tensor(item(t)),
            InitialNoise::Seed(_) => unreachable!(),
        };
        let alone = runner.predict(&ci).unwrap();
        let d = max_abs(&item(&both), &alone);
        assert!(d < 1e-5, "item {i}: {d}");
    }
    // The masked positions of item 1 really are ignored: changing them changes nothing...
    let mut c2 = c.clone();
    let pad = Tensor::zeros((1, 4, cfg.lang_token_dim), DType::F32, &Device::Cpu).unwrap();
    let row1 = Tensor::cat(
        &[
            &c.lang_tokens
                .narrow(0, 1, 1)
                .unwrap()
                .narrow(1, 0, 3)
                .unwrap(),
            &pad,
        ],
        1,
    )
    .unwrap();
    c2.lang_tokens = Tensor::cat(&[&c.lang_tokens.narrow(0, 0, 1).unwrap(), &row1], 0).unwrap();
    assert!(max_abs(&both, &runner.predict(&c2).unwrap()) < 1e-5);
    // ...while dropping the mask does.
    c2.lang_mask = None;
    assert!(max_abs(&both, &runner.predict(&c2).unwrap()) > 1e-4);
}

#[test]
fn output_is_masked_and_seeded_noise_is_deterministic() {
    let cfg = tiny();
    let runner = RdtRunner::random(cfg.clone(), 9, &Device::Cpu, DType::F32).unwrap();
    let mut c = inputs(&cfg, &[3], 2);
    c.noise = InitialNoise::Seed(11);
    let a = runner.predict(&c).unwrap();
    assert_eq!(a.dims(), &[1, 64, 128]);
    assert_eq!(max_abs(&a, &runner.predict(&c).unwrap()), 0.0);
    let v = a.to_vec3::<f32>().unwrap();
    assert!(v[0].iter().all(|row| row[14..].iter().all(|&x| x == 0.0)));
    assert!(v[0].iter().any(|row| row[..14].iter().any(|&x| x != 0.0)));
    c.noise = InitialNoise::Seed(12);
    assert!(max_abs(&a, &runner.predict(&c).unwrap()) > 1e-4);
}

#[test]
fn generic_candle_path_matches_the_cpu_kernels() {
    // f64 takes the plain candle ops (the path other devices use); f32 the fused CPU kernels.
    let cfg = tiny();
    let fast = RdtRunner::random(cfg.clone(), 4, &Device::Cpu, DType::F32).unwrap();
    let generic = RdtRunner::random(cfg.clone(), 4, &Device::Cpu, DType::F64).unwrap();
    let c = inputs(&cfg, &[3], 2);
    let a = fast.predict(&c).unwrap();
    let b = generic.predict(&c).unwrap().to_dtype(DType::F32).unwrap();
    let d = max_abs(&a, &b);
    assert!(d < 1e-4, "{d}");
}

#[test]
fn bf16_runs_close_to_f32() {
    let cfg = tiny();
    let f = RdtRunner::random(cfg.clone(), 4, &Device::Cpu, DType::F32).unwrap();
    let h = RdtRunner::random(cfg.clone(), 4, &Device::Cpu, DType::BF16).unwrap();
    let c = inputs(&cfg, &[3], 2);
    let a = f.predict(&c).unwrap();
    let b = h.predict(&c).unwrap();
    assert_eq!(b.dtype(), DType::BF16);
    let d = max_abs(&a, &b.to_dtype(DType::F32).unwrap());
    // bf16 rounding gives about 0.03 here; ignoring the language mask (0.12) or the wrong
    // RmsNorm (0.22) must not pass, so the bound is twice the rounding, not 0.25.
    assert!(d < 0.06, "{d}");
}

fn input_err(r: Result<Tensor, RdtError>) -> InputError {
    match r {
        Err(RdtError::Input(e)) => e,
        Err(e) => panic!("expected an input error, got {e}"),
        Ok(_) => panic!("expected an input error, got a chunk"),
    }
}

#[test]
fn bad_inputs_are_typed_errors() {
    let cfg = tiny();
    let runner = RdtRunner::random(cfg.clone(), 1, &Device::Cpu, DType::F32).unwrap();
    let good = inputs(&cfg, &[3, 2], 1);
    runner.predict(&good).unwrap();

    let mut c = good.clone();
    c.images = ImageInput::Tokens(randn(&[2, 47, 1152], 1));
    assert!(matches!(
        input_err(runner.predict(&c)),
        InputError::TokenCount {
            what: "img_tokens",
            expected: 48,
            got: 47
        }
    ));

    let mut c = good.clone();
    c.lang_tokens = randn(&[2, 17, 4096], 1);
    c.lang_mask = None;
    assert!(matches!(
        input_err(runner.predict(&c)),
        InputError::TokenCount { .. }
    ));

    let mut c = good.clone();
    c.state = randn(&[1, 1, 128], 1);
    assert!(matches!(
        input_err(runner.predict(&c)),
        InputError::BatchMismatch {
            what: "state",
            expected: 2,
            got: 1
        }
    ));

    let mut c = good.clone();
    c.ctrl_freqs = Tensor::new(&[25f32], &Device::Cpu).unwrap();
    assert!(matches!(
        input_err(runner.predict(&c)),
        InputError::BatchMismatch {
            what: "ctrl_freqs",
            ..
        }
    ));

    let mut c = good.clone();
    c.lang_tokens = c.lang_tokens.narrow(2, 0, 4095).unwrap();
    assert!(matches!(
        input_err(runner.predict(&c)),
        InputError::Shape {
            what: "lang_tokens",
            ..
        }
    ));

    let mut c = good.clone();
    let mut s = c.state.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    s[5] = f32::NAN;
    c.state = Tensor::from_vec(s, (2, 1, 128), &Device::Cpu).unwrap();
    assert!(matches!(
        input_err(runner.predict(&c)),
        InputError::NonFinite { what: "state" }
    ));

    let mut c = good.clone();
    c.lang_mask =
        Some(Tensor::from_vec(vec![1f32, 1., 1., 0., 0., 0.], (2, 3), &Device::Cpu).unwrap());
    assert!(matches!(
        input_err(runner.predict(&c)),
        InputError::AllMasked { item: 1 }
    ));

    let mut c = good.clone();
    c.images = ImageInput::Frames(vec![vec![], vec![]]);
    assert!(matches!(
        input_err(runner.predict(&c)),
        InputError::TokenCount {
            expected: 6,
            got: 0,
            ..
        }
    ));

    let mut c = good.clone();
    c.noise = InitialNoise::Tensor(randn(&[2, 63, 128], 1));
    assert!(matches!(
        input_err(runner.predict(&c)),
        InputError::Shape { what: "noise", .. }
    ));
}

/// Mean |a - b| over steps `steps` and the 14 used slots of batch item `item`.
fn mean_err(a: &[Vec<Vec<f32>>], b: &[f32], item: usize, steps: std::ops::Range<usize>) -> f32 {
    let n = steps.len() * 14;
    steps
        .flat_map(|i| (0..14).map(move |s| (i, s)))
        .map(|(i, s)| (a[item][i][s] - b[i * 128 + s]).abs())
        .sum::<f32>()
        / n as f32
}

#[test]
fn guidance_makes_the_chunk_continue_the_committed_prefix() {
    let cfg = tiny();
    let runner = RdtRunner::random(cfg.clone(), 5, &Device::Cpu, DType::F32).unwrap();
    let c = inputs(&cfg, &[3, 2], 40);
    // A smooth trajectory the random model knows nothing about: 40 steps, the first 8 committed.
    let (steps, committed) = (40, 8);
    let target: Vec<f32> = (0..steps * 128)
        .map(|k| {
            let (i, s) = (k / 128, k % 128);
            if s < 14 {
                0.5 * (0.1 * i as f32 + s as f32).sin()
            } else {
                0.0
            }
        })
        .collect();
    let prefix = PrefixTarget {
        values: &target,
        steps,
        committed,
    };
    let g = Guidance::new(&[Some(prefix), None], 64, 128, &Device::Cpu).unwrap();
    let guided = runner
        .predict_guided(&c, &g, None)
        .unwrap()
        .to_vec3::<f32>()
        .unwrap();
    let plain = runner.predict(&c).unwrap().to_vec3::<f32>().unwrap();

    let committed_guided = mean_err(&guided, &target, 0, 0..committed);
    let committed_plain = mean_err(&plain, &target, 0, 0..committed);
    assert!(
        committed_plain > 0.1,
        "the model alone is far from it: {committed_plain}"
    );
    assert!(
        committed_guided < 1e-5,
        "committed steps are the prefix: {committed_guided}"
    );
    // The first steps after the committed ones (where the reply starts) follow it closely.
    let next_guided = mean_err(&guided, &target, 0, committed..committed + 4);
    let next_plain = mean_err(&plain, &target, 0, committed..committed + 4);
    assert!(
        next_guided < 0.3 * next_plain,
        "the seam: {next_guided} guided vs {next_plain}"
    );
    // Past the prefix the chunk is the model's own; the unguided item is untouched.
    assert_eq!(guided[1], plain[1]);
}

/// The vector-Jacobian form's gradient is the network's: `u . J^T v` equals the central finite
/// difference `v . (f(x + e u) - f(x - e u)) / 2e` of the same differentiable forward.
#[test]
fn the_guidance_vjp_matches_finite_differences() {
    use policy_service::train::model::GradNet;
    let cfg = tiny();
    let file = tmp("vjp.safetensors");
    RdtRunner::init_weights(cfg.clone(), 9, &file).unwrap();
    let net = GradNet::from_file(&cfg, &file, &Device::Cpu).unwrap();
    let c = inputs(&cfg, &[3], 60);
    let ImageInput::Tokens(img) = &c.images else {
        unreachable!()
    };
    let freqs = c.ctrl_freqs.to_vec1::<f32>().unwrap();
    let cond = net
        .conditions(
            &c.lang_tokens,
            c.lang_mask.as_ref().unwrap(),
            img,
            &c.state,
            &c.action_mask,
            freqs,
        )
        .unwrap();
    let x = randn(&[1, 64, 128], 61);
    let v = randn(&[1, 64, 128], 62);
    let u = randn(&[1, 64, 128], 63);
    let t = 400.0;
    let (_, jt_v) = net.x0_vjp(&cond, &x, t, |_| Ok(v.clone())).unwrap();
    let dot = |a: &Tensor, b: &Tensor| {
        (a * b)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64
    };
    let analytic = dot(&u, &jt_v);
    let e = 1e-2;
    let at = |s: f64| {
        let xs = (&x + (&u * s).unwrap()).unwrap();
        net.x0_vjp(&cond, &xs, t, |x0| x0.zeros_like()).unwrap().0
    };
    let numeric = (dot(&v, &at(e)) - dot(&v, &at(-e))) / (2.0 * e);
    assert!(
        analytic.abs() > 1e-3,
        "a gradient that says something: {analytic}"
    );
    assert!(
        (analytic - numeric).abs() < 0.02 * analytic.abs().max(numeric.abs()),
        "J^T v {analytic} vs finite differences {numeric}"
    );
    std::fs::remove_file(&file).ok();
}
