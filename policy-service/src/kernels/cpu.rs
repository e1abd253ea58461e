//! Fused f32 kernels for the CPU, where RDT spends its time (forward values only, no gradients).
//!
//! candle's generic ops allocate a tensor per step and cross a thread barrier for every
//! element-wise op, which on a small machine costs more than the 67-token arithmetic itself. These
//! kernels do each hot operation in one pass over plain slices: linear layers with bias,
//! activation and residual fused around the GEMM; per-head RmsNorm; attention over strided heads
//! with a vectorised softmax. Other dtypes and devices keep the candle path.

use candle_core::{DType, Storage, Tensor};
use rayon::prelude::*;

use super::matmul::{sgemm_nt, Gemm, WeightRef, PAR_MIN_MACS};
use super::packed::{self, PackedInput, PackedWeights};

/// Runs `f` on the contiguous f32 data of CPU tensors; `None` if any is not an f32 CPU tensor
/// with a contiguous layout (the caller then takes the generic path).
pub(crate) fn with_f32<R>(ts: &[&Tensor], f: impl FnOnce(&[&[f32]]) -> R) -> Option<R> {
    if ts
        .iter()
        .any(|t| t.dtype() != DType::F32 || !t.device().is_cpu())
    {
        return None;
    }
    let guards: Vec<_> = ts.iter().map(|t| t.storage_and_layout()).collect();
    let mut slices = Vec::with_capacity(ts.len());
    for (g, layout) in &guards {
        let Storage::Cpu(cpu) = &**g else { return None };
        let (a, b) = layout.contiguous_offsets()?;
        slices.push(&cpu.as_slice::<f32>().ok()?[a..b]);
    }
    Some(f(&slices))
}

