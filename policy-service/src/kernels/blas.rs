//! OpenBLAS `cblas_sgemm`, linked only with the cargo feature `openblas`.

#[cfg(feature = "openblas")]
mod ffi {
    pub const ROW_MAJOR: i32 = 101;
    pub const NO_TRANS: i32 = 111;
    pub const TRANS: i32 = 112;
    #[link(name = "openblas")]
    extern "C" {
        #[allow(clippy::too_many_arguments)]
        pub fn cblas_sgemm(
            order: i32,
            trans_a: i32,
            trans_b: i32,
            m: i32,
            n: i32,
            k: i32,
            alpha: f32,
            a: *const f32,
            lda: i32,
            b: *const f32,
            ldb: i32,
            beta: f32,
            c: *mut f32,
            ldc: i32,
        );
    }
}

/// OpenBLAS `cblas_sgemm`; false if a dimension does not fit its 32-bit integers.
#[cfg(feature = "openblas")]
pub fn sgemm_nt(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    w: &[f32],
    c: &mut [f32],
    accumulate: bool,
) -> bool {
    let (Ok(mi), Ok(ni), Ok(ki)) = (i32::try_from(m), i32::try_from(n), i32::try_from(k.max(1)))
    else {
        return false;
    };
    // SAFETY: the caller checked a.len() >= m*k, w.len() >= n*k, c.len() >= m*n, matching
    // the row-major shapes and leading dimensions passed; OpenBLAS writes only c.
    unsafe {
        ffi::cblas_sgemm(
            ffi::ROW_MAJOR,
            ffi::NO_TRANS,
            ffi::TRANS,
            mi,
            ni,
            k as i32,
            1.0,
            a.as_ptr(),
            ki,
            w.as_ptr(),
            ki,
            if accumulate { 1.0 } else { 0.0 },
            c.as_mut_ptr(),
            ni,
        );
    }
    true
}

/// Not built: the caller uses the `gemm` crate.
#[cfg(not(feature = "openblas"))]
pub fn sgemm_nt(
    _: usize,
    _: usize,
    _: usize,
    _: &[f32],
    _: &[f32],
    _: &mut [f32],
    _: bool,
) -> bool {
    false
}
