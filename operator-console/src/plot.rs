//! Small PNG charts for `review --plot`: line charts and histograms drawn into an RGB canvas
//! with a built-in 5x7 pixel font, encoded as PNG with zlib.
//!
//! Hand-drawn instead of a plotting crate: review needs three chart kinds, and this keeps the
//! console free of font and system-library dependencies.

use std::io::Write;
use std::path::{Path, PathBuf};

/// A chart that could not be written.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("writing plot {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

/// An RGB colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rgb(pub u8, pub u8, pub u8);

pub const WHITE: Rgb = Rgb(255, 255, 255);
pub const BLACK: Rgb = Rgb(0, 0, 0);
pub const GREY: Rgb = Rgb(200, 200, 200);
pub const DARK_GREY: Rgb = Rgb(90, 90, 90);
/// Measured values.
pub const BLUE: Rgb = Rgb(31, 119, 180);
/// Commanded values.
pub const ORANGE: Rgb = Rgb(255, 127, 14);
pub const GREEN: Rgb = Rgb(44, 160, 44);
pub const RED: Rgb = Rgb(214, 39, 40);

/// A rectangle in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rect {
    pub x: i32,
    pub y: i32,
    pub w: i32,
    pub h: i32,
}

/// An RGB image being drawn.
#[derive(Debug, Clone)]
pub struct Canvas {
    width: u32,
    height: u32,
    data: Vec<u8>,
}

/// Glyph cell: 5x7 pixels plus one column and one row of spacing.
pub const GLYPH_W: i32 = 6;
pub const GLYPH_H: i32 = 8;

impl Canvas {
    pub fn new(width: u32, height: u32, background: Rgb) -> Canvas {
        let mut data = Vec::with_capacity(width as usize * height as usize * 3);
        for _ in 0..width as usize * height as usize {
            data.extend_from_slice(&[background.0, background.1, background.2]);
        }
        Canvas {
            width,
            height,
            data,
        }
    }

    pub fn width(&self) -> u32 {
        self.width
    }

    pub fn height(&self) -> u32 {
        self.height
    }

    /// The colour at a pixel (`None` outside the canvas).
    pub fn pixel(&self, x: i32, y: i32) -> Option<Rgb> {
        if x < 0 || y < 0 || x >= self.width as i32 || y >= self.height as i32 {
            return None;
        }
        let i = (y as usize * self.width as usize + x as usize) * 3;
        Some(Rgb(self.data[i], self.data[i + 1], self.data[i + 2]))
    }

    /// Sets a pixel; points outside the canvas are ignored (lines may run off an edge).
    pub fn set(&mut self, x: i32, y: i32, c: Rgb) {
        if x < 0 || y < 0 || x >= self.width as i32 || y >= self.height as i32 {
            return;
        }
        let i = (y as usize * self.width as usize + x as usize) * 3;
        self.data[i..i + 3].copy_from_slice(&[c.0, c.1, c.2]);
    }

    pub fn fill_rect(&mut self, r: Rect, c: Rgb) {
        for y in r.y..r.y + r.h {
            for x in r.x..r.x + r.w {
                self.set(x, y, c);
            }
        }
    }

    pub fn stroke_rect(&mut self, r: Rect, c: Rgb) {
        self.line(r.x, r.y, r.x + r.w - 1, r.y, c);
        self.line(r.x, r.y + r.h - 1, r.x + r.w - 1, r.y + r.h - 1, c);
        self.line(r.x, r.y, r.x, r.y + r.h - 1, c);
        self.line(r.x + r.w - 1, r.y, r.x + r.w - 1, r.y + r.h - 1, c);
    }

