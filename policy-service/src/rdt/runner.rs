//! `RDTRunner.predict_action`: adaptors, state token, the DPM-Solver++ sampling loop over 64
//! noisy action tokens, and the final action mask.
//!
//! Everything that does not change across denoising steps (the language and image adaptors and
//! every block's cross-attention K/V) is computed once per chunk. Image K/V can also come from a
//! per-frame cache ([`ImageInput::Frames`]) so consecutive requests only project new frames.

use std::path::Path;
use std::sync::{Mutex, OnceLock};

use candle_core::{DType, Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::adaptor::Adaptor;
use super::attention::CondKv;
use super::config::RunnerConfig;
use super::error::{check_dims, check_finite, InputError, Result};
use super::frame_cache::{FrameCacheStats, FrameId, FrameKvCache};
use super::guidance::{Guidance, VjpGuide};
use super::model::{CondKind, PreparedConditions, Rdt};
use super::scheduler::{DpmSolver, NoiseSchedule};
use super::trace::{record, Trace};
use crate::kernels::{Gemm, GemmPlan};
use crate::weights::{save_safetensors, StateDict, VarPath, VarStore};

/// Execution options that do not change the model's meaning.
#[derive(Debug, Clone, Copy)]
pub struct RunnerOptions {
    /// Matrix-multiply backends of the linear layers.
    pub gemm: GemmPlan,
    /// Frames kept in the per-frame image K/V cache (0 disables it).
    pub frame_cache_frames: usize,
}

impl Default for RunnerOptions {
    fn default() -> Self {
        RunnerOptions {
            gemm: GemmPlan::default(),
            frame_cache_frames: 12,
        }
    }
}

/// One camera frame's image tokens for [`ImageInput::Frames`].
#[derive(Debug, Clone)]
pub struct Frame {
    /// Cache key; `None` computes the frame without caching it.
    pub id: Option<FrameId>,
    /// (frame_tokens, img_token_dim), e.g. (729, 1152) SigLIP patch features.
    pub tokens: Tensor,
}

/// The image condition of a request.
#[derive(Debug, Clone)]
pub enum ImageInput {
    /// All image tokens at once: (B, img_cond_len, img_token_dim).
    Tokens(Tensor),
    /// Per batch item, one frame per slot in the official order (history-major, then camera:
    /// `[ext_{t-1}, right_{t-1}, left_{t-1}, ext_t, right_t, left_t]`).
    Frames(Vec<Vec<Frame>>),
}

/// Where the initial noisy action chunk comes from.
#[derive(Debug, Clone)]
pub enum InitialNoise {
    /// Standard normal draws from ChaCha8 seeded with this value.
    Seed(u64),
    /// Given noise of shape (B, horizon, action_dim).
    Tensor(Tensor),
}

/// Inputs of one `predict` call (batch B).
#[derive(Debug, Clone)]
pub struct Conditions {
    /// Instruction embeddings (B, L, lang_token_dim), 1 <= L <= max_lang_cond_len.
    pub lang_tokens: Tensor,
    /// (B, L), non-zero = valid token; `None` = all valid.
    pub lang_mask: Option<Tensor>,
    pub images: ImageInput,
    /// Proprioception in the unified space (B, 1, state_token_dim).
    pub state: Tensor,
    /// 0/1 mask of the dimensions in use (B, 1, state_token_dim).
    pub action_mask: Tensor,
    /// Control frequency in Hz (B,).
    pub ctrl_freqs: Tensor,
    pub noise: InitialNoise,
}

/// The RDT policy: transformer, adaptors and sampler.
pub struct RdtRunner {
    cfg: RunnerConfig,
    model: Rdt,
    lang_adaptor: Adaptor,
    img_adaptor: Adaptor,
    state_adaptor: Adaptor,
    schedule: NoiseSchedule,
    solver: DpmSolver,
    device: Device,
    dtype: DType,
    frames: Mutex<FrameKvCache>,
    /// Per image block: `W_kv img_pos + b_kv`, (img_cond_len, 2H). Built on first frame use.
    pos_kv: OnceLock<Vec<Tensor>>,
}

impl std::fmt::Debug for RdtRunner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RdtRunner")
            .field("cfg", &self.cfg)
            .field("device", &self.device)
            .field("dtype", &self.dtype)
            .finish_non_exhaustive()
    }
}

impl RdtRunner {
    /// Loads weights from a safetensors file or an official `pytorch_model.bin`, strictly.
    pub fn load(
        cfg: RunnerConfig,
        weights: &Path,
        device: &Device,
        dtype: DType,
    ) -> Result<RdtRunner> {
        Self::load_with(cfg, weights, device, dtype, RunnerOptions::default())
    }