/// Compiles `$body` three times (AVX-512, AVX2+FMA, baseline) and picks one at run time, so the
/// element-wise loops vectorise to the widest registers the CPU has.
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),*) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn imp($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512bw,avx512dq,avx2,fma")]
                fn v4($($arg: $ty),*) $(-> $ret)? { imp($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                fn v3($($arg: $ty),*) $(-> $ret)? { imp($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                    && std::arch::is_x86_feature_detected!("avx512bw")
                    && std::arch::is_x86_feature_detected!("avx512dq")
                {
                    // SAFETY: the CPU has the features `v4` is compiled for.
                    return unsafe { v4($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU has the features `v3` is compiled for.
                    return unsafe { v3($($arg),*) };
                }
            }
            imp($($arg),*)
        }
    };
}

const LANES: usize = 16;

/// exp(x) for finite x or -inf, within about 2 ulp (Cephes `expf`), branch-free so it vectorises.
/// Arguments below -87.3 (including -inf from masked keys) give exactly 0.
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding and subtracting it rounds to an integer
    let xc = x.clamp(-87.3, 88.3);
    let fx = (xc * LOG2E + ROUND) - ROUND;
    let r = xc - fx * C1;
    let r = r - fx * C2;
    let z = r * r;
    let mut y = 1.987_569_1e-4f32;
    y = y * r + 1.398_199_9e-3;
    y = y * r + 8.333_452e-3;
    y = y * r + 4.166_579_6e-2;
    y = y * r + 1.666_666_5e-1;
    y = y * r + 0.5;
    y = y * z + r + 1.0;
    // 2^fx from the float bits: for integral 0 <= v < 2^23, v + 2^23 holds v in its mantissa.
    let pow2 = f32::from_bits(((fx + 127.0 + 8_388_608.0).to_bits() & 0x7f_ffff) << 23);
    if x < -87.3 {
        0.0
    } else {
        y * pow2
    }
}

/// GELU with the tanh approximation (`nn.GELU(approximate="tanh")`), tanh via [`exp`].
#[inline(always)]
fn gelu(x: f32) -> f32 {
    const BETA: f32 = 0.797_884_6; // sqrt(2 / pi)
    let s = BETA * (x + 0.044715 * x * x * x);
    let a = if s < 0.0 { -s } else { s };
    let t = 1.0 - 2.0 / (exp(2.0 * a) + 1.0);
    let t = if s < 0.0 { -t } else { t };
    0.5 * x * (1.0 + t)
}

#[inline(always)]
fn lane_sum(v: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let chunks = v.chunks_exact(LANES);
    let rem = chunks.remainder();
    for c in chunks {
        for i in 0..LANES {
            acc[i] += c[i];
        }
    }
    let mut s = 0f32;
    for r in rem {
        s += r;
    }
    for a in acc {
        s += a;
    }
    s
}

multiversion! {
    fn gelu_slice(v: &mut [f32]) {
        for x in v.iter_mut() {
            *x = gelu(*x);
        }
    }
}

multiversion! {
    /// Normalises `x` (one head or one token) into `out` with weight `w`.
    fn norm_chunk(x: &[f32], w: &[f32], out: &mut [f32], true_rms: bool, eps: f32) {
        let n = x.len() as f32;
        let denom = if true_rms {
            let mut acc = [0f32; LANES];
            let chunks = x.chunks_exact(LANES);
            let mut s = 0f32;
            for r in chunks.remainder() {
                s += r * r;
            }
            for c in chunks {
                for i in 0..LANES {
                    acc[i] += c[i] * c[i];
                }
            }
            for a in acc {
                s += a;
            }
            s / n
        } else {
            let mean = lane_sum(x) / n;
            let mut acc = [0f32; LANES];
            let chunks = x.chunks_exact(LANES);
            let mut s = 0f32;
            for r in chunks.remainder() {
                s += (r - mean) * (r - mean);
            }
            for c in chunks {
                for i in 0..LANES {
                    let d = c[i] - mean;
                    acc[i] += d * d;
                }
            }
            for a in acc {
                s += a;
            }
            s / (n - 1.0).max(1.0)
        };
        let scale = 1.0 / (denom + eps).sqrt();
        for ((o, &v), &wv) in out.iter_mut().zip(x).zip(w) {
            *o = v * scale * wv;
        }
    }
}

multiversion! {
    fn add_assign(dst: &mut [f32], src: &[f32]) {
        for (d, s) in dst.iter_mut().zip(src) {
            *d += s;
        }
    }
}

/// Which RMS norm the kernels compute: `x * rsqrt(denominator(x) + eps) * w`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct NormForm {
    pub denominator: NormDenominator,
    pub eps: f32,
}

/// What a norm divides by (under the square root).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum NormDenominator {
    /// The mean-centred variance divided by N-1 (timm <= 1.0.12); x itself is not centred.
    UnbiasedVariance,
    /// The mean of x^2.
    MeanSquare,
}

impl NormForm {
    fn true_rms(&self) -> bool {
        self.denominator == NormDenominator::MeanSquare
    }
}

/// Activation fused after a linear layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    Identity,
    Gelu,
}

/// Element-wise passes below this many values run on one thread.
const PAR_MIN_ELEMS: usize = 1 << 17;

/// `act(x W^T + b) + residual` for x (rows x k), W (n x k).
#[allow(clippy::too_many_arguments)]
pub(crate) fn linear(
    backend: Gemm,
    w: WeightRef,
    x: &[f32],
    rows: usize,
    k: usize,
    n: usize,
    bias: Option<&[f32]>,
    residual: Option<&[f32]>,
    act: Act,
) -> Vec<f32> {
    let mut out = vec![0f32; rows * n];
    linear_into(&mut out, backend, w, x, rows, k, n, bias, residual, act);
    out
}

thread_local! {
    /// Output buffer of [`linear_scratch`], reused so large one-off projections do not pay for
    /// fresh pages every call.
    static LINEAR_SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// [`linear`] into a per-thread buffer that `f` reads (for outputs consumed at once, like the
/// image K/V projections that are packed right after).
#[allow(clippy::too_many_arguments)]
pub(crate) fn linear_scratch<R>(
    backend: Gemm,
    w: WeightRef,
    x: &[f32],
    rows: usize,
    k: usize,
    n: usize,
    bias: Option<&[f32]>,
    f: impl FnOnce(&[f32]) -> R,
) -> R {
    LINEAR_SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < rows * n {
                buf.resize(rows * n, 0.0);
            }
            let out = &mut buf[..rows * n];
            linear_into(out, backend, w, x, rows, k, n, bias, None, Act::Identity);
            f(out)
        }
        Err(_) => f(&linear(
            backend,
            w,
            x,
            rows,
            k,
            n,
            bias,
            None,
            Act::Identity,
        )),
    })
}

