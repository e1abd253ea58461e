//! Model and runner configuration: the official presets, custom sizes, and the JSON formats they
//! come in (the Hugging Face `config.json` and the golden files' `rdt_config` / `runner_config`).
//!
//! The formats are read with serde derive; errors name the key by its path in the JSON
//! (`rdt.depth`, `noise_scheduler.beta_schedule`).

use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;

/// A configuration that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("config {origin}: missing key `{key}`")]
    Missing { origin: String, key: String },
    #[error("config {origin}: key `{key}` {problem}")]
    Invalid {
        origin: String,
        key: String,
        problem: String,
    },
    #[error("config {origin}: not valid JSON: {source}")]
    Json {
        origin: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("config {path}: cannot read: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("unknown model `{0}`: use rdt-1b, rdt-170m or a path to a config.json")]
    UnknownModel(String),
}

/// Which normalisation the blocks use.
///
/// RDT was trained with timm 1.0.3, whose `RmsNorm` computes `x * rsqrt(var(x, unbiased) + eps) * w`
/// (rdt.md section 0). `TrueRms` is `x * rsqrt(mean(x^2) + eps) * w`, as timm >= 1.0.13 computes it.
/// In JSON (`rms_norm`): `"timm_var"` or `"rms"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
pub enum NormKind {
    #[default]
    #[serde(rename = "timm_var")]
    TimmVar,
    #[serde(rename = "rms")]
    TrueRms,
}

/// The size of one entry of a position-embedding config: a length, or a grid for images.
/// Negative values mean "this many tokens, no positional variation along this axis".
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
#[serde(untagged, expecting = "a token count or a list of token counts")]
pub enum PosSize {
    Len(i64),
    Grid(Vec<i64>),
}

/// One `(modality, size)` entry, e.g. `("image", [2, 3, -729])` or `("lang", -1024)`; in JSON a
/// `[name, size]` pair.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize, Serialize)]
#[serde(try_from = "(String, PosSize)", into = "(String, PosSize)")]
pub struct PosEntry {
    pub modality: String,
    pub size: PosSize,
}

impl From<PosEntry> for (String, PosSize) {
    fn from(e: PosEntry) -> Self {
        (e.modality, e.size)
    }
}

impl TryFrom<(String, PosSize)> for PosEntry {
    type Error = String;

    fn try_from((modality, size): (String, PosSize)) -> Result<Self, String> {
        if matches!(&size, PosSize::Grid(g) if g.is_empty()) || size == PosSize::Len(0) {
            return Err(format!("entry `{modality}` covers no tokens"));
        }
        Ok(PosEntry { modality, size })
    }
}

impl PosEntry {
    /// Number of tokens this entry covers.
    pub fn token_count(&self) -> usize {
        match &self.size {
            PosSize::Len(n) => n.unsigned_abs() as usize,
            PosSize::Grid(g) => g.iter().map(|x| x.unsigned_abs() as usize).product(),
        }
    }
}

/// The diffusion transformer (`RDT` in `models/rdt/model.py`). Deserialises from its constructor
/// arguments (the golden forward file's `rdt_config`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct RdtConfig {
    pub hidden_size: usize,
    pub depth: usize,
    pub num_heads: usize,
    /// Output (action) dimension, 128 in the unified action space.
    pub output_dim: usize,
    /// Action chunk length (`pred_horizon`), 64.
    pub horizon: usize,
    pub max_lang_cond_len: usize,
    pub img_cond_len: usize,
    #[serde(default)]
    pub lang_pos_embed_config: Option<Vec<PosEntry>>,
    #[serde(default)]
    pub img_pos_embed_config: Option<Vec<PosEntry>>,
    #[serde(default, rename = "rms_norm")]
    pub norm: NormKind,
}