    /// [`RdtRunner::load`] with execution options.
    pub fn load_with(
        cfg: RunnerConfig,
        weights: &Path,
        device: &Device,
        dtype: DType,
        opts: RunnerOptions,
    ) -> Result<RdtRunner> {
        Self::from_state_dict(cfg, StateDict::open(weights)?, device, dtype, opts)
    }

    /// Builds from named tensors (the `RDTRunner` state-dict names), strictly.
    pub fn from_state_dict(
        cfg: RunnerConfig,
        dict: StateDict,
        device: &Device,
        dtype: DType,
        opts: RunnerOptions,
    ) -> Result<RdtRunner> {
        let vs = VarStore::from_dict(dict, dtype, device);
        let runner = Self::build(&vs.root(), cfg, opts)?;
        vs.finish()?;
        Ok(runner)
    }

    /// Seeded random weights in the official layout (tests, demos, benchmarks).
    pub fn random(
        cfg: RunnerConfig,
        seed: u64,
        device: &Device,
        dtype: DType,
    ) -> Result<RdtRunner> {
        Self::random_with(cfg, seed, device, dtype, RunnerOptions::default())
    }

    /// [`RdtRunner::random`] with execution options.
    pub fn random_with(
        cfg: RunnerConfig,
        seed: u64,
        device: &Device,
        dtype: DType,
        opts: RunnerOptions,
    ) -> Result<RdtRunner> {
        let vs = VarStore::random(seed, dtype, device);
        let runner = Self::build(&vs.root(), cfg, opts)?;
        drop(vs.finish()?);
        Ok(runner)
    }

    /// Writes seeded random f32 weights for `cfg` as safetensors in the official layout;
    /// returns the number of tensors written.
    pub fn init_weights(cfg: RunnerConfig, seed: u64, out: &Path) -> Result<usize> {
        let vs = VarStore::random_recorded(seed, DType::F32, &Device::Cpu);
        // Plain weights: packing them for the GEMM would only cost time and memory here.
        let opts = RunnerOptions {
            gemm: GemmPlan::from(Gemm::Candle),
            ..RunnerOptions::default()
        };
        drop(Self::build(&vs.root(), cfg, opts)?);
        let tensors = vs.finish()?;
        save_safetensors(&tensors, out)?;
        Ok(tensors.len())
    }