/// [`linear`] writing every element of `out` (rows x n).
#[allow(clippy::too_many_arguments)]
fn linear_into(
    out: &mut [f32],
    backend: Gemm,
    w: WeightRef,
    x: &[f32],
    rows: usize,
    k: usize,
    n: usize,
    bias: Option<&[f32]>,
    residual: Option<&[f32]>,
    act: Act,
) {
    let init = bias.is_some() || (residual.is_some() && act == Act::Identity);
    if init {
        for (i, row) in out.chunks_exact_mut(n).enumerate() {
            match bias {
                Some(b) => row.copy_from_slice(b),
                None => row.fill(0.0),
            }
            if let (Some(r), Act::Identity) = (residual, act) {
                add_assign(row, &r[i * n..(i + 1) * n]);
            }
        }
    }
    match w {
        WeightRef::Packed(p) if packed::gemm(p, x, rows, out, init) => {}
        WeightRef::Packed(p) => sgemm_nt(backend, rows, n, k, x, &p.unpack(), out, init),
        WeightRef::Plain(w) => sgemm_nt(backend, rows, n, k, x, w, out, init),
    }
    if act == Act::Gelu {
        if out.len() >= PAR_MIN_ELEMS {
            out.par_chunks_mut(PAR_MIN_ELEMS / 4).for_each(gelu_slice);
        } else {
            gelu_slice(out);
        }
        if let Some(r) = residual {
            add_assign(out, r);
        }
    }
}

/// Columns `[start, end)` of each row are normalised in chunks of `chunk` with `weight`.
pub(crate) struct Segment<'a> {
    pub start: usize,
    pub end: usize,
    pub chunk: usize,
    pub weight: &'a [f32],
}

/// Copies rows of `width` values, adding `add` (rows repeating every `add_period` rows) if given,
/// and normalises the segments.
pub(crate) fn norm_segments(
    x: &[f32],
    width: usize,
    segments: &[Segment],
    norm: NormForm,
    add: Option<(&[f32], usize)>,
) -> Vec<f32> {
    let rows = x.len() / width.max(1);
    let mut out = vec![0f32; rows * width];
    let (true_rms, eps) = (norm.true_rms(), norm.eps);
    let do_rows = |first_row: usize, out_rows: &mut [f32], scratch: &mut Vec<f32>| {
        for (i, o) in out_rows.chunks_exact_mut(width).enumerate() {
            let r = first_row + i;
            let src = &x[r * width..(r + 1) * width];
            scratch.clear();
            scratch.extend_from_slice(src);
            if let Some((a, period)) = add {
                let ar = r % period;
                add_assign(scratch, &a[ar * width..(ar + 1) * width]);
            }
            o.copy_from_slice(scratch);
            for s in segments {
                for c in (s.start..s.end).step_by(s.chunk) {
                    norm_chunk(
                        &scratch[c..c + s.chunk],
                        s.weight,
                        &mut o[c..c + s.chunk],
                        true_rms,
                        eps,
                    );
                }
            }
        }
    };
    if rows * width >= PAR_MIN_ELEMS && rows > 1 {
        let per = (PAR_MIN_ELEMS / 4 / width).max(1);
        out.par_chunks_mut(per * width)
            .enumerate()
            .for_each_init(Vec::new, |scratch, (ci, o)| do_rows(ci * per, o, scratch));
    } else {
        do_rows(0, &mut out, &mut Vec::new());
    }
    out
}

/// Heads inside rows: element (batch b, token t, head h, d) is at
/// `(b * tokens + t) * row_stride + col + h * head_dim + d`.
#[derive(Clone, Copy)]
pub(crate) struct Heads<'a> {
    pub data: &'a [f32],
    pub row_stride: usize,
    pub col: usize,
}