/// How a condition adaptor is built (`build_condition_adapter` in `rdt_runner.py`); in JSON its
/// official name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(try_from = "String")]
pub enum AdaptorKind {
    /// A single `nn.Linear`.
    Linear,
    /// `mlp{n}x_gelu`: Linear, then (n-1) x [GELU(tanh), Linear].
    MlpGelu(usize),
}

impl AdaptorKind {
    /// Parses `linear` or `mlp<N>x_gelu`.
    pub fn parse(s: &str) -> Option<AdaptorKind> {
        if s == "linear" {
            return Some(AdaptorKind::Linear);
        }
        let n = s.strip_prefix("mlp")?.strip_suffix("x_gelu")?;
        if n.is_empty() || !n.bytes().all(|b| b.is_ascii_digit()) {
            return None;
        }
        match n.parse::<usize>() {
            Ok(n) if n >= 1 => Some(AdaptorKind::MlpGelu(n)),
            _ => None,
        }
    }

    /// The official name, e.g. `mlp2x_gelu`.
    pub fn name(&self) -> String {
        match self {
            AdaptorKind::Linear => "linear".into(),
            AdaptorKind::MlpGelu(n) => format!("mlp{n}x_gelu"),
        }
    }
}

impl TryFrom<String> for AdaptorKind {
    type Error = String;

    fn try_from(s: String) -> Result<Self, String> {
        AdaptorKind::parse(&s)
            .ok_or_else(|| format!("unknown adaptor `{s}` (linear or mlp<N>x_gelu)"))
    }
}

/// The sampling scheduler settings RDT passes to diffusers.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchedulerConfig {
    pub num_train_timesteps: usize,
    pub num_inference_timesteps: usize,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        SchedulerConfig {
            num_train_timesteps: 1000,
            num_inference_timesteps: 5,
        }
    }
}

/// The runner (`RDTRunner`): the transformer plus its adaptors and sampler.
#[derive(Debug, Clone, PartialEq)]
pub struct RunnerConfig {
    pub model: RdtConfig,
    pub lang_token_dim: usize,
    pub img_token_dim: usize,
    pub state_token_dim: usize,
    pub lang_adaptor: AdaptorKind,
    pub img_adaptor: AdaptorKind,
    pub state_adaptor: AdaptorKind,
    pub scheduler: SchedulerConfig,
}

impl RdtConfig {
    /// Head dimension (hidden / heads).
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_heads
    }

    /// Tokens of one image frame, and how many frames make up `img_cond_len`.
    ///
    /// Read from the image position config: `("image", [2, 3, -729])` means 2 x 3 frames of 729
    /// patches each. Without such an entry the whole image condition counts as one frame.
    pub fn frame_layout(&self) -> (usize, usize) {
        if let Some(entries) = &self.img_pos_embed_config {
            if let [PosEntry {
                size: PosSize::Grid(g),
                ..
            }] = entries.as_slice()
            {
                if let Some(&last) = g.last() {
                    let per = last.unsigned_abs() as usize;
                    if g.len() > 1 && per > 0 && self.img_cond_len.is_multiple_of(per) {
                        return (per, self.img_cond_len / per);
                    }
                }
            }
        }
        (self.img_cond_len, 1)
    }

    /// Checks the internal consistency of the sizes.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let bad = |key: &str, problem: String| ConfigError::Invalid {
            origin: origin.into(),
            key: key.into(),
            problem,
        };
        for (key, v) in [
            ("hidden_size", self.hidden_size),
            ("depth", self.depth),
            ("num_heads", self.num_heads),
            ("output_dim", self.output_dim),
            ("horizon", self.horizon),
            ("max_lang_cond_len", self.max_lang_cond_len),
            ("img_cond_len", self.img_cond_len),
        ] {
            if v == 0 {
                return Err(bad(key, "must be positive".into()));
            }
        }
        if !self.hidden_size.is_multiple_of(self.num_heads) {
            return Err(bad(
                "num_heads",
                format!(
                    "{} does not divide hidden_size {}",
                    self.num_heads, self.hidden_size
                ),
            ));
        }
        if !self.hidden_size.is_multiple_of(2) || self.head_dim() < 2 {
            return Err(bad("hidden_size", "must be even with head_dim >= 2".into()));
        }
        let checks = [
            (
                "lang_pos_embed_config",
                &self.lang_pos_embed_config,
                self.max_lang_cond_len,
            ),
            (
                "img_pos_embed_config",
                &self.img_pos_embed_config,
                self.img_cond_len,
            ),
        ];
        for (key, cfg, expected) in checks {
            if let Some(entries) = cfg {
                let n: usize = entries.iter().map(PosEntry::token_count).sum();
                if n != expected {
                    return Err(bad(
                        key,
                        format!("covers {n} tokens but the model has {expected}"),
                    ));
                }
            }
        }
        Ok(())
    }
}

