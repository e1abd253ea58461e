//! f32 GEMM against pre-packed weights, for AVX-512 CPUs.
//!
//! A linear layer computes `c (m x n) = a (m x k) W^T`. The weights never change, so they are
//! packed once, at load time, into panels of 32 output features laid out k-major
//! (`[n/32][k][32]`): the micro-kernel then reads two contiguous vectors of W per k and broadcasts
//! 12 input values, keeping a 32 x 12 tile of c in 24 registers. The input rows are packed per
//! call into matching 12-row panels. Loops are blocked BLIS style so a k-slice of the input panel
//! sits in L1 and the weight block in L2. This runs the 67-token layers of a denoising step and
//! the 4374-token image projections at the same efficiency.

use rayon::prelude::*;

/// Output features per weight panel (two AVX-512 vectors).
const MR: usize = 32;
/// Input rows per micro-tile.
const NR: usize = 12;
/// k-slice length: a 256 x 32 weight slice (32 KB) and a 256 x 12 input slice fit in L1.
const KC: usize = 256;
/// k-steps the micro-kernel prefetches ahead.
const PREFETCH: usize = 8;
/// Weight panels per task (their k-slices stay in L2 while the input panels pass).
const PANELS_PER_TASK: usize = 4;
/// Input row panels per task (their k-slices stay in L2 across the tasks of one row block).
const ROW_PANELS_PER_TASK: usize = 48;

/// Whether this CPU runs the packed kernels (AVX-512 F/VL/BW/DQ).
pub(crate) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512dq")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// A (n x k) row-major weight matrix in panel layout `[ceil(n/32)][k][32]`, zero-padded.
#[derive(Debug, Clone)]
pub struct PackedWeights {
    n: usize,
    k: usize,
    data: Vec<f32>,
}

impl PackedWeights {
    /// Packs `w` (n x k, row-major).
    pub fn pack(w: &[f32], n: usize, k: usize) -> PackedWeights {
        assert_eq!(w.len(), n * k, "PackedWeights::pack: w is not n x k");
        Self::pack_strided(w, n, k, k, 1, 0)
    }

    /// Packs the (n x k) matrix whose element (j, p) is `w[offset + j * rs + p * cs]` (one head
    /// of a K/V tensor, or its transpose).
    pub fn pack_strided(
        w: &[f32],
        n: usize,
        k: usize,
        rs: usize,
        cs: usize,
        offset: usize,
    ) -> PackedWeights {
        if n > 0 && k > 0 {
            let last = offset + (n - 1) * rs + (k - 1) * cs;
            assert!(
                last < w.len(),
                "PackedWeights::pack_strided: index {last} outside {}",
                w.len()
            );
        }
        let panels = n.div_ceil(MR);
        let mut data = vec![0f32; panels * k * MR];
        if data.is_empty() {
            return PackedWeights { n, k, data };
        }
        // Walk the source along its unit stride, so each cache line is read once.
        let fill = |pi: usize, panel: &mut [f32]| {
            let rows = MR.min(n - pi * MR);
            if cs == 1 {
                for r in 0..rows {
                    let base = offset + (pi * MR + r) * rs;
                    for (p, &v) in w[base..base + k].iter().enumerate() {
                        panel[p * MR + r] = v;
                    }
                }
            } else {
                for p in 0..k {
                    let base = offset + pi * MR * rs + p * cs;
                    for r in 0..rows {
                        panel[p * MR + r] = w[base + r * rs];
                    }
                }
            }
        };
        if n * k >= 1 << 18 {
            data.par_chunks_mut(k * MR)
                .enumerate()
                .for_each(|(pi, panel)| fill(pi, panel));
        } else {
            data.chunks_mut(k * MR)
                .enumerate()
                .for_each(|(pi, panel)| fill(pi, panel));
        }
        PackedWeights { n, k, data }
    }

    /// Builds the (n x k) matrix column by column: `fill(p, col)` writes the n values of column
    /// p (e.g. one token of V, giving V^T).
    pub fn from_columns(
        n: usize,
        k: usize,
        mut fill: impl FnMut(usize, &mut [f32]),
    ) -> PackedWeights {
        let panels = n.div_ceil(MR);
        let mut data = vec![0f32; panels * k * MR];
        if data.is_empty() {
            return PackedWeights { n, k, data };
        }
        let mut col = vec![0f32; panels * MR];
        for p in 0..k {
            fill(p, &mut col[..n]);
            for pi in 0..panels {
                let dst = pi * k * MR + p * MR;
                data[dst..dst + MR].copy_from_slice(&col[pi * MR..(pi + 1) * MR]);
            }
        }
        PackedWeights { n, k, data }
    }