impl Heads<'_> {
    fn fits(&self, batch: usize, tokens: usize, width: usize) -> bool {
        batch * tokens == 0
            || self.data.len() >= (batch * tokens - 1) * self.row_stride + self.col + width
    }
}

/// Keys and values of one condition packed per (batch item, head) for [`attention_packed`]:
/// K_h as a packed (l x hd) input and V_h^T as a packed (hd x l) weight, so that both products
/// of a step, `S^T = K_h Q_h^T` and `O = S V_h`, run on the packed GEMM with nothing of the
/// condition repacked per step.
#[derive(Debug)]
pub(crate) struct PackedKv {
    batch: usize,
    l: usize,
    heads: usize,
    hd: usize,
    k: Vec<PackedInput>,
    vt: Vec<PackedWeights>,
}

impl PackedKv {
    /// Packs K and V, given as heads inside rows of `l` tokens per batch item.
    pub(crate) fn pack(
        k: Heads,
        v: Heads,
        batch: usize,
        l: usize,
        heads: usize,
        hd: usize,
    ) -> PackedKv {
        let width = heads * hd;
        assert!(
            k.fits(batch, l, width) && v.fits(batch, l, width),
            "PackedKv: slices shorter than their shapes"
        );
        let one = |bh: usize| {
            let (bi, h) = (bh / heads, bh % heads);
            let ko = bi * l * k.row_stride + k.col + h * hd;
            let vo = bi * l * v.row_stride + v.col + h * hd;
            (
                PackedInput::pack_strided(k.data, l, hd, k.row_stride, 1, ko),
                PackedWeights::pack_strided(v.data, hd, l, 1, v.row_stride, vo),
            )
        };
        let tasks = batch * heads;
        let packed: Vec<(PackedInput, PackedWeights)> =
            if tasks > 1 && l * width * batch >= PAR_MIN_ELEMS {
                (0..tasks).into_par_iter().map(one).collect()
            } else {
                (0..tasks).map(one).collect()
            };
        let (k, vt) = packed.into_iter().unzip();
        PackedKv {
            batch,
            l,
            heads,
            hd,
            k,
            vt,
        }
    }
}

thread_local! {
    /// (S^T, packed S) of the head being computed on this thread.
    static ATTENTION_SCRATCH: std::cell::RefCell<(Vec<f32>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

impl PackedKv {
    /// Packs the K/V of a projected condition `kv` (batch*l rows of [k | v], width 2*heads*hd)
    /// in one pass: `add` (rows repeating every `l`) is added first, then K is normalised per
    /// head with `k_norm`, as [`norm_segments`] would, without materialising the normalised copy.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn pack_normed(
        kv: &[f32],
        add: Option<&[f32]>,
        batch: usize,
        l: usize,
        heads: usize,
        hd: usize,
        k_norm: &[f32],
        norm: NormForm,
    ) -> PackedKv {
        let row = 2 * heads * hd;
        assert!(
            kv.len() >= batch * l * row,
            "PackedKv: kv shorter than its shape"
        );
        let rows = |bi: usize, t: usize| &kv[(bi * l + t) * row..(bi * l + t + 1) * row];
        Self::pack_normed_rows(rows, add, batch, l, heads, hd, k_norm, norm)
    }

    /// [`PackedKv::pack_normed`] with token t of batch item b at `rows(b, t)` (each 2*heads*hd
    /// long): the rows of cached frames are read where they are, without concatenating them.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn pack_normed_rows<'a>(
        rows: impl Fn(usize, usize) -> &'a [f32] + Sync,
        add: Option<&[f32]>,
        batch: usize,
        l: usize,
        heads: usize,
        hd: usize,
        k_norm: &[f32],
        norm: NormForm,
    ) -> PackedKv {
        let width = heads * hd;
        let row = 2 * width;
        assert!(
            add.is_none_or(|a| a.len() >= l * row),
            "PackedKv: add shorter than (l, 2H)"
        );
        assert!(k_norm.len() >= hd, "PackedKv: k_norm shorter than head_dim");
        let (true_rms, eps) = (norm.true_rms(), norm.eps);
        // Columns [c, c + hd) of token t (plus `add`) into `out`.
        let head = |bi: usize, t: usize, c: usize, out: &mut [f32]| {
            out.copy_from_slice(&rows(bi, t)[c..c + hd]);
            if let Some(a) = add {
                add_assign(out, &a[t * row + c..t * row + c + hd]);
            }
        };
        let one = |bh: usize| {
            let (bi, h) = (bh / heads, bh % heads);
            let mut raw = vec![0f32; hd];
            let k = PackedInput::from_rows(l, hd, |t, out| {
                head(bi, t, h * hd, &mut raw);
                norm_chunk(&raw, &k_norm[..hd], out, true_rms, eps);
            });
            let vt = PackedWeights::from_columns(hd, l, |t, col| {
                head(bi, t, width + h * hd, &mut raw[..]);
                col.copy_from_slice(&raw);
            });
            (k, vt)
        };
        let tasks = batch * heads;
        let packed: Vec<(PackedInput, PackedWeights)> =
            if tasks > 1 && l * width * batch >= PAR_MIN_ELEMS {
                (0..tasks).into_par_iter().map(one).collect()
            } else {
                (0..tasks).map(one).collect()
            };
        let (k, vt) = packed.into_iter().unzip();
        PackedKv {
            batch,
            l,
            heads,
            hd,
            k,
            vt,
        }
    }
}