    /// A one-pixel line (Bresenham).
    pub fn line(&mut self, x0: i32, y0: i32, x1: i32, y1: i32, c: Rgb) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.set(x, y, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Draws text with the top-left corner at (x, y); lower case is drawn as upper case.
    pub fn text(&mut self, x: i32, y: i32, s: &str, c: Rgb) {
        for (i, ch) in s.chars().enumerate() {
            let rows = glyph(ch);
            let gx = x + i as i32 * GLYPH_W;
            for (row, bits) in rows.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        self.set(gx + col, y + row as i32, c);
                    }
                }
            }
        }
    }

    /// Width of `s` in pixels.
    pub fn text_width(s: &str) -> i32 {
        s.chars().count() as i32 * GLYPH_W
    }

    /// The image as a PNG file (8-bit RGB, no interlace).
    pub fn encode_png(&self) -> Vec<u8> {
        let mut raw = Vec::with_capacity(self.data.len() + self.height as usize);
        let stride = self.width as usize * 3;
        for row in self.data.chunks(stride.max(1)) {
            raw.push(0); // filter: none
            raw.extend_from_slice(row);
        }
        let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::fast());
        z.write_all(&raw).expect("writing into a Vec cannot fail");
        let idat = z.finish().expect("writing into a Vec cannot fail");
        let mut ihdr = Vec::with_capacity(13);
        ihdr.extend_from_slice(&self.width.to_be_bytes());
        ihdr.extend_from_slice(&self.height.to_be_bytes());
        ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
        let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
        png_chunk(&mut out, b"IHDR", &ihdr);
        png_chunk(&mut out, b"IDAT", &idat);
        png_chunk(&mut out, b"IEND", &[]);
        out
    }

    pub fn save_png(&self, path: &Path) -> Result<(), PlotError> {
        std::fs::write(path, self.encode_png()).map_err(|source| PlotError::Io {
            path: path.to_path_buf(),
            source,
        })
    }
}

fn png_chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    out.extend_from_slice(kind);
    out.extend_from_slice(data);
    let mut crc = crc32fast::Hasher::new();
    crc.update(kind);
    crc.update(data);
    out.extend_from_slice(&crc.finalize().to_be_bytes());
}

/// One line of a line chart.
#[derive(Debug, Clone, Copy)]
pub struct Series<'a> {
    pub label: &'a str,
    pub color: Rgb,
    pub points: &'a [(f64, f64)],
}

/// Axis ticks at 1, 2 or 5 times a power of ten, about `target` of them over [lo, hi].
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return vec![lo];
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let mut t = (lo / step).ceil() * step;
    let mut ticks = Vec::new();
    while t <= hi + step * 1e-9 {
        ticks.push(if t.abs() < step * 1e-9 { 0.0 } else { t });
        t += step;
    }
    ticks
}

fn tick_label(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
    };
    format!("{v:.decimals$}")
}