    /// Back to (n x k) row-major.
    pub fn unpack(&self) -> Vec<f32> {
        let mut w = vec![0f32; self.n * self.k];
        for (j, row) in w.chunks_exact_mut(self.k.max(1)).enumerate().take(self.n) {
            let panel = &self.data[(j / MR) * self.k * MR..];
            for (p, v) in row.iter_mut().enumerate() {
                *v = panel[p * MR + j % MR];
            }
        }
        w
    }
}

/// A raw pointer that may cross threads: tasks write disjoint column ranges of `c`.
#[derive(Clone, Copy)]
struct SharedMut(*mut f32);
// SAFETY: only used below, where every task writes a disjoint set of elements.
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}

impl SharedMut {
    /// A method rather than field access, so closures capture the whole (Sync) wrapper.
    fn get(&self) -> *mut f32 {
        self.0
    }
}

/// Input rows per panel of a [`PackedInput`].
pub(crate) const INPUT_PANEL_ROWS: usize = NR;

/// An (m x k) input matrix in panel layout `[ceil(m/12)][k][12]`, zero-padded: element (i, p)
/// at `(i / 12) * k * 12 + p * 12 + i % 12`. Inputs used many times (attention keys) are packed
/// once; [`gemm`] packs its input on the fly.
#[derive(Debug, Clone)]
pub(crate) struct PackedInput {
    m: usize,
    k: usize,
    data: Vec<f32>,
}

/// Writes the panel layout of the (m x k) matrix with element (i, p) at `a[offset + i*rs + p*cs]`.
#[allow(clippy::too_many_arguments)]
fn fill_input(
    dst: &mut [f32],
    a: &[f32],
    m: usize,
    k: usize,
    rs: usize,
    cs: usize,
    offset: usize,
    parallel: bool,
) {
    if m > 0 && k > 0 {
        let last = offset + (m - 1) * rs + (k - 1) * cs;
        assert!(
            last < a.len(),
            "packed input: index {last} outside {}",
            a.len()
        );
    }
    let fill = |ri: usize, panel: &mut [f32]| {
        let rows = NR.min(m - ri * NR);
        let base = offset + ri * NR * rs;
        for (p, d) in panel.chunks_exact_mut(NR).enumerate() {
            for (r, v) in d.iter_mut().enumerate() {
                *v = if r < rows {
                    a[base + r * rs + p * cs]
                } else {
                    0.0
                };
            }
        }
    };
    if k == 0 {
        return;
    }
    if parallel {
        dst.par_chunks_mut(k * NR)
            .enumerate()
            .for_each(|(ri, panel)| fill(ri, panel));
    } else {
        dst.chunks_mut(k * NR)
            .enumerate()
            .for_each(|(ri, panel)| fill(ri, panel));
    }
}

impl PackedInput {
    /// Builds the (m x k) input row by row: `fill(i, row)` writes the k values of row i.
    pub(crate) fn from_rows(
        m: usize,
        k: usize,
        mut fill: impl FnMut(usize, &mut [f32]),
    ) -> PackedInput {
        let mut data = vec![0f32; Self::layout_len(m, k)];
        let mut row = vec![0f32; k];
        for i in 0..m {
            fill(i, &mut row);
            let base = (i / NR) * k * NR + i % NR;
            for (p, &v) in row.iter().enumerate() {
                data[base + p * NR] = v;
            }
        }
        PackedInput { m, k, data }
    }

    /// Values a panel layout of (m x k) holds.
    pub(crate) fn layout_len(m: usize, k: usize) -> usize {
        m.div_ceil(NR) * k * NR
    }

    /// Packs the (m x k) matrix with element (i, p) at `a[offset + i*rs + p*cs]`.
    pub(crate) fn pack_strided(
        a: &[f32],
        m: usize,
        k: usize,
        rs: usize,
        cs: usize,
        offset: usize,
    ) -> PackedInput {
        let mut data = vec![0f32; Self::layout_len(m, k)];
        fill_input(&mut data, a, m, k, rs, cs, offset, m * k >= 1 << 18);
        PackedInput { m, k, data }
    }
}

/// c (m x n) = [c +] a (m x k) W^T. Returns false (c untouched) where [`available`] is false.
pub(crate) fn gemm(
    w: &PackedWeights,
    a: &[f32],
    m: usize,
    c: &mut [f32],
    accumulate: bool,
) -> bool {
    let (n, k) = (w.n, w.k);
    assert!(
        a.len() >= m * k && c.len() >= m * n,
        "packed gemm: slices shorter than their shapes"
    );
    if !available() {
        return false;
    }
    if m == 0 || n == 0 {
        return true;
    }
    if k == 0 {
        if !accumulate {
            c[..m * n].fill(0.0);
        }
        return true;
    }
    // The input panels go to a buffer reused across calls (fresh pages for a 36 MB panel set
    // would be zeroed by the kernel on every call).
    let parallel = m * n * k >= 1 << 21;
    with_scratch(PackedInput::layout_len(m, k), |ap| {
        fill_input(ap, a, m, k, k, 1, 0, parallel);
        run_tasks(w, ap, m, c, accumulate, parallel);
    });
    true
}