/// Whether the packed attention kernels run on this CPU.
pub(crate) fn attention_available() -> bool {
    packed::available()
}

multiversion! {
    /// One key row of S^T: `x * scale + bias`, folded into the running column maxima.
    fn scale_bias_max(row: &mut [f32], scale: f32, bias: f32, colmax: &mut [f32]) {
        for (x, m) in row.iter_mut().zip(colmax.iter_mut()) {
            *x = *x * scale + bias;
            *m = if *x > *m { *x } else { *m };
        }
    }
}

multiversion! {
    /// One key row of S^T: exp(x - column max) into `out`, added to the column sums.
    fn exp_sum(row: &[f32], colmax: &[f32], colsum: &mut [f32], out: &mut [f32]) {
        for (((x, m), s), o) in row.iter().zip(colmax).zip(colsum.iter_mut()).zip(out.iter_mut()) {
            let e = exp(*x - *m);
            *s += e;
            *o = e;
        }
    }
}

/// softmax(q k^T * scale + bias) v for every batch item and head, q having `n` tokens per batch
/// item and `bias` being (batch, l). Returns (batch, n, heads * hd). Needs
/// [`attention_available`].
///
/// Per head the scores are computed transposed, S^T (l x n), so the softmax over keys runs down
/// columns with the n queries in vector lanes; the exponentials are written straight into the
/// packed input layout of S for the second product, and the 1/sum normalisation is applied to
/// the (n x hd) result instead of the (n x l) probabilities.
pub(crate) fn attention_packed(
    q: Heads,
    kv: &PackedKv,
    n: usize,
    bias: Option<&[f32]>,
    scale: f32,
) -> Vec<f32> {
    let (batch, l, heads, hd) = (kv.batch, kv.l, kv.heads, kv.hd);
    let width = heads * hd;
    assert!(
        q.fits(batch, n, width),
        "attention: q shorter than its shape"
    );
    assert!(
        bias.is_none_or(|b| b.len() >= batch * l),
        "attention: bias shorter than (batch, l)"
    );
    const P: usize = packed::INPUT_PANEL_ROWS;
    let task = |bh: usize| -> Vec<f32> {
        let (bi, h) = (bh / heads, bh % heads);
        let qw = PackedWeights::pack_strided(
            q.data,
            n,
            hd,
            q.row_stride,
            1,
            bi * n * q.row_stride + q.col + h * hd,
        );
        let b = bias.map(|b| &b[bi * l..(bi + 1) * l]);
        let panels = n.div_ceil(P);
        let mut colmax = vec![f32::NEG_INFINITY; n];
        let mut colsum = vec![0f32; n];
        let mut e = vec![0f32; panels * P];
        let mut o = vec![0f32; n * hd];
        // Scores and probabilities live in per-thread buffers reused across heads and steps.
        ATTENTION_SCRATCH.with_borrow_mut(|(st, sp)| {
            st.resize(l * n, 0.0);
            sp.resize(PackedInput::layout_len(n, l), 0.0);
            let ok = packed::gemm_packed_serial(&qw, &kv.k[bh], st, false);
            for (li, row) in st.chunks_exact_mut(n.max(1)).enumerate() {
                scale_bias_max(row, scale, b.map_or(0.0, |b| b[li]), &mut colmax);
            }
            for (li, row) in st.chunks_exact(n.max(1)).enumerate() {
                exp_sum(row, &colmax, &mut colsum, &mut e[..n]);
                for ri in 0..panels {
                    let dst = ri * l * P + li * P;
                    sp[dst..dst + P].copy_from_slice(&e[ri * P..(ri + 1) * P]);
                }
            }
            let ok = ok && packed::gemm_layout_serial(&kv.vt[bh], n, l, sp, &mut o, false);
            assert!(
                ok,
                "attention_packed called where attention_available() is false"
            );
        });
        for (row, s) in o.chunks_exact_mut(hd.max(1)).zip(&colsum) {
            let inv = 1.0 / s;
            for v in row.iter_mut() {
                *v *= inv;
            }
        }
        o
    };
    per_head(batch, heads, (n, l, hd), width, task)
}