impl RunnerConfig {
    /// The official RDT-1B (hidden 2048, depth 28, heads 32).
    pub fn rdt_1b() -> RunnerConfig {
        Self::official(2048, 28, 32)
    }

    /// The official RDT-170M (hidden 1024, depth 14, heads 32).
    pub fn rdt_170m() -> RunnerConfig {
        Self::official(1024, 14, 32)
    }

    /// The official layout (token counts, adaptors, scheduler) at any transformer size.
    pub fn official(hidden_size: usize, depth: usize, num_heads: usize) -> RunnerConfig {
        RunnerConfig {
            model: RdtConfig {
                hidden_size,
                depth,
                num_heads,
                output_dim: 128,
                horizon: 64,
                max_lang_cond_len: 1024,
                img_cond_len: 4374,
                lang_pos_embed_config: Some(vec![PosEntry {
                    modality: "lang".into(),
                    size: PosSize::Len(-1024),
                }]),
                img_pos_embed_config: Some(vec![PosEntry {
                    modality: "image".into(),
                    size: PosSize::Grid(vec![2, 3, -729]),
                }]),
                norm: NormKind::TimmVar,
            },
            lang_token_dim: 4096,
            img_token_dim: 1152,
            state_token_dim: 128,
            lang_adaptor: AdaptorKind::MlpGelu(2),
            img_adaptor: AdaptorKind::MlpGelu(2),
            state_adaptor: AdaptorKind::MlpGelu(3),
            scheduler: SchedulerConfig::default(),
        }
    }

    /// The official preset of that name (`rdt-1b`, `rdt-170m`), if it is one.
    pub fn preset(name: &str) -> Option<RunnerConfig> {
        match name {
            "rdt-1b" => Some(Self::rdt_1b()),
            "rdt-170m" => Some(Self::rdt_170m()),
            _ => None,
        }
    }

    /// `rdt-1b`, `rdt-170m`, or a path to a `config.json`.
    pub fn from_name_or_path(s: &str) -> Result<RunnerConfig, ConfigError> {
        match Self::preset(s) {
            Some(cfg) => Ok(cfg),
            None if Path::new(s).is_file() => Self::from_file(Path::new(s)),
            None => Err(ConfigError::UnknownModel(s.into())),
        }
    }