/// c (a.m x w.n) = [c +] a W^T for an input packed beforehand, on the calling thread only
/// (for callers that split their work across threads, like attention over heads).
pub(crate) fn gemm_packed_serial(
    w: &PackedWeights,
    a: &PackedInput,
    c: &mut [f32],
    accumulate: bool,
) -> bool {
    gemm_layout_serial(w, a.m, a.k, &a.data, c, accumulate)
}

/// [`gemm_packed_serial`] for an (m x k) input given directly in the panel layout.
pub(crate) fn gemm_layout_serial(
    w: &PackedWeights,
    m: usize,
    k: usize,
    layout: &[f32],
    c: &mut [f32],
    accumulate: bool,
) -> bool {
    assert_eq!(k, w.k, "packed gemm: input and weight disagree on k");
    assert!(
        layout.len() >= PackedInput::layout_len(m, k),
        "packed gemm: input layout too short"
    );
    assert!(
        c.len() >= m * w.n,
        "packed gemm: output shorter than its shape"
    );
    if !available() {
        return false;
    }
    if m == 0 || w.n == 0 {
        return true;
    }
    if k == 0 {
        if !accumulate {
            c[..m * w.n].fill(0.0);
        }
        return true;
    }
    run_tasks(w, layout, m, c, accumulate, false);
    true
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Runs `f` on a thread-local buffer of `len` values (contents unspecified; `f` overwrites it).
fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    SCRATCH.with(|cell| match cell.try_borrow_mut() {
        Ok(mut buf) => {
            if buf.len() < len {
                buf.resize(len, 0.0);
            }
            f(&mut buf[..len])
        }
        // Re-entered on this thread: use a fresh buffer.
        Err(_) => f(&mut vec![0f32; len]),
    })
}

/// The blocked loops over (row block, weight panel block) tasks for packed inputs `ap`.
fn run_tasks(
    w: &PackedWeights,
    ap: &[f32],
    m: usize,
    c: &mut [f32],
    accumulate: bool,
    parallel: bool,
) {
    let (n, k) = (w.n, w.k);
    let row_panels = m.div_ceil(NR);
    let panels = n.div_ceil(MR);
    // Tasks cover (row block, column block) pairs, row-block-major so that neighbouring tasks,
    // which rayon tends to give the same thread, share their input rows.
    let tasks: Vec<(usize, usize)> = (0..row_panels)
        .step_by(ROW_PANELS_PER_TASK)
        .flat_map(|r| (0..panels).step_by(PANELS_PER_TASK).map(move |p| (r, p)))
        .collect();
    let cp = SharedMut(c.as_mut_ptr());
    let run = |&(r0, first): &(usize, usize)| {
        let last = (first + PANELS_PER_TASK).min(panels);
        let r1 = (r0 + ROW_PANELS_PER_TASK).min(row_panels);
        for k0 in (0..k).step_by(KC) {
            let kc = KC.min(k - k0);
            let load_c = accumulate || k0 > 0;
            // The weight k-slice (kc x 32) stays in L1 while the input panels stream past it.
            for pi in first..last {
                let wpanel = &w.data[pi * k * MR + k0 * MR..];
                let cols = MR.min(n - pi * MR);
                for ri in r0..r1 {
                    let rows = NR.min(m - ri * NR);
                    let apanel = &ap[ri * k * NR + k0 * NR..];
                    // SAFETY: `available()` checked the CPU features. The kernel reads kc*32
                    // values of wpanel and kc*12 of apanel (inside the packed buffers) and
                    // touches c[(ri*12 + i)*n + pi*32 + j] for i < rows, j < cols: inside c, and
                    // only this task covers row panels r0..r1 x weight panels first..last.
                    unsafe {
                        kernel(
                            kc,
                            wpanel.as_ptr(),
                            apanel.as_ptr(),
                            cp.get().add(ri * NR * n + pi * MR),
                            n,
                            rows,
                            cols,
                            load_c,
                        )
                    };
                }
            }
        }
    };
    if parallel && tasks.len() > 1 {
        tasks.par_iter().for_each(run);
    } else {
        tasks.iter().for_each(run);
    }
}