/// softmax(q k^T * scale + bias) v over strided heads, as [`attention_packed`] computes it:
/// packed on CPUs that run the packed kernels, else [`attention_strided`].
#[allow(clippy::too_many_arguments)]
pub(crate) fn attention(
    q: Heads,
    k: Heads,
    v: Heads,
    batch: usize,
    n: usize,
    l: usize,
    heads: usize,
    hd: usize,
    bias: Option<&[f32]>,
    scale: f32,
) -> Vec<f32> {
    if !attention_available() {
        return attention_strided(q, k, v, batch, n, l, heads, hd, bias, scale);
    }
    attention_packed(
        q,
        &PackedKv::pack(k, v, batch, l, heads, hd),
        n,
        bias,
        scale,
    )
}

/// dst (m x n, row stride `dst_rs`) = lhs (m x k) * rhs (k x n), each operand addressed by its
/// row and column strides, on the `gemm` crate, serial.
#[allow(clippy::too_many_arguments)]
fn gemm_strided(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    dst_rs: usize,
    lhs: &[f32],
    (lhs_rs, lhs_cs): (usize, usize),
    rhs: &[f32],
    (rhs_rs, rhs_cs): (usize, usize),
) {
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    assert!(
        (m - 1) * dst_rs + n <= dst.len()
            && (m - 1) * lhs_rs + (k - 1) * lhs_cs < lhs.len()
            && (k - 1) * rhs_rs + (n - 1) * rhs_cs < rhs.len(),
        "gemm_strided: slices shorter than their shapes"
    );
    // SAFETY: the assert above bounds the largest index each operand's strides reach.
    unsafe {
        ::gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            false,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            ::gemm::Parallelism::None,
        );
    }
}