    /// Reads a JSON config file (Hugging Face `config.json` layout).
    pub fn from_file(path: &Path) -> Result<RunnerConfig, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_json_str(&text, &path.display().to_string())
    }

    /// Parses the Hugging Face `config.json` format, or the golden files' `runner_config` (which
    /// nests the adaptor, `rdt` and `noise_scheduler` keys under `config`).
    pub fn from_json_str(text: &str, origin: &str) -> Result<RunnerConfig, ConfigError> {
        let v = parse_json(text, origin)?;
        let top: RunnerJson = deserialize(&v, origin, "")?;
        // `config` holds the base.yaml `model` section in the runner's constructor arguments.
        let section: ModelSection = match v.get("config") {
            Some(c) => deserialize(c, origin, "config")?,
            None => deserialize(&v, origin, "")?,
        };
        let scheduler = section.noise_scheduler.check(origin)?;
        if top.action_dim != top.state_token_dim {
            return Err(ConfigError::Invalid {
                origin: origin.into(),
                key: "action_dim".into(),
                problem: format!(
                    "is {} but state_token_dim is {}; the noisy actions go through the state adaptor, so they must be equal",
                    top.action_dim, top.state_token_dim
                ),
            });
        }
        let model = RdtConfig {
            hidden_size: section.rdt.hidden_size,
            depth: section.rdt.depth,
            num_heads: section.rdt.num_heads,
            output_dim: top.action_dim,
            horizon: top.pred_horizon,
            max_lang_cond_len: top.max_lang_cond_len,
            img_cond_len: top.img_cond_len,
            lang_pos_embed_config: top.lang_pos_embed_config,
            img_pos_embed_config: top.img_pos_embed_config,
            norm: top.rms_norm,
        };
        model.validate(origin)?;
        Ok(RunnerConfig {
            model,
            lang_token_dim: top.lang_token_dim,
            img_token_dim: top.img_token_dim,
            state_token_dim: top.state_token_dim,
            lang_adaptor: section.lang_adaptor,
            img_adaptor: section.img_adaptor,
            state_adaptor: section.state_adaptor,
            scheduler,
        })
    }

    /// The Hugging Face `config.json` text for this configuration (round-trips through
    /// [`RunnerConfig::from_json_str`]).
    pub fn to_hf_json(&self) -> String {
        let m = &self.model;
        let mut v = serde_json::json!({
            "action_dim": m.output_dim,
            "pred_horizon": m.horizon,
            "state_token_dim": self.state_token_dim,
            "lang_token_dim": self.lang_token_dim,
            "img_token_dim": self.img_token_dim,
            "max_lang_cond_len": m.max_lang_cond_len,
            "img_cond_len": m.img_cond_len,
            "lang_adaptor": self.lang_adaptor.name(),
            "img_adaptor": self.img_adaptor.name(),
            "state_adaptor": self.state_adaptor.name(),
            "noise_scheduler": {
                "type": "ddpm",
                "num_train_timesteps": self.scheduler.num_train_timesteps,
                "num_inference_timesteps": self.scheduler.num_inference_timesteps,
                "beta_schedule": "squaredcos_cap_v2",
                "prediction_type": "sample",
                "clip_sample": false
            },
            "rdt": {
                "hidden_size": m.hidden_size,
                "depth": m.depth,
                "num_heads": m.num_heads,
                "cond_pos_embed_type": "multimodal"
            }
        });
        let obj = v
            .as_object_mut()
            .expect("json! of an object literal is an object");
        if let Some(c) = &m.img_pos_embed_config {
            obj.insert("img_pos_embed_config".into(), serde_json::json!(c));
        }
        if let Some(c) = &m.lang_pos_embed_config {
            obj.insert("lang_pos_embed_config".into(), serde_json::json!(c));
        }
        if m.norm == NormKind::TrueRms {
            obj.insert("rms_norm".into(), Value::String("rms".into()));
        }
        v.to_string()
    }
}

impl RdtConfig {
    /// Parses the golden forward file's `rdt_config` (the `RDT` constructor arguments).
    pub fn from_golden_json(text: &str, origin: &str) -> Result<RdtConfig, ConfigError> {
        let cfg: RdtConfig = deserialize(&parse_json(text, origin)?, origin, "")?;
        cfg.validate(origin)?;
        Ok(cfg)
    }
}

/// The top-level keys of an HF `config.json` (and of the golden `runner_config`).
#[derive(Deserialize)]
struct RunnerJson {
    action_dim: usize,
    pred_horizon: usize,
    state_token_dim: usize,
    lang_token_dim: usize,
    img_token_dim: usize,
    max_lang_cond_len: usize,
    img_cond_len: usize,
    #[serde(default)]
    lang_pos_embed_config: Option<Vec<PosEntry>>,
    #[serde(default)]
    img_pos_embed_config: Option<Vec<PosEntry>>,
    #[serde(default)]
    rms_norm: NormKind,
}

