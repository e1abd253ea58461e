//! Parity of the encoders with `golden/encoders.safetensors` (kind `encoders`): RDT's image
//! preprocessing, a SigLIP vision tower and a T5 encoder run by HF `transformers`. Sizes,
//! configs and tensor names are read from the file; tolerances are those of its README.

use super::check::Check;
use crate::encoders::error::{EncoderError, TensorContext};
use crate::encoders::image::{ImagePreprocessor, RgbImage};
use crate::encoders::siglip::{parse_vision_config, SiglipVision};
use crate::encoders::t5::{T5Config, T5Encoder};
use crate::encoders::weights::WeightFiles;
use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Preprocessing from Pillow's decode: bound on the mean abs error (normalised units).
pub const PREPROCESS_MEAN_ATOL: f32 = 0.005;
/// Preprocessing from Pillow's decode: bound on the max abs error.
pub const PREPROCESS_MAX_ATOL: f32 = 0.1;
/// Preprocessing from the JPEG bytes with our own decoder: bound on the mean abs error. Measured
/// at most 3.9e-4 over the golden frames (most pixels decode identically to libjpeg).
pub const JPEG_MEAN_ATOL: f32 = 2e-3;
/// Preprocessing from the JPEG bytes: bound on the max abs error. One 8-bit level is 2/255 in
/// normalised units; zune-jpeg and Pillow's libjpeg differ by at most 3 levels on the golden
/// frames (max 2.353e-2: IDCT rounding and chroma upsampling), so 4 levels leaves one for
/// another SIMD path, while a wrong upsampling, channel order or padding moves edges by tens.
pub const JPEG_MAX_ATOL: f32 = 4.0 * 2.0 / 255.0;
/// Models: element-wise `atol` and `rtol`.
pub const MODEL_TOL: f32 = 1e-4;

/// The golden file, loaded.
struct Golden {
    path: PathBuf,
    metadata: HashMap<String, String>,
    tensors: HashMap<String, Tensor>,
}

impl Golden {
    fn open(path: &Path) -> Result<Self, EncoderError> {
        let bytes = std::fs::read(path).map_err(|e| EncoderError::File {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        let (_, meta) =
            safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| EncoderError::File {
                path: path.to_path_buf(),
                reason: format!("not a safetensors file: {e}"),
            })?;
        let metadata = meta.metadata().clone().unwrap_or_default();
        let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).map_err(|e| {
            EncoderError::File {
                path: path.to_path_buf(),
                reason: format!("cannot load tensors: {e}"),
            }
        })?;
        Ok(Self {
            path: path.to_path_buf(),
            metadata,
            tensors,
        })
    }

    fn err(&self, reason: String) -> EncoderError {
        EncoderError::Golden {
            path: self.path.clone(),
            reason,
        }
    }

    fn meta(&self, key: &str) -> Result<&str, EncoderError> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| self.err(format!("no metadata entry {key:?}")))
    }

    fn tensor(&self, name: &str) -> Result<&Tensor, EncoderError> {
        self.tensors
            .get(name)
            .ok_or_else(|| self.err(format!("no tensor {name:?}")))
    }

    fn f32s(&self, name: &str) -> Result<Vec<f32>, EncoderError> {
        flat_f32(self.tensor(name)?)
    }
}

fn flat_f32(t: &Tensor) -> Result<Vec<f32>, EncoderError> {
    t.to_dtype(DType::F32)
        .and_then(|t| t.flatten_all())
        .and_then(|t| t.to_vec1::<f32>())
        .ctx("reading tensor")
}

/// Runs every encoder check the file holds.
pub fn verify(path: &Path) -> Result<Vec<Check>, EncoderError> {
    let golden = Golden::open(path)?;
    let kind = golden.meta("kind")?;
    if kind != "encoders" {
        return Err(golden.err(format!("kind is {kind:?}, not \"encoders\"")));
    }
    let mut checks = verify_preprocess(&golden)?;
    checks.push(verify_siglip(&golden)?);
    checks.extend(verify_t5(&golden)?);
    Ok(checks)
}

/// The preprocessor described by the `preprocess` metadata JSON.
fn preprocessor(golden: &Golden) -> Result<ImagePreprocessor, EncoderError> {
    let v: serde_json::Value = serde_json::from_str(golden.meta("preprocess")?)
        .map_err(|e| golden.err(format!("preprocess metadata is not JSON: {e}")))?;
    let size = v["image_size"]
        .as_u64()
        .ok_or_else(|| golden.err("preprocess.image_size missing".into()))? as usize;
    let bg = v["background"]
        .as_array()
        .filter(|a| a.len() == 3)
        .ok_or_else(|| golden.err("preprocess.background missing".into()))?;
    let mut background = [0u8; 3];
    for (dst, b) in background.iter_mut().zip(bg) {
        *dst = b
            .as_u64()
            .filter(|&b| b <= 255)
            .ok_or_else(|| golden.err("preprocess.background not bytes".into()))?
            as u8;
    }
    let channel = |key: &str| -> Result<[f32; 3], EncoderError> {
        match &v[key] {
            serde_json::Value::Number(n) => Ok([n.as_f64().unwrap_or(f64::NAN) as f32; 3]),
            serde_json::Value::Array(a) if a.len() == 3 => {
                let mut out = [0f32; 3];
                for (o, x) in out.iter_mut().zip(a) {
                    *o = x
                        .as_f64()
                        .ok_or_else(|| golden.err(format!("preprocess.{key} not numeric")))?
                        as f32;
                }
                Ok(out)
            }
            _ => Err(golden.err(format!("preprocess.{key} missing"))),
        }
    };
    Ok(ImagePreprocessor {
        size,
        background,
        mean: channel("mean")?,
        std: channel("std")?,
    })
}