/// [`attention`] without the packed kernels (CPUs without AVX-512), by the same algorithm as
/// [`attention_packed`] (S^T with the queries in vector lanes, 1/sum applied to the output) on
/// the `gemm` crate reading the heads where they are, one serial task per (batch item, head),
/// the tasks in parallel. candle's generic ops, which such CPUs took before, cross a thread
/// hand-off for every (item, head) matmul and allocate a tensor per element-wise step, so a
/// batch of B cost about B batches of one.
#[allow(clippy::too_many_arguments)]
pub(crate) fn attention_strided(
    q: Heads,
    k: Heads,
    v: Heads,
    batch: usize,
    n: usize,
    l: usize,
    heads: usize,
    hd: usize,
    bias: Option<&[f32]>,
    scale: f32,
) -> Vec<f32> {
    let width = heads * hd;
    assert!(
        q.fits(batch, n, width) && k.fits(batch, l, width) && v.fits(batch, l, width),
        "attention: q, k or v shorter than its shape"
    );
    assert!(
        bias.is_none_or(|b| b.len() >= batch * l),
        "attention: bias shorter than (batch, l)"
    );
    let task = |bh: usize| -> Vec<f32> {
        let (bi, h) = (bh / heads, bh % heads);
        let at = |x: &Heads, tokens: usize| bi * tokens * x.row_stride + x.col + h * hd;
        let (qo, ko, vo) = (at(&q, n), at(&k, l), at(&v, l));
        let b = bias.map(|b| &b[bi * l..(bi + 1) * l]);
        let mut colmax = vec![f32::NEG_INFINITY; n];
        let mut colsum = vec![0f32; n];
        let mut o = vec![0f32; n * hd];
        ATTENTION_SCRATCH.with_borrow_mut(|(st, e)| {
            st.resize(l * n, 0.0);
            e.resize(l * n, 0.0);
            // S^T (l x n) = K_h Q_h^T.
            gemm_strided(
                (l, n, hd),
                st,
                n,
                &k.data[ko..],
                (k.row_stride, 1),
                &q.data[qo..],
                (1, q.row_stride),
            );
            for (li, row) in st.chunks_exact_mut(n.max(1)).enumerate() {
                scale_bias_max(row, scale, b.map_or(0.0, |b| b[li]), &mut colmax);
            }
            for (row, out) in st.chunks_exact(n.max(1)).zip(e.chunks_exact_mut(n.max(1))) {
                exp_sum(row, &colmax, &mut colsum, out);
            }
            // O (n x hd) = S V_h, S read through its transpose.
            gemm_strided(
                (n, hd, l),
                &mut o,
                hd,
                e,
                (1, n),
                &v.data[vo..],
                (v.row_stride, 1),
            );
        });
        for (row, s) in o.chunks_exact_mut(hd.max(1)).zip(&colsum) {
            let inv = 1.0 / s;
            for x in row.iter_mut() {
                *x *= inv;
            }
        }
        o
    };
    per_head(batch, heads, (n, l, hd), width, task)
}