/// base.yaml's `model` section: at the top of an HF `config.json`, under `config` in the golden
/// `runner_config`.
#[derive(Deserialize)]
struct ModelSection {
    rdt: RdtSizes,
    lang_adaptor: AdaptorKind,
    img_adaptor: AdaptorKind,
    state_adaptor: AdaptorKind,
    #[serde(default)]
    noise_scheduler: SchedulerJson,
}

/// The `rdt` keys of the model section.
#[derive(Deserialize)]
struct RdtSizes {
    hidden_size: usize,
    depth: usize,
    num_heads: usize,
}

/// `noise_scheduler`: diffusers' settings, of which only the ones implemented are accepted.
#[derive(Deserialize)]
#[serde(default)]
struct SchedulerJson {
    num_train_timesteps: usize,
    num_inference_timesteps: usize,
    beta_schedule: Option<Value>,
    prediction_type: Option<Value>,
}

impl Default for SchedulerJson {
    fn default() -> Self {
        let d = SchedulerConfig::default();
        SchedulerJson {
            num_train_timesteps: d.num_train_timesteps,
            num_inference_timesteps: d.num_inference_timesteps,
            beta_schedule: None,
            prediction_type: None,
        }
    }
}

impl SchedulerJson {
    fn check(self, origin: &str) -> Result<SchedulerConfig, ConfigError> {
        let invalid = |key: &str, problem: String| ConfigError::Invalid {
            origin: origin.into(),
            key: key.into(),
            problem,
        };
        if let Some(v) = self
            .beta_schedule
            .filter(|v| v.as_str() != Some("squaredcos_cap_v2"))
        {
            return Err(invalid(
                "noise_scheduler.beta_schedule",
                format!("only squaredcos_cap_v2 is implemented, got {v}"),
            ));
        }
        if let Some(v) = self
            .prediction_type
            .filter(|v| v.as_str() != Some("sample"))
        {
            return Err(invalid(
                "noise_scheduler.prediction_type",
                format!("only `sample` is implemented, got {v}"),
            ));
        }
        if self.num_inference_timesteps == 0
            || self.num_inference_timesteps > self.num_train_timesteps
        {
            return Err(invalid(
                "noise_scheduler.num_inference_timesteps",
                format!("must be in 1..={}", self.num_train_timesteps),
            ));
        }
        Ok(SchedulerConfig {
            num_train_timesteps: self.num_train_timesteps,
            num_inference_timesteps: self.num_inference_timesteps,
        })
    }
}

fn parse_json(text: &str, origin: &str) -> Result<Value, ConfigError> {
    serde_json::from_str(text).map_err(|source| ConfigError::Json {
        origin: origin.into(),
        source,
    })
}