/// The data range of all series, padded so flat lines are visible.
fn bounds(series: &[Series<'_>]) -> Option<(f64, f64, f64, f64)> {
    let mut it = series
        .iter()
        .flat_map(|s| s.points.iter())
        .filter(|(x, y)| x.is_finite() && y.is_finite());
    let &(x, y) = it.next()?;
    let (mut x0, mut x1, mut y0, mut y1) = (x, x, y, y);
    for &(x, y) in it {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    let pad = if y1 > y0 { (y1 - y0) * 0.05 } else { 0.5 };
    Some((x0, x1, y0 - pad, y1 + pad))
}

/// Draws axes with ticks and labels in `area` and returns the inner plot rectangle with the
/// data-to-pixel mapping.
fn axes(
    c: &mut Canvas,
    area: Rect,
    title: &str,
    x_label: &str,
    (x0, x1, y0, y1): (f64, f64, f64, f64),
) -> impl Fn(f64, f64) -> (i32, i32) {
    let left = area.x + 8 * GLYPH_W;
    let top = area.y + GLYPH_H + 6;
    let inner = Rect {
        x: left,
        y: top,
        w: (area.x + area.w - 10 - left).max(10),
        h: (area.y + area.h - 2 * GLYPH_H - 8 - top).max(10),
    };
    c.text(area.x + 4, area.y + 2, title, BLACK);
    let xt = nice_ticks(x0, x1, 6);
    let yt = nice_ticks(y0, y1, 4);
    let x_step = xt.get(1).map(|b| b - xt[0]).unwrap_or(1.0);
    let y_step = yt.get(1).map(|b| b - yt[0]).unwrap_or(1.0);
    let map = move |x: f64, y: f64| {
        let px = inner.x as f64 + (x - x0) / (x1 - x0) * (inner.w - 1) as f64;
        let py = (inner.y + inner.h - 1) as f64 - (y - y0) / (y1 - y0) * (inner.h - 1) as f64;
        (px.round() as i32, py.round() as i32)
    };
    for &t in &xt {
        let (px, _) = map(t, y0);
        c.line(px, inner.y, px, inner.y + inner.h - 1, GREY);
        let s = tick_label(t, x_step);
        c.text(
            px - Canvas::text_width(&s) / 2,
            inner.y + inner.h + 3,
            &s,
            DARK_GREY,
        );
    }
    for &t in &yt {
        let (_, py) = map(x0, t);
        c.line(inner.x, py, inner.x + inner.w - 1, py, GREY);
        let s = tick_label(t, y_step);
        c.text(
            inner.x - Canvas::text_width(&s) - 3,
            py - GLYPH_H / 2,
            &s,
            DARK_GREY,
        );
    }
    c.stroke_rect(inner, BLACK);
    c.text(
        inner.x + inner.w - Canvas::text_width(x_label),
        inner.y + inner.h + GLYPH_H + 5,
        x_label,
        DARK_GREY,
    );
    map
}

/// A line chart with a legend in the top-right corner.
pub fn line_chart(c: &mut Canvas, area: Rect, title: &str, x_label: &str, series: &[Series<'_>]) {
    marked_line_chart(c, area, title, x_label, series, &[]);
}

/// [`line_chart`] with a vertical red line at each x in `marks` (events such as chunk
/// switches), drawn under the data.
pub fn marked_line_chart(
    c: &mut Canvas,
    area: Rect,
    title: &str,
    x_label: &str,
    series: &[Series<'_>],
    marks: &[f64],
) {
    let Some(b) = bounds(series) else {
        c.text(area.x + 4, area.y + 2, title, BLACK);
        c.text(area.x + 4, area.y + 4 + GLYPH_H, "NO DATA", RED);
        return;
    };
    let map = axes(c, area, title, x_label, b);
    let (x0, x1, y0, y1) = b;
    for &m in marks.iter().filter(|m| (x0..=x1).contains(*m)) {
        let (px, top) = map(m, y1);
        let (_, bottom) = map(m, y0);
        c.line(px, top, px, bottom, RED);
    }
    for s in series {
        let mut prev: Option<(i32, i32)> = None;
        for &(x, y) in s.points {
            if !(x.is_finite() && y.is_finite()) {
                prev = None;
                continue;
            }
            let p = map(x, y);
            match prev {
                Some(q) => c.line(q.0, q.1, p.0, p.1, s.color),
                None => c.set(p.0, p.1, s.color),
            }
            prev = Some(p);
        }
    }
    // Legend on the title row, right-aligned, so it never covers data.
    let mut lx = area.x + area.w - 10;
    for s in series.iter().rev() {
        lx -= Canvas::text_width(s.label) + 20;
        c.fill_rect(
            Rect {
                x: lx,
                y: area.y + 4,
                w: 12,
                h: 3,
            },
            s.color,
        );
        c.text(lx + 16, area.y + 2, s.label, BLACK);
    }
}

/// A histogram of `values` with `bins` equal-width bins.
pub fn histogram(
    c: &mut Canvas,
    area: Rect,
    title: &str,
    x_label: &str,
    values: &[f64],
    bins: usize,
) {
    let finite: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    if finite.is_empty() || bins == 0 {
        c.text(area.x + 4, area.y + 2, title, BLACK);
        c.text(area.x + 4, area.y + 4 + GLYPH_H, "NO DATA", RED);
        return;
    }
    let lo = finite.iter().copied().fold(f64::INFINITY, f64::min);
    let mut hi = finite.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if hi <= lo {
        hi = lo + 1.0;
    }
    let width = (hi - lo) / bins as f64;
    let mut counts = vec![0u64; bins];
    for v in &finite {
        let i = (((v - lo) / width) as usize).min(bins - 1);
        counts[i] += 1;
    }
    let top = *counts.iter().max().unwrap_or(&1) as f64;
    let map = axes(c, area, title, x_label, (lo, hi, 0.0, top * 1.05));
    for (i, &n) in counts.iter().enumerate() {
        if n == 0 {
            continue;
        }
        let (xa, y_top) = map(lo + i as f64 * width, n as f64);
        let (xb, y_base) = map(lo + (i + 1) as f64 * width, 0.0);
        c.fill_rect(
            Rect {
                x: xa + 1,
                y: y_top,
                w: (xb - xa - 1).max(1),
                h: (y_base - y_top).max(1),
            },
            BLUE,
        );
    }
}

/// The 5x7 bitmap of a character; bit 4 is the leftmost column.
fn glyph(ch: char) -> [u8; 7] {
    match ch.to_ascii_uppercase() {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        ' ' => [0; 7],
        '.' => [0, 0, 0, 0, 0, 0x0C, 0x0C],
        ',' => [0, 0, 0, 0, 0x0C, 0x04, 0x08],
        '-' => [0, 0, 0, 0x1F, 0, 0, 0],
        ':' => [0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0],
        '/' => [0x01, 0x02, 0x02, 0x04, 0x08, 0x08, 0x10],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '[' => [0x0E, 0x08, 0x08, 0x08, 0x08, 0x08, 0x0E],
        ']' => [0x0E, 0x02, 0x02, 0x02, 0x02, 0x02, 0x0E],
        '_' => [0, 0, 0, 0, 0, 0, 0x1F],
        '=' => [0, 0, 0x1F, 0, 0x1F, 0, 0],
        '+' => [0, 0x04, 0x04, 0x1F, 0x04, 0x04, 0],
        '<' => [0x02, 0x04, 0x08, 0x10, 0x08, 0x04, 0x02],
        '>' => [0x08, 0x04, 0x02, 0x01, 0x02, 0x04, 0x08],
        '#' => [0x0A, 0x0A, 0x1F, 0x0A, 0x1F, 0x0A, 0x0A],
        '!' => [0x04, 0x04, 0x04, 0x04, 0x04, 0, 0x04],
        '\'' => [0x04, 0x04, 0x08, 0, 0, 0, 0],
        '"' => [0x0A, 0x0A, 0, 0, 0, 0, 0],
        '*' => [0, 0x04, 0x15, 0x0E, 0x15, 0x04, 0],
        _ => [0x0E, 0x11, 0x01, 0x02, 0x04, 0, 0x04], // '?'
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_numbers_inside_the_range() {
        assert_eq!(
            nice_ticks(0.0, 10.0, 5),
            vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]
        );
        let t = nice_ticks(-0.33, 0.71, 4);
        assert!(t.iter().all(|v| (-0.33..=0.71).contains(v)), "{t:?}");
        assert!(t.contains(&0.0));
    }

    #[test]
    fn png_has_valid_structure_and_pixels() {
        let mut c = Canvas::new(40, 20, WHITE);
        c.line(0, 0, 39, 19, RED);
        c.text(2, 2, "Ab1", BLACK);
        assert_eq!(c.pixel(0, 0), Some(RED));
        assert_eq!(c.pixel(39, 19), Some(RED));
        let png = c.encode_png();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        assert_eq!(&png[12..16], b"IHDR");
        assert_eq!(u32::from_be_bytes(png[16..20].try_into().unwrap()), 40);
        assert!(png.ends_with(&[0xAE, 0x42, 0x60, 0x82]), "IEND CRC");
    }
}