/// Runs `task` for every (request, head) pair, `bh = request * heads + head`, each giving that
/// head's `n x hd` output, in parallel when the work is large enough, and lays the heads out
/// as `[batch, n, width]` rows.
fn per_head(
    batch: usize,
    heads: usize,
    (n, l, hd): (usize, usize, usize),
    width: usize,
    task: impl Fn(usize) -> Vec<f32> + Sync + Send,
) -> Vec<f32> {
    let tasks = batch * heads;
    let blocks: Vec<Vec<f32>> = if tasks > 1 && n * l * hd * tasks >= PAR_MIN_MACS {
        (0..tasks).into_par_iter().map(task).collect()
    } else {
        (0..tasks).map(task).collect()
    };
    let mut out = vec![0f32; batch * n * width];
    for (bh, blk) in blocks.iter().enumerate() {
        let (bi, h) = (bh / heads, bh % heads);
        for t in 0..n {
            let dst = (bi * n + t) * width + h * hd;
            out[dst..dst + hd].copy_from_slice(&blk[t * hd..(t + 1) * hd]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use integration_tests::stack::{skip_cpu, SkipRefused};

    #[test]
    fn exp_is_accurate_and_zero_below_range() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let got = exp(x) as f64;
            let want = (x as f64).exp();
            worst = worst.max(((got - want) / want).abs());
            x += 0.0137;
        }
        assert!(worst < 3e-7, "max rel error {worst}");
        assert_eq!(exp(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp(-100.0), 0.0);
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn gelu_matches_the_tanh_formula() {
        for i in -2000..2000 {
            let x = i as f32 * 0.005;
            let xd = x as f64;
            let want = 0.5
                * xd
                * (1.0
                    + ((2.0 / std::f64::consts::PI).sqrt() * (xd + 0.044715 * xd.powi(3))).tanh());
            let mut v = [x];
            gelu_slice(&mut v);
            assert!(
                (v[0] as f64 - want).abs() < 1e-6 * (1.0 + want.abs()),
                "gelu({x}) = {} vs {want}",
                v[0]
            );
        }
    }

    #[test]
    fn attention_matches_a_naive_loop() -> Result<(), SkipRefused> {
        check_attention(attention_strided as Kernel);
        if !attention_available() {
            // On CI a failure unless the runner says its CPU lacks them (`.ci/run` does, from
            // /proc/cpuinfo); the portable path these kernels replace is tested everywhere.
            return skip_cpu("cpu::attention_matches_a_naive_loop", "AVX-512 F/VL/BW/DQ");
        }
        check_attention(attention as Kernel);
        Ok(())
    }

    /// `attention`'s signature, so both kernels go through one check.
    type Kernel = fn(
        Heads<'_>,
        Heads<'_>,
        Heads<'_>,
        usize,
        usize,
        usize,
        usize,
        usize,
        Option<&[f32]>,
        f32,
    ) -> Vec<f32>;

    /// `kernel` against a naive f64 loop, with strided q, k, v and a masked key.
    fn check_attention(kernel: Kernel) {
        let (b, n, l, heads, hd) = (2, 3, 5, 2, 4);
        let width = heads * hd;
        let val = |i: usize| ((i * 7919) % 113) as f32 / 37.0 - 1.5;
        // q inside rows of width 3*width at column width (like the k part of a qkv tensor).
        let q: Vec<f32> = (0..b * n * 3 * width).map(val).collect();
        let kv: Vec<f32> = (0..b * l * 2 * width).map(|i| val(i + 11)).collect();
        let bias: Vec<f32> = (0..b * l)
            .map(|i| if i == 3 { f32::NEG_INFINITY } else { 0.0 })
            .collect();
        let got = kernel(
            Heads {
                data: &q,
                row_stride: 3 * width,
                col: width,
            },
            Heads {
                data: &kv,
                row_stride: 2 * width,
                col: 0,
            },
            Heads {
                data: &kv,
                row_stride: 2 * width,
                col: width,
            },
            b,
            n,
            l,
            heads,
            hd,
            Some(&bias),
            0.5,
        );
        for bi in 0..b {
            for h in 0..heads {
                for t in 0..n {
                    let qv = |d: usize| q[(bi * n + t) * 3 * width + width + h * hd + d] as f64;
                    let kk = |j: usize, d: usize| kv[(bi * l + j) * 2 * width + h * hd + d] as f64;
                    let vv = |j: usize, d: usize| {
                        kv[(bi * l + j) * 2 * width + width + h * hd + d] as f64
                    };
                    let s: Vec<f64> = (0..l)
                        .map(|j| {
                            (0..hd).map(|d| qv(d) * kk(j, d)).sum::<f64>() * 0.5
                                + bias[bi * l + j] as f64
                        })
                        .collect();
                    let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
                    let z: f64 = e.iter().sum();
                    for d in 0..hd {
                        let want: f64 = (0..l).map(|j| e[j] / z * vv(j, d)).sum();
                        let g = got[(bi * n + t) * width + h * hd + d] as f64;
                        assert!(
                            (g - want).abs() < 1e-5,
                            "b{bi} h{h} t{t} d{d}: {g} vs {want}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn linear_fuses_bias_activation_and_residual() {
        let x = [1f32, 2., -1., 0.5];
        let w = [0.5f32, -1., 2., 1.];
        let b = [0.1f32, -0.2];
        let r = [10f32, 20., 30., 40.];
        for backend in Gemm::built() {
            let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
            let pw = PackedWeights::pack(&w, 2, 2);
            let wr = || {
                if backend == Gemm::Packed {
                    WeightRef::Packed(&pw)
                } else {
                    WeightRef::Plain(&w)
                }
            };
            let y = linear(
                backend,
                wr(),
                &x,
                2,
                2,
                2,
                Some(&b),
                Some(&r),
                Act::Identity,
            );
            assert!(close(&y, &[8.6, 23.8, 29.1, 38.3]), "{backend:?}: {y:?}");
            let g = linear(backend, wr(), &x, 2, 2, 2, Some(&b), None, Act::Gelu);
            let mut want = [-1.4f32, 3.8, -0.9, -1.7];
            gelu_slice(&mut want);
            assert!(close(&g, &want), "{backend:?}: {g:?}");
            let n = linear(backend, wr(), &x, 2, 2, 2, None, None, Act::Identity);
            assert!(close(&n, &[-1.5, 4., -1., -1.5]), "{backend:?}: {n:?}");
        }
    }
}
