//! RDT's image preprocessing, reproduced step for step: JPEG -> RGB -> pad to a square with the
//! background colour (`expand2square`) -> Pillow bicubic resize -> `x/255` -> `(x - mean) / std`
//! -> CHW float.
//!
//! The resize is a port of Pillow's `Resample.c` (separable two-pass convolution, horizontal
//! first, filter support widened by the downscale factor, 22-bit fixed-point weights, rounding to
//! `u8` after each pass), because that rounding is what the official SigLIP features were made
//! from; a float bicubic is off by up to a grey level per pixel.

use super::error::EncoderError;
use zune_jpeg::zune_core::bytestream::ZCursor;
use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;
use zune_jpeg::JpegDecoder;

/// RDT's padding colour: `tuple(int(x * 255) for x in image_mean)` with SigLIP's mean 0.5.
pub const RDT_BACKGROUND: [u8; 3] = [127, 127, 127];

/// An 8-bit RGB image, rows top to bottom, pixels interleaved `[r, g, b]`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    width: usize,
    height: usize,
    data: Vec<u8>,
}

impl RgbImage {
    /// Wraps an interleaved RGB buffer; its length must be `width * height * 3`.
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Self, EncoderError> {
        if width == 0 || height == 0 {
            return Err(EncoderError::InvalidImage {
                width,
                height,
                reason: "zero-sized image".into(),
            });
        }
        let want = width.checked_mul(height).and_then(|n| n.checked_mul(3));
        if want != Some(data.len()) {
            return Err(EncoderError::InvalidImage {
                width,
                height,
                reason: format!("buffer has {} bytes, want width*height*3", data.len()),
            });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// A solid image, e.g. the stand-in for a missing camera.
    pub fn filled(width: usize, height: usize, rgb: [u8; 3]) -> Result<Self, EncoderError> {
        let n = width
            .checked_mul(height)
            .ok_or_else(|| EncoderError::InvalidImage {
                width,
                height,
                reason: "size overflows".into(),
            })?;
        let mut data = Vec::with_capacity(n * 3);
        for _ in 0..n {
            data.extend_from_slice(&rgb);
        }
        Self::new(width, height, data)
    }

    /// Decodes a baseline or progressive JPEG to RGB (greyscale JPEGs are expanded to RGB).
    pub fn from_jpeg(bytes: &[u8]) -> Result<Self, EncoderError> {
        let jpeg_err = |reason: String| EncoderError::Jpeg {
            len: bytes.len(),
            reason,
        };
        let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
        let mut decoder = JpegDecoder::new_with_options(ZCursor::new(bytes), options);
        let pixels = decoder.decode().map_err(|e| jpeg_err(format!("{e:?}")))?;
        let info = decoder
            .info()
            .ok_or_else(|| jpeg_err("no image header".into()))?;
        let (width, height) = (usize::from(info.width), usize::from(info.height));
        let data = match decoder.output_colorspace() {
            Some(ColorSpace::RGB) => pixels,
            Some(ColorSpace::Luma) => pixels.iter().flat_map(|&v| [v, v, v]).collect(),
            other => {
                return Err(jpeg_err(format!(
                    "decoder produced colour space {other:?}, not RGB"
                )))
            }
        };
        Self::new(width, height, data)
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// The interleaved RGB bytes.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    /// RDT's `expand2square`: pads the shorter side with `background`, centring the image
    /// (offset `(long - short) // 2`); a square image is returned unchanged.
    pub fn expand_to_square(&self, background: [u8; 3]) -> RgbImage {
        let (w, h) = (self.width, self.height);
        if w == h {
            return self.clone();
        }
        let side = w.max(h);
        let (x0, y0) = if w > h {
            (0, (w - h) / 2)
        } else {
            ((h - w) / 2, 0)
        };
        let mut data = background.repeat(side * side);
        for y in 0..h {
            let src = &self.data[y * w * 3..(y + 1) * w * 3];
            let start = ((y + y0) * side + x0) * 3;
            data[start..start + w * 3].copy_from_slice(src);
        }
        RgbImage {
            width: side,
            height: side,
            data,
        }
    }

    /// Pillow's `Image.resize((width, height), Image.BICUBIC)` on an RGB image, bit for bit
    /// (Pillow 13: the vertical pass runs first when the height shrinks by more than twice as
    /// many pixels as the width; older Pillow always ran the horizontal pass first, which can
    /// differ by one grey level on a few pixels).
    pub fn resize_bicubic(&self, width: usize, height: usize) -> Result<RgbImage, EncoderError> {
        if width == 0 || height == 0 {
            return Err(EncoderError::InvalidImage {
                width,
                height,
                reason: "resize target is empty".into(),
            });
        }
        if (width, height) == (self.width, self.height) {
            return Ok(self.clone());
        }
        let (need_h, need_v) = (width != self.width, height != self.height);
        let shrink_h = self.height as i64 - height as i64;
        let shrink_w = self.width as i64 - width as i64;
        let horizontal_first = !(shrink_h > 0 && shrink_h > shrink_w * 2);
        let horiz = Coefficients::bicubic(self.width, width);
        let vert = Coefficients::bicubic(self.height, height);
        Ok(if horizontal_first {
            // The horizontal pass only covers the source rows the vertical pass reads.
            let (first, last) = if need_v {
                vert.span()
            } else {
                (0, self.height)
            };
            let tmp = if need_h {
                horizontal_pass(self, &horiz, first..last)
            } else {
                self.clone()
            };
            let offset = if need_h { first } else { 0 };
            if need_v {
                vertical_pass(&tmp, &vert, offset, height)
            } else {
                tmp
            }
        } else {
            let tmp = vertical_pass(self, &vert, 0, height);
            if need_h {
                horizontal_pass(&tmp, &horiz, 0..height)
            } else {
                tmp
            }
        })
    }
}

/// Horizontal pass over source rows `rows` of `src`.
fn horizontal_pass(src: &RgbImage, horiz: &Coefficients, rows: std::ops::Range<usize>) -> RgbImage {
    let width = horiz.bounds.len();
    let height = rows.len();
    let mut out = vec![0u8; width * height * 3];
    for (ty, y) in rows.enumerate() {
        let line = &src.data[y * src.width * 3..(y + 1) * src.width * 3];
        let dst = &mut out[ty * width * 3..(ty + 1) * width * 3];
        for (x, px) in dst.chunks_exact_mut(3).enumerate() {
            let (start, weights) = horiz.taps(x);
            let mut acc = [ROUND_HALF; 3];
            for (i, &k) in weights.iter().enumerate() {
                let s = &line[(start + i) * 3..(start + i) * 3 + 3];
                for c in 0..3 {
                    acc[c] += i64::from(s[c]) * i64::from(k);
                }
            }
            for c in 0..3 {
                px[c] = clip8(acc[c]);
            }
        }
    }
    RgbImage {
        width,
        height,
        data: out,
    }
}

/// Pillow's fixed-point weight precision for 8-bit images (`PRECISION_BITS = 32 - 8 - 2`).
const PRECISION_BITS: u32 = 22;
/// The `1 << (PRECISION_BITS - 1)` that each accumulator starts from, so `>>` rounds half up.
const ROUND_HALF: i64 = 1 << (PRECISION_BITS - 1);

/// Pillow's `clip8`: drops the fraction and saturates to `0..=255`.
fn clip8(acc: i64) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Vertical pass over `src`, whose first row is source row `row_offset`.
fn vertical_pass(
    src: &RgbImage,
    vert: &Coefficients,
    row_offset: usize,
    height: usize,
) -> RgbImage {
    let w = src.width;
    let mut out = vec![0u8; w * height * 3];
    for y in 0..height {
        let (start, weights) = vert.taps(y);
        let start = start - row_offset;
        let dst = &mut out[y * w * 3..(y + 1) * w * 3];
        for (xc, d) in dst.iter_mut().enumerate() {
            let mut acc = ROUND_HALF;
            for (i, &k) in weights.iter().enumerate() {
                acc += i64::from(src.data[(start + i) * w * 3 + xc]) * i64::from(k);
            }
            *d = clip8(acc);
        }
    }
    RgbImage {
        width: w,
        height,
        data: out,
    }
}

/// Pillow's `bicubic_filter` with `a = -0.5`, support 2.
fn bicubic(x: f64) -> f64 {
    const A: f64 = -0.5;
    let x = x.abs();
    if x < 1.0 {
        ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * A
    } else {
        0.0
    }
}

/// Per output pixel: the first source index and the fixed-point weights of its taps
/// (Pillow's `precompute_coeffs` followed by `normalize_coeffs_8bpc`).
struct Coefficients {
    bounds: Vec<(usize, usize)>,
    ksize: usize,
    weights: Vec<i32>,
}

impl Coefficients {
    fn bicubic(in_size: usize, out_size: usize) -> Self {
        const SUPPORT: f64 = 2.0;
        let scale = in_size as f64 / out_size as f64;
        let filterscale = scale.max(1.0);
        let support = SUPPORT * filterscale;
        let ksize = support.ceil() as usize * 2 + 1;
        let mut bounds = Vec::with_capacity(out_size);
        let mut weights = vec![0i32; out_size * ksize];
        let mut k = vec![0f64; ksize];
        for xx in 0..out_size {
            let center = (xx as f64 + 0.5) * scale;
            let ss = 1.0 / filterscale;
            // C's `(int)` truncates toward zero; negative starts are clamped to 0 either way.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let count = xmax.saturating_sub(xmin);
            let mut ww = 0.0;
            for (x, kx) in k.iter_mut().enumerate().take(count) {
                let w = bicubic((x as f64 + xmin as f64 - center + 0.5) * ss);
                *kx = w;
                ww += w;
            }
            let row = &mut weights[xx * ksize..xx * ksize + count];
            for (dst, &kx) in row.iter_mut().zip(&k) {
                let kx = if ww != 0.0 { kx / ww } else { kx };
                let fixed = kx * f64::from(1u32 << PRECISION_BITS);
                *dst = if kx < 0.0 {
                    (fixed - 0.5) as i32
                } else {
                    (fixed + 0.5) as i32
                };
            }
            bounds.push((xmin, count));
        }
        Self {
            bounds,
            ksize,
            weights,
        }
    }

    fn taps(&self, out: usize) -> (usize, &[i32]) {
        let (start, count) = self.bounds[out];
        (
            start,
            &self.weights[out * self.ksize..out * self.ksize + count],
        )
    }

    /// The half-open range of source indices any output reads.
    fn span(&self) -> (usize, usize) {
        let first = self.bounds.first().map_or(0, |b| b.0);
        let last = self.bounds.last().map_or(0, |b| b.0 + b.1);
        (first, last)
    }
}

/// A preprocessed image: CHW `f32`, `3 x size x size`, ready for the vision tower.
#[derive(Clone, Debug, PartialEq)]
pub struct PixelValues {
    size: usize,
    data: Vec<f32>,
}

impl PixelValues {
    /// Side length in pixels.
    pub fn size(&self) -> usize {
        self.size
    }

    /// The CHW values, channel-major.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// As a `(3, size, size)` tensor.
    pub fn to_tensor(
        &self,
        device: &candle_core::Device,
    ) -> candle_core::Result<candle_core::Tensor> {
        candle_core::Tensor::from_slice(&self.data, (3, self.size, self.size), device)
    }
}

/// The image processor RDT runs before SigLIP (`expand2square` + `SiglipImageProcessor`).
#[derive(Clone, Debug, PartialEq)]
pub struct ImagePreprocessor {
    /// Output side length (384 for so400m-patch14-384).
    pub size: usize,
    /// Padding colour for `expand2square` and the image of a missing camera.
    pub background: [u8; 3],
    /// Per-channel mean subtracted after scaling to `[0, 1]`.
    pub mean: [f32; 3],
    /// Per-channel standard deviation divided by after subtracting the mean.
    pub std: [f32; 3],
}

impl ImagePreprocessor {
    /// RDT's settings for a SigLIP tower of the given image size: grey 127 padding,
    /// mean = std = 0.5.
    pub fn rdt(size: usize) -> Self {
        Self {
            size,
            background: RDT_BACKGROUND,
            mean: [0.5; 3],
            std: [0.5; 3],
        }
    }

    /// Pads, resizes and normalises a decoded image.
    pub fn preprocess(&self, image: &RgbImage) -> Result<PixelValues, EncoderError> {
        let square = image.expand_to_square(self.background);
        let resized = square.resize_bicubic(self.size, self.size)?;
        self.normalize(&resized)
    }

    /// Decodes JPEG bytes and preprocesses them.
    pub fn preprocess_jpeg(&self, jpeg: &[u8]) -> Result<PixelValues, EncoderError> {
        self.preprocess(&RgbImage::from_jpeg(jpeg)?)
    }

    /// What RDT feeds for a camera with no frame: a solid background image.
    pub fn missing(&self) -> Result<PixelValues, EncoderError> {
        self.normalize(&RgbImage::filled(self.size, self.size, self.background)?)
    }

    /// The last step alone, for an image already `size x size`: `x * (1/255)` in f64 cast to
    /// f32, then `(x - mean) / std` in f32, as the HF processor computes it; HWC bytes in, CHW
    /// floats out.
    pub fn normalize(&self, image: &RgbImage) -> Result<PixelValues, EncoderError> {
        if (image.width, image.height) != (self.size, self.size) {
            return Err(EncoderError::InvalidImage {
                width: image.width,
                height: image.height,
                reason: format!("normalize wants a {0}x{0} image", self.size),
            });
        }
        let plane = image.width * image.height;
        let mut data = vec![0f32; 3 * plane];
        for (i, px) in image.data.chunks_exact(3).enumerate() {
            for c in 0..3 {
                let scaled = (f64::from(px[c]) * (1.0 / 255.0)) as f32;
                data[c * plane + i] = (scaled - self.mean[c]) / self.std[c];
            }
        }
        Ok(PixelValues {
            size: image.width,
            data,
        })
    }
}

/// Preprocesses JPEG bytes with RDT's settings to a `size x size` image.
pub fn preprocess_jpeg(jpeg: &[u8], size: usize) -> Result<PixelValues, EncoderError> {
    ImagePreprocessor::rdt(size).preprocess_jpeg(jpeg)
}