fn verify_preprocess(golden: &Golden) -> Result<Vec<Check>, EncoderError> {
    let pre = preprocessor(golden)?;
    let mut checks = Vec::new();
    for i in 0.. {
        let base = format!("preprocess.{i}");
        if !golden.tensors.contains_key(&format!("{base}.jpeg")) {
            break;
        }
        let want = golden.f32s(&format!("{base}.pixel_values"))?;
        let rgb = golden.tensor(&format!("{base}.decoded_rgb"))?;
        let (h, w, c) = rgb.dims3().ctx("decoded_rgb")?;
        if c != 3 {
            return Err(golden.err(format!("{base}.decoded_rgb has {c} channels")));
        }
        let pixels = rgb
            .flatten_all()
            .and_then(|t| t.to_vec1::<u8>())
            .ctx("decoded_rgb")?;
        let from_rgb = pre.preprocess(&RgbImage::new(w, h, pixels)?)?;
        checks.push(Check::compare_mean(
            format!("{base}.pixel_values (from decoded_rgb)"),
            from_rgb.data(),
            &want,
            PREPROCESS_MEAN_ATOL,
            PREPROCESS_MAX_ATOL,
        ));
        let jpeg = golden
            .tensor(&format!("{base}.jpeg"))?
            .to_vec1::<u8>()
            .ctx("jpeg bytes")?;
        let from_jpeg = pre.preprocess_jpeg(&jpeg)?;
        checks.push(Check::compare_mean(
            format!("{base}.pixel_values (from jpeg)"),
            from_jpeg.data(),
            &want,
            JPEG_MEAN_ATOL,
            JPEG_MAX_ATOL,
        ));
    }
    if checks.is_empty() {
        return Err(golden.err("no preprocess.{i}.jpeg tensors".into()));
    }
    Ok(checks)
}

fn verify_siglip(golden: &Golden) -> Result<Check, EncoderError> {
    let cfg = parse_vision_config(golden.meta("siglip_config")?)?;
    let weights = WeightFiles::open(&[&golden.path])?;
    let tower = SiglipVision::load(&cfg, weights, "siglip.weights.", &Device::Cpu, DType::F32)?;
    let out = tower.forward(golden.tensor("siglip.inputs.pixel_values")?)?;
    let name = "siglip.outputs.last_hidden_state";
    same_shape(golden, name, &out)?;
    Ok(Check::compare(
        name,
        &flat_f32(&out)?,
        &golden.f32s(name)?,
        MODEL_TOL,
        MODEL_TOL,
    ))
}

fn verify_t5(golden: &Golden) -> Result<Vec<Check>, EncoderError> {
    let cfg = T5Config::from_json(golden.meta("t5_config")?)?;
    let weights = WeightFiles::open(&[&golden.path])?;
    let t5 = T5Encoder::load(&cfg, weights, "t5.weights.", &Device::Cpu, DType::F32)?;
    let ids = rows_of(golden, "t5.inputs.input_ids")?;
    let ids: Vec<Vec<u32>> = ids
        .into_iter()
        .map(|r| {
            r.into_iter()
                .map(|v| u32::try_from(v).map_err(|_| golden.err(format!("token id {v}"))))
                .collect()
        })
        .collect::<Result<_, _>>()?;
    let mask: Vec<Vec<u8>> = rows_of(golden, "t5.inputs.attention_mask")?
        .into_iter()
        .map(|r| r.into_iter().map(|v| u8::from(v != 0)).collect())
        .collect();
    let mut checks = Vec::new();
    let batch = t5.forward(&ids, Some(&mask))?;
    let name = "t5.outputs.last_hidden_state";
    same_shape(golden, name, &batch)?;
    checks.push(Check::compare(
        name,
        &flat_f32(&batch)?,
        &golden.f32s(name)?,
        MODEL_TOL,
        MODEL_TOL,
    ));
    let row0 = t5.forward(&ids[..1], None)?;
    let name = "t5.outputs.row0_unmasked";
    same_shape(golden, name, &row0)?;
    checks.push(Check::compare(
        name,
        &flat_f32(&row0)?,
        &golden.f32s(name)?,
        MODEL_TOL,
        MODEL_TOL,
    ));
    Ok(checks)
}

/// A 2-D integer tensor as rows.
fn rows_of(golden: &Golden, name: &str) -> Result<Vec<Vec<i64>>, EncoderError> {
    let t = golden.tensor(name)?;
    t.to_dtype(DType::I64)
        .and_then(|t| t.to_vec2::<i64>())
        .map_err(|e| golden.err(format!("{name}: {e}")))
}

fn same_shape(golden: &Golden, name: &str, ours: &Tensor) -> Result<(), EncoderError> {
    let want = golden.tensor(name)?.dims();
    if want != ours.dims() {
        return Err(golden.err(format!(
            "{name}: ours has shape {:?}, golden {want:?}",
            ours.dims()
        )));
    }
    Ok(())
}
