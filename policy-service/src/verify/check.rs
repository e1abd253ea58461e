//! One tensor compared against its golden reference, and a table of such checks.

/// The result of comparing one tensor against its golden reference.
#[derive(Debug, Clone)]
pub struct Check {
    /// Tensor name in the golden file (e.g. `outputs.out`, `trace.block2`).
    pub name: String,
    /// max |ours - golden|.
    pub max_abs: f32,
    /// max |ours - golden| / max(|golden|, tiny).
    pub max_rel: f32,
    /// Absolute tolerance for this tensor.
    pub atol: f32,
    /// Relative tolerance for this tensor.
    pub rtol: f32,
    /// Whether every element satisfies |ours - golden| <= atol + rtol * |golden|
    /// (and, for [`Check::compare_mean`], mean |ours - golden| <= `mean_atol`).
    pub passed: bool,
    /// mean |ours - golden|.
    pub mean_abs: f32,
    /// Bound on `mean_abs`, for outputs whose reference allows per-element rounding
    /// differences (image preprocessing); `None` for element-wise checks.
    pub mean_atol: Option<f32>,
}

impl Check {
    /// Compares two equally long slices element-wise (numpy `allclose` rule).
    pub fn compare(
        name: impl Into<String>,
        ours: &[f32],
        golden: &[f32],
        atol: f32,
        rtol: f32,
    ) -> Check {
        let mut max_abs = 0f32;
        let mut max_rel = 0f32;
        let mut passed = ours.len() == golden.len();
        for (&a, &g) in ours.iter().zip(golden) {
            let d = (a - g).abs();
            if d.is_nan() || d > atol + rtol * g.abs() {
                passed = false;
            }
            if d.is_nan() {
                max_abs = f32::NAN;
                max_rel = f32::NAN;
                continue;
            }
            max_abs = max_abs.max(d);
            max_rel = max_rel.max(d / g.abs().max(1e-6));
        }
        let mean_abs = if ours.is_empty() {
            0.0
        } else {
            (ours
                .iter()
                .zip(golden)
                .map(|(&a, &g)| f64::from((a - g).abs()))
                .sum::<f64>()
                / ours.len() as f64) as f32
        };
        Check {
            name: name.into(),
            max_abs,
            max_rel,
            atol,
            rtol,
            passed,
            mean_abs,
            mean_atol: None,
        }
    }

    /// Passes when mean |ours - golden| <= `mean_atol` and max |ours - golden| <= `max_atol`
    /// (`f32::INFINITY` for no element-wise bound).
    pub fn compare_mean(
        name: impl Into<String>,
        ours: &[f32],
        golden: &[f32],
        mean_atol: f32,
        max_atol: f32,
    ) -> Check {
        let mut c = Check::compare(name, ours, golden, max_atol, 0.0);
        c.passed = c.passed && c.mean_abs <= mean_atol;
        c.mean_atol = Some(mean_atol);
        c
    }
}

impl Check {
    /// A check that failed without numbers (missing tensor, wrong shape).
    pub fn failed(name: impl Into<String>, why: &str) -> Check {
        Check {
            name: format!("{} ({why})", name.into()),
            max_abs: f32::NAN,
            max_rel: f32::NAN,
            atol: 0.0,
            rtol: 0.0,
            passed: false,
            mean_abs: f32::NAN,
            mean_atol: None,
        }
    }
}

/// Compares two tensors of equal shape (any float dtype) with the `allclose` rule.
pub fn compare_tensors(
    name: &str,
    ours: &candle_core::Tensor,
    golden: &candle_core::Tensor,
    atol: f32,
    rtol: f32,
) -> Result<Check, candle_core::Error> {
    if ours.dims() != golden.dims() {
        return Ok(Check::failed(
            name,
            &format!("shape {:?}, golden {:?}", ours.dims(), golden.dims()),
        ));
    }
    let flat = |t: &candle_core::Tensor| {
        t.to_dtype(candle_core::DType::F32)?
            .flatten_all()?
            .to_vec1::<f32>()
    };
    Ok(Check::compare(
        name,
        &flat(ours)?,
        &flat(golden)?,
        atol,
        rtol,
    ))
}

/// A table of the checks, one row each.
pub fn format_checks(checks: &[Check]) -> String {
    use std::fmt::Write as _;
    let w = checks
        .iter()
        .map(|c| c.name.len())
        .max()
        .unwrap_or(4)
        .max(6);
    let mut s = format!(
        "{:<w$}  {:>11}  {:>11}  {:>19}  result\n",
        "tensor", "max abs", "max rel", "tolerance"
    );
    for c in checks {
        let tol = match c.mean_atol {
            Some(m) => format!("mean<={m:.0e} max<={:.0e}", c.atol),
            None => format!("atol={:.0e} rtol={:.0e}", c.atol, c.rtol),
        };
        let _ = writeln!(
            s,
            "{:<w$}  {:>11.3e}  {:>11.3e}  {:>19}  {}",
            c.name,
            c.max_abs,
            c.max_rel,
            tol,
            if c.passed { "ok" } else { "FAIL" }
        );
    }
    s
}
