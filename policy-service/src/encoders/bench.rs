//! Timings of the image path at its real size, for `policy-service bench` to print: RDT's
//! preprocessing of one camera frame and the so400m-patch14-384 tower with random weights.
//! (T5-XXL is left out: 4.7 B parameters do not fit this machine in f32; RDT deployments use
//! precomputed embeddings.)

use super::error::{EncoderError, TensorContext};
use super::image::{ImagePreprocessor, RgbImage};
use super::siglip::{so400m_patch14_384, SiglipVision};
use candle_core::{DType, Device, Tensor};
use std::time::Instant;

/// One measurement.
#[derive(Clone, Debug, PartialEq)]
pub struct EncoderBenchRow {
    /// What was measured (`siglip-so400m-patch14-384`, `rdt-preprocess`).
    pub model: String,
    /// The operation (`forward x1`, `preprocess 640x480`, `load random weights`).
    pub op: String,
    /// `f32` or `bf16`.
    pub dtype: String,
    /// Median wall time over the repeats.
    pub seconds: f64,
}

/// Measures preprocessing of a 640x480 frame and a SigLIP so400m forward on `images` 384x384
/// images (median of `repeats` runs each), with weights drawn from `seed`.
pub fn bench_rows(
    images: usize,
    repeats: usize,
    seed: u64,
    dtype: DType,
) -> Result<Vec<EncoderBenchRow>, EncoderError> {
    if images == 0 || repeats == 0 {
        return Err(EncoderError::BadInput {
            what: "encoder bench",
            reason: "images and repeats must be positive".into(),
        });
    }
    let dtype_name = format!("{dtype:?}").to_lowercase();
    let row = |model: &str, op: String, seconds: f64| EncoderBenchRow {
        model: model.into(),
        op,
        dtype: dtype_name.clone(),
        seconds,
    };
    let mut rows = Vec::new();

    let frame = camera_like_frame(640, 480)?;
    let pre = ImagePreprocessor::rdt(384);
    let secs = median(repeats, || pre.preprocess(&frame).map(|_| ()))?;
    rows.push(row(
        "rdt-preprocess",
        "preprocess 640x480 -> 384".into(),
        secs,
    ));

    let t0 = Instant::now();
    let tower = SiglipVision::random(&so400m_patch14_384(), seed, &Device::Cpu, dtype)?;
    rows.push(row(
        "siglip-so400m-patch14-384",
        "load random weights".into(),
        t0.elapsed().as_secs_f64(),
    ));
    let pixels = pre
        .preprocess(&frame)?
        .to_tensor(&Device::Cpu)
        .ctx("bench input")?;
    let batch = Tensor::stack(&vec![pixels; images], 0).ctx("bench input")?;
    let secs = median(repeats, || tower.forward(&batch).map(|_| ()))?;
    rows.push(row(
        "siglip-so400m-patch14-384",
        format!("forward x{images}"),
        secs,
    ));
    Ok(rows)
}

fn median(
    repeats: usize,
    mut f: impl FnMut() -> Result<(), EncoderError>,
) -> Result<f64, EncoderError> {
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let t0 = Instant::now();
        f()?;
        times.push(t0.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    Ok(times[times.len() / 2])
}

/// A deterministic frame with gradients and edges, so the resize does real work.
fn camera_like_frame(width: usize, height: usize) -> Result<RgbImage, EncoderError> {
    let mut data = Vec::with_capacity(width * height * 3);
    for y in 0..height {
        for x in 0..width {
            let edge = if (x / 32 + y / 32) % 2 == 0 { 40 } else { 0 };
            data.push(((x * 255 / width) as u8).wrapping_add(edge));
            data.push((y * 255 / height) as u8);
            data.push(((x + y) % 256) as u8);
        }
    }
    RgbImage::new(width, height, data)
}