/// Deserialises `v` (found at key path `at`, empty for the root), naming the key of any error by
/// its full path.
fn deserialize<'de, T: Deserialize<'de>>(
    v: &'de Value,
    origin: &str,
    at: &str,
) -> Result<T, ConfigError> {
    serde_path_to_error::deserialize(v).map_err(|e| {
        let join = |a: &str, b: &str| match (a.is_empty(), b.is_empty()) {
            (true, _) => b.to_string(),
            (_, true) => a.to_string(),
            _ => format!("{a}.{b}"),
        };
        let path = e.path().to_string();
        let path = join(at, if path == "." { "" } else { &path });
        let problem = e.into_inner().to_string();
        // serde words a missing field as "missing field `name`" (`de::Error::missing_field`),
        // with the path at the object that lacks it.
        match problem
            .strip_prefix("missing field `")
            .and_then(|f| f.strip_suffix('`'))
        {
            Some(field) => ConfigError::Missing {
                origin: origin.into(),
                key: join(&path, field),
            },
            None => ConfigError::Invalid {
                origin: origin.into(),
                key: if path.is_empty() {
                    "<root>".into()
                } else {
                    path
                },
                problem,
            },
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const HF_1B: &str = r#"{"action_dim":128,"pred_horizon":64,"state_token_dim":128,"lang_token_dim":4096,"img_token_dim":1152,
 "max_lang_cond_len":1024,"img_cond_len":4374,
 "img_pos_embed_config":[["image",[2,3,-729]]],"lang_pos_embed_config":[["lang",-1024]],
 "lang_adaptor":"mlp2x_gelu","img_adaptor":"mlp2x_gelu","state_adaptor":"mlp3x_gelu",
 "noise_scheduler":{"type":"ddpm","num_train_timesteps":1000,"num_inference_timesteps":5,
   "beta_schedule":"squaredcos_cap_v2","prediction_type":"sample","clip_sample":false},
 "rdt":{"hidden_size":2048,"depth":28,"num_heads":32,"cond_pos_embed_type":"multimodal"},
 "ema":{"inv_gamma":1.0,"max_value":0.9999,"min_value":0.0,"power":0.75,"update_after_step":0}}"#;

    #[test]
    fn hf_config_parses_to_the_preset() {
        let c = RunnerConfig::from_json_str(HF_1B, "hf").unwrap();
        assert_eq!(c, RunnerConfig::rdt_1b());
        assert_eq!(c.model.frame_layout(), (729, 6));
        let c170 = HF_1B.replace(
            "\"hidden_size\":2048,\"depth\":28",
            "\"hidden_size\":1024,\"depth\":14",
        );
        assert_eq!(
            RunnerConfig::from_json_str(&c170, "hf").unwrap(),
            RunnerConfig::rdt_170m()
        );
    }

    #[test]
    fn json_round_trip() {
        let mut c = RunnerConfig::official(64, 2, 4);
        c.model.norm = NormKind::TrueRms;
        let back = RunnerConfig::from_json_str(&c.to_hf_json(), "rt").unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn bad_configs_are_typed_errors() {
        let e = RunnerConfig::from_json_str(&HF_1B.replace("\"depth\":28,", ""), "x").unwrap_err();
        assert!(
            matches!(e, ConfigError::Missing { ref key, .. } if key == "rdt.depth"),
            "{e}"
        );
        let e = RunnerConfig::from_json_str(&HF_1B.replace("mlp3x_gelu", "mlp3x_relu"), "x")
            .unwrap_err();
        assert!(
            matches!(e, ConfigError::Invalid { ref key, .. } if key == "state_adaptor"),
            "{e}"
        );
        let e = RunnerConfig::from_json_str(
            &HF_1B.replace("\"num_heads\":32", "\"num_heads\":30"),
            "x",
        )
        .unwrap_err();
        assert!(
            matches!(e, ConfigError::Invalid { ref key, .. } if key == "num_heads"),
            "{e}"
        );
        let e = RunnerConfig::from_json_str(&HF_1B.replace("4374", "4375"), "x").unwrap_err();
        assert!(
            matches!(e, ConfigError::Invalid { ref key, .. } if key == "img_pos_embed_config"),
            "{e}"
        );
        assert!(RunnerConfig::from_json_str("{", "x").is_err());
        assert!(matches!(
            RunnerConfig::from_name_or_path("rdt-7b"),
            Err(ConfigError::UnknownModel(_))
        ));
    }

    #[test]
    fn adaptor_names() {
        assert_eq!(
            AdaptorKind::parse("mlp2x_gelu"),
            Some(AdaptorKind::MlpGelu(2))
        );
        assert_eq!(AdaptorKind::parse("linear"), Some(AdaptorKind::Linear));
        assert_eq!(AdaptorKind::parse("mlp0x_gelu"), None);
        assert_eq!(AdaptorKind::parse("mlpx_gelu"), None);
        assert_eq!(AdaptorKind::MlpGelu(3).name(), "mlp3x_gelu");
    }
}