    fn build(vp: &VarPath, cfg: RunnerConfig, opts: RunnerOptions) -> Result<RdtRunner> {
        opts.gemm.ensure_built()?;
        cfg.model.validate("runner")?;
        if cfg.model.output_dim != cfg.state_token_dim {
            return Err(super::config::ConfigError::Invalid {
                origin: "runner".into(),
                key: "action_dim".into(),
                problem: "must equal state_token_dim (noisy actions go through the state adaptor)"
                    .into(),
            }
            .into());
        }
        let h = cfg.model.hidden_size;
        let g = opts.gemm;
        let model = Rdt::new(&vp.pp("model"), &cfg.model, g)?;
        let lang_adaptor = Adaptor::new(
            &vp.pp("lang_adaptor"),
            cfg.lang_adaptor,
            cfg.lang_token_dim,
            h,
            g.step,
        )?;
        // The image adaptor only sees image tokens (4374 per item).
        let img_adaptor = Adaptor::new(
            &vp.pp("img_adaptor"),
            cfg.img_adaptor,
            cfg.img_token_dim,
            h,
            g.bulk,
        )?;
        let state_adaptor = Adaptor::new(
            &vp.pp("state_adaptor"),
            cfg.state_adaptor,
            2 * cfg.state_token_dim,
            h,
            g.step,
        )?;
        let schedule = NoiseSchedule::squaredcos_cap_v2(cfg.scheduler.num_train_timesteps)?;
        let solver = DpmSolver::new(&schedule, cfg.scheduler.num_inference_timesteps)?;
        Ok(RdtRunner {
            model,
            lang_adaptor,
            img_adaptor,
            state_adaptor,
            schedule,
            solver,
            device: vp.device().clone(),
            dtype: vp.dtype(),
            frames: Mutex::new(FrameKvCache::new(opts.frame_cache_frames)),
            pos_kv: OnceLock::new(),
            cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &RunnerConfig {
        &self.cfg
    }

    /// The transformer.
    pub fn model(&self) -> &Rdt {
        &self.model
    }

    /// The training noise schedule (for DDPM `add_noise`).
    pub fn noise_schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }

    /// The sampler schedule in use.
    pub fn solver(&self) -> &DpmSolver {
        &self.solver
    }

    /// Uses `n` denoising steps from now on.
    pub fn set_inference_steps(&mut self, n: usize) -> Result<()> {
        self.solver = DpmSolver::new(&self.schedule, n)?;
        self.cfg.scheduler.num_inference_timesteps = n;
        Ok(())
    }

    /// Weight dtype.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Device.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Counters of the per-frame image cache.
    pub fn frame_cache_stats(&self) -> FrameCacheStats {
        self.frames.lock().map(|c| c.stats()).unwrap_or_default()
    }

    /// Drops all cached frames.
    pub fn clear_frame_cache(&self) {
        if let Ok(mut c) = self.frames.lock() {
            c.clear();
        }
    }

    /// Computes the positional part of the image K/V now rather than on the first frame request
    /// (it costs about one full image projection).
    pub fn warm_frame_cache(&self) -> Result<()> {
        self.pos_kv().map(|_| ())
    }

    /// Predicts an action chunk (B, horizon, action_dim), masked by the action mask.
    pub fn predict(&self, c: &Conditions) -> Result<Tensor> {
        self.predict_traced(c, None)
    }

    /// [`RdtRunner::predict`], recording `lang_cond`, `img_cond`, `state_traj`, `timesteps`,
    /// `sigmas` and `step{i}.{sample,model_input,model_output,prev_sample}`.
    pub fn predict_traced(&self, c: &Conditions, trace: Option<&mut Trace>) -> Result<Tensor> {
        self.sample(c, None, trace)
    }

    /// [`RdtRunner::predict`] with real-time-chunking guidance: each step's x0 prediction is
    /// pulled towards the prefix the robot executes ([`Guidance`], shaped for this batch), with
    /// the identity Jacobian, or with the true one when `vjp` computes the prediction.
    pub fn predict_guided(
        &self,
        c: &Conditions,
        guidance: &Guidance,
        vjp: Option<&dyn VjpGuide>,
    ) -> Result<Tensor> {
        self.sample(c, Some((guidance, vjp)), None)
    }

    fn sample(
        &self,
        c: &Conditions,
        guidance: Option<(&Guidance, Option<&dyn VjpGuide>)>,
        mut trace: Option<&mut Trace>,
    ) -> Result<Tensor> {
        let b = self.validate(c)?;
        let dt = self.dtype;
        let h = self.cfg.model.horizon;
        if let Some((g, _)) = guidance {
            let d = self.cfg.model.output_dim;
            check_dims(&g.target, "guidance target", &[Some(b), Some(h), Some(d)])?;
            check_dims(&g.weights, "guidance weights", &[Some(b), Some(h), Some(1)])?;
        }
        let lang = c.lang_tokens.to_dtype(dt)?;
        let lang_cond = self.lang_adaptor.forward(&lang)?;
        record(&mut trace, || "lang_cond".into(), &lang_cond);
        let lang_kv = self.model.lang_kv(&lang_cond, c.lang_mask.as_ref())?;
        let img_kv = match &c.images {
            ImageInput::Tokens(t) => {
                let img_cond = self.img_adaptor.forward(&t.to_dtype(dt)?)?;
                record(&mut trace, || "img_cond".into(), &img_cond);
                self.model.img_kv(&img_cond)?
            }
            ImageInput::Frames(items) => self.frames_kv(items)?,
        };
        let cond = PreparedConditions::interleave(lang_kv, img_kv);

        let action_mask = c.action_mask.to_dtype(dt)?;
        let state_tokens = Tensor::cat(&[&c.state.to_dtype(dt)?, &action_mask], 2)?;
        let state_traj = self.state_adaptor.forward(&state_tokens)?;
        record(&mut trace, || "state_traj".into(), &state_traj);

        let timesteps: Vec<f32> = self.solver.timesteps().iter().map(|&t| t as f32).collect();
        if trace.is_some() {
            let ts = Tensor::new(timesteps.as_slice(), &self.device)?;
            record(&mut trace, || "timesteps".into(), &ts);
            let sg = Tensor::new(self.solver.sigmas(), &self.device)?;
            record(&mut trace, || "sigmas".into(), &sg);
        }

        let dims = (b, h, self.cfg.model.output_dim);
        let mut sample = match &c.noise {
            InitialNoise::Tensor(t) => t.to_dtype(dt)?,
            InitialNoise::Seed(seed) => {
                let mut rng = ChaCha8Rng::seed_from_u64(*seed);
                let v: Vec<f32> = (0..b * h * dims.2)
                    .map(|_| StandardNormal.sample(&mut rng))
                    .collect();
                Tensor::from_vec(v, dims, &self.device)?.to_dtype(dt)?
            }
        };
        let mask = action_mask.broadcast_as(dims)?.contiguous()?;
        let freqs = c.ctrl_freqs.to_dtype(DType::F32)?;
        let mut sampler = self.solver.start();
        while let Some(t) = sampler.timestep() {
            let i = sampler.step_index();
            record(&mut trace, || format!("step{i}.sample"), &sample);
            let out = match guidance {
                Some((g, Some(vjp))) => vjp.guided_x0(&sample, t, g)?.to_dtype(dt)?,
                _ => {
                    let action_traj = self
                        .state_adaptor
                        .forward(&Tensor::cat(&[&sample, &mask], 2)?)?;
                    let x = Tensor::cat(&[&state_traj, &action_traj], 1)?;
                    record(&mut trace, || format!("step{i}.model_input"), &x);
                    let t = Tensor::new(&[t as f32], &self.device)?;
                    let out = self.model.forward_prepared(&x, &freqs, &t, &cond, None)?;
                    record(&mut trace, || format!("step{i}.model_output"), &out);
                    match guidance {
                        Some((g, None)) => g.identity(&out)?,
                        _ => out,
                    }
                }
            };
            sample = sampler.step(&out, &sample)?.to_dtype(dt)?;
            record(&mut trace, || format!("step{i}.prev_sample"), &sample);
        }
        Ok((sample * mask)?)
    }

    /// Checks every input against the config; returns the batch size.
    fn validate(&self, c: &Conditions) -> Result<usize> {
        let cfg = &self.cfg;
        let d = check_dims(
            &c.lang_tokens,
            "lang_tokens",
            &[None, None, Some(cfg.lang_token_dim)],
        )?;
        let (b, l) = (d[0], d[1]);
        if b == 0 {
            return Err(InputError::EmptyBatch.into());
        }
        if l == 0 || l > cfg.model.max_lang_cond_len {
            return Err(InputError::TokenCount {
                what: "lang_tokens (1..=max_lang_cond_len)",
                expected: cfg.model.max_lang_cond_len,
                got: l,
            }
            .into());
        }
        check_finite(&c.lang_tokens, "lang_tokens")?;
        if let Some(m) = &c.lang_mask {
            let md = m.dims();
            if md.first() != Some(&b) && md.len() == 2 {
                return Err(InputError::BatchMismatch {
                    what: "lang_mask",
                    expected: b,
                    got: md[0],
                }
                .into());
            }
            check_dims(m, "lang_mask", &[Some(b), Some(l)])?;
            let rows = m.to_dtype(DType::F32)?.to_vec2::<f32>()?;
            for (item, row) in rows.iter().enumerate() {
                if row.iter().any(|v| !v.is_finite()) {
                    return Err(InputError::NonFinite { what: "lang_mask" }.into());
                }
                if row.iter().all(|&v| v == 0.0) {
                    return Err(InputError::AllMasked { item }.into());
                }
            }
        }
        match &c.images {
            ImageInput::Tokens(t) => {
                let d = check_dims(t, "img_tokens", &[None, None, Some(cfg.img_token_dim)])?;
                batch_eq("img_tokens", b, d[0])?;
                if d[1] != cfg.model.img_cond_len {
                    return Err(InputError::TokenCount {
                        what: "img_tokens",
                        expected: cfg.model.img_cond_len,
                        got: d[1],
                    }
                    .into());
                }
                check_finite(t, "img_tokens")?;
            }
            ImageInput::Frames(items) => {
                batch_eq("image frames", b, items.len())?;
                let (per, slots) = cfg.model.frame_layout();
                for frames in items {
                    if frames.len() != slots {
                        return Err(InputError::TokenCount {
                            what: "image frames per batch item",
                            expected: slots,
                            got: frames.len(),
                        }
                        .into());
                    }
                    for f in frames {
                        check_dims(
                            &f.tokens,
                            "frame tokens",
                            &[Some(per), Some(cfg.img_token_dim)],
                        )?;
                        check_finite(&f.tokens, "frame tokens")?;
                    }
                }
            }
        }
        let s = cfg.state_token_dim;
        let d = check_dims(&c.state, "state", &[None, Some(1), Some(s)])?;
        batch_eq("state", b, d[0])?;
        check_finite(&c.state, "state")?;
        let d = check_dims(&c.action_mask, "action_mask", &[None, Some(1), Some(s)])?;
        batch_eq("action_mask", b, d[0])?;
        check_finite(&c.action_mask, "action_mask")?;
        let d = check_dims(&c.ctrl_freqs, "ctrl_freqs", &[None])?;
        batch_eq("ctrl_freqs", b, d[0])?;
        check_finite(&c.ctrl_freqs, "ctrl_freqs")?;
        if let InitialNoise::Tensor(n) = &c.noise {
            let d = check_dims(
                n,
                "noise",
                &[None, Some(cfg.model.horizon), Some(cfg.model.output_dim)],
            )?;
            batch_eq("noise", b, d[0])?;
            check_finite(n, "noise")?;
        }
        Ok(b)
    }

    /// `W_kv img_pos + b_kv` per image block.
    fn pos_kv(&self) -> Result<&Vec<Tensor>> {
        if let Some(v) = self.pos_kv.get() {
            return Ok(v);
        }
        let pos = self.model.img_pos_embed().squeeze(0)?;
        let v = self
            .model
            .blocks_of(CondKind::Image)
            .map(|blk| blk.cross_attn().kv_linear().forward(&pos))
            .collect::<Result<Vec<_>>>()?;
        // Another thread may have won the race; either value is the same.
        Ok(self.pos_kv.get_or_init(|| v))
    }

    /// Image K/V per image block from per-frame tokens, using and filling the frame cache.
    fn frames_kv(&self, items: &[Vec<Frame>]) -> Result<Vec<CondKv>> {
        let pos_kv = self.pos_kv()?;
        // Look up every frame; collect the ones to compute.
        let mut per_frame: Vec<Vec<Option<Vec<Tensor>>>> = Vec::with_capacity(items.len());
        let mut todo: Vec<(usize, usize)> = Vec::new();
        {
            let mut cache = self
                .frames
                .lock()
                .map_err(|_| candle_core::Error::Msg("frame cache poisoned".into()))?;
            for (bi, frames) in items.iter().enumerate() {
                let mut row = Vec::with_capacity(frames.len());
                for (si, f) in frames.iter().enumerate() {
                    let hit = f.id.and_then(|id| cache.get(id));
                    if hit.is_none() {
                        todo.push((bi, si));
                    }
                    row.push(hit);
                }
                per_frame.push(row);
            }
        }
        if !todo.is_empty() {
            // One batched adaptor + projection over all new frames.
            let tokens: Vec<Tensor> = todo
                .iter()
                .map(|&(bi, si)| items[bi][si].tokens.to_dtype(self.dtype))
                .collect::<candle_core::Result<_>>()?;
            let per = tokens[0].dims()[0];
            let adapted = self.img_adaptor.forward(&Tensor::cat(&tokens, 0)?)?;
            let projected: Vec<Tensor> = self
                .model
                .blocks_of(CondKind::Image)
                .map(|blk| blk.cross_attn().kv_linear().forward_no_bias(&adapted))
                .collect::<Result<_>>()?;
            let mut cache = self
                .frames
                .lock()
                .map_err(|_| candle_core::Error::Msg("frame cache poisoned".into()))?;
            for (n, &(bi, si)) in todo.iter().enumerate() {
                let v: Vec<Tensor> = projected
                    .iter()
                    .map(|p| p.narrow(0, n * per, per)?.contiguous())
                    .collect::<candle_core::Result<_>>()?;
                if let Some(id) = items[bi][si].id {
                    cache.insert(id, v.clone());
                }
                per_frame[bi][si] = Some(v);
            }
        }
        let per_frame: Vec<Vec<Vec<Tensor>>> = per_frame
            .into_iter()
            .map(|row| row.into_iter().collect::<Option<Vec<_>>>())
            .collect::<Option<_>>()
            .ok_or_else(|| candle_core::Error::Msg("frame K/V missing after projection".into()))?;
        self.model
            .blocks_of(CondKind::Image)
            .zip(pos_kv)
            .enumerate()
            .map(|(j, (blk, pos))| {
                let parts: Vec<Vec<Tensor>> = per_frame
                    .iter()
                    .map(|row| row.iter().map(|f| f[j].clone()).collect())
                    .collect();
                blk.cross_attn().cond_kv_from_parts(&parts, Some(pos))
            })
            .collect()
    }
}

fn batch_eq(what: &'static str, expected: usize, got: usize) -> Result<()> {
    if expected == got {
        Ok(())
    } else {
        Err(InputError::BatchMismatch {
            what,
            expected,
            got,
        }
        .into())
    }
}