/// c[i*ldc + j] (+)= sum_p w[p*32 + j] * a[p*12 + i] for i < rows, j < cols.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512bw,avx512dq")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel(
    kc: usize,
    w: *const f32,
    a: *const f32,
    c: *mut f32,
    ldc: usize,
    rows: usize,
    cols: usize,
    load_c: bool,
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); 2]; NR];
    for p in 0..kc {
        // Software prefetch a few k-steps ahead measured ~9% faster than the hardware prefetcher
        // alone (prefetches past the end of a buffer are harmless hints).
        _mm_prefetch::<_MM_HINT_T0>(w.wrapping_add((p + PREFETCH) * MR) as *const i8);
        _mm_prefetch::<_MM_HINT_T0>(a.wrapping_add((p + PREFETCH) * NR) as *const i8);
        let w0 = _mm512_loadu_ps(w.add(p * MR));
        let w1 = _mm512_loadu_ps(w.add(p * MR + 16));
        let ar = a.add(p * NR);
        for (i, row) in acc.iter_mut().enumerate() {
            let b = _mm512_set1_ps(*ar.add(i));
            row[0] = _mm512_fmadd_ps(w0, b, row[0]);
            row[1] = _mm512_fmadd_ps(w1, b, row[1]);
        }
    }
    let m0: __mmask16 = if cols >= 16 {
        0xffff
    } else {
        ((1u32 << cols) - 1) as __mmask16
    };
    let m1: __mmask16 = if cols >= 32 {
        0xffff
    } else if cols > 16 {
        ((1u32 << (cols - 16)) - 1) as __mmask16
    } else {
        0
    };
    for (i, row) in acc.iter().enumerate().take(rows) {
        let cr = c.add(i * ldc);
        let (mut v0, mut v1) = (row[0], row[1]);
        if load_c {
            v0 = _mm512_add_ps(v0, _mm512_maskz_loadu_ps(m0, cr));
            v1 = _mm512_add_ps(v1, _mm512_maskz_loadu_ps(m1, cr.add(16)));
        }
        _mm512_mask_storeu_ps(cr, m0, v0);
        _mm512_mask_storeu_ps(cr.add(16), m1, v1);
    }
}

#[cfg(not(target_arch = "x86_64"))]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel(
    _: usize,
    _: *const f32,
    _: *const f32,
    _: *mut f32,
    _: usize,
    _: usize,
    _: usize,
    _: bool,
) {
    unreachable!("packed GEMM is only dispatched where available() is true")
}

#[cfg(test)]
mod tests {
    use super::*;
    use integration_tests::stack::{skip_cpu, SkipRefused};

    #[test]
    fn packed_gemm_matches_a_naive_loop() -> Result<(), SkipRefused> {
        if !available() {
            // On CI a failure unless the runner says its CPU lacks them (`.ci/run` does, from
            // /proc/cpuinfo); the portable path these kernels replace is tested everywhere.
            return skip_cpu(
                "packed::packed_gemm_matches_a_naive_loop",
                "AVX-512 F/VL/BW/DQ",
            );
        }
        for (m, n, k) in [
            (67, 70, 300),
            (1, 1, 1),
            (13, 32, 16),
            (25, 100, 513),
            (4, 64, 0),
        ] {
            let a: Vec<f32> = (0..m * k)
                .map(|i| ((i * 31) % 17) as f32 / 8.0 - 1.0)
                .collect();
            let w: Vec<f32> = (0..n * k)
                .map(|i| ((i * 13) % 23) as f32 / 11.0 - 1.0)
                .collect();
            let pw = PackedWeights::pack(&w, n, k);
            assert_eq!(pw.unpack(), w);
            let fc = PackedWeights::from_columns(n, k, |p, col| {
                for (j, v) in col.iter_mut().enumerate() {
                    *v = w[j * k + p];
                }
            });
            assert_eq!(fc.unpack(), w);
            let fr =
                PackedInput::from_rows(n, k, |j, row| row.copy_from_slice(&w[j * k..(j + 1) * k]));
            assert_eq!(fr.data, PackedInput::pack_strided(&w, n, k, k, 1, 0).data);
            // Packing the transpose through strides gives the transposed values.
            let tu = PackedWeights::pack_strided(&w, k, n, 1, k, 0).unpack();
            assert!((0..n * k).all(|i| tu[(i % k) * n + i / k] == w[i]));
            for accumulate in [false, true] {
                let mut c = vec![0.5f32; m * n];
                assert!(gemm(&pw, &a, m, &mut c, accumulate));
                let mut c2 = vec![0.5f32; m * n];
                let pa = PackedInput::pack_strided(&a, m, k, k, 1, 0);
                assert!(gemm_packed_serial(&pw, &pa, &mut c2, accumulate));
                assert_eq!(c, c2);
                for i in 0..m {
                    for j in 0..n {
                        let base = if accumulate { 0.5 } else { 0.0 };
                        let want: f64 = base
                            + (0..k)
                                .map(|p| a[i * k + p] as f64 * w[j * k + p] as f64)
                                .sum::<f64>();
                        assert!(
                            (c[i * n + j] as f64 - want).abs() < 1e-3,
                            "({m},{n},{k}) [{i},{j}] {} vs {want}",
                            c[i * n + j]
                        );
                    }
                }
            }
        }
        Ok(())
    }
}
