//! The diffusion schedule: `squaredcos_cap_v2` betas, DDPM forward noising (training), and the
//! DPM-Solver++ sampler RDT uses at inference (diffusers 0.27.2 `DPMSolverMultistepScheduler`:
//! order 2, midpoint, lower-order final, final sigma zero, linspace timesteps, `sample`
//! prediction, so the network output is the x0 prediction).
//!
//! Scalars are computed in f32 in the same order diffusers computes them, so results agree with
//! the official code to float rounding rather than to a re-derivation's precision.

use candle_core::{DType, Tensor};

/// A schedule request that cannot be satisfied.
#[derive(Debug, thiserror::Error)]
pub enum SchedulerError {
    #[error("number of inference steps must be in 1..={max}, got {got}")]
    Steps { got: usize, max: usize },
    #[error("number of training steps must be positive")]
    NoTrainSteps,
    #[error("sampler already took all {0} steps")]
    Exhausted(usize),
    #[error("timestep {t} out of range 0..{max}")]
    Timestep { t: usize, max: usize },
    #[error("add_noise: {0}")]
    Shape(String),
    #[error("tensor op: {0}")]
    Candle(#[from] candle_core::Error),
}

type Result<T> = std::result::Result<T, SchedulerError>;

/// The `squaredcos_cap_v2` noise schedule over the training timesteps.
#[derive(Debug, Clone)]
pub struct NoiseSchedule {
    betas: Vec<f32>,
    alphas_cumprod: Vec<f32>,
}

impl NoiseSchedule {
    /// `betas[i] = min(1 - abar((i+1)/T) / abar(i/T), 0.999)` with
    /// `abar(t) = cos((t + 0.008) / 1.008 * pi / 2)^2` in f64, stored as f32; `alphas_cumprod` is
    /// the cumulative product of `1 - beta` (torch's CPU cumprod accumulates in f64 and stores f32).
    pub fn squaredcos_cap_v2(num_train_timesteps: usize) -> Result<NoiseSchedule> {
        if num_train_timesteps == 0 {
            return Err(SchedulerError::NoTrainSteps);
        }
        let abar = |t: f64| {
            let c = ((t + 0.008) / 1.008 * std::f64::consts::PI / 2.0).cos();
            c * c
        };
        let n = num_train_timesteps as f64;
        let betas: Vec<f32> = (0..num_train_timesteps)
            .map(|i| {
                let t1 = i as f64 / n;
                let t2 = (i + 1) as f64 / n;
                (1.0 - abar(t2) / abar(t1)).min(0.999) as f32
            })
            .collect();
        let mut acc = 1f64;
        let alphas_cumprod = betas
            .iter()
            .map(|&b| {
                acc *= (1.0f32 - b) as f64;
                acc as f32
            })
            .collect();
        Ok(NoiseSchedule {
            betas,
            alphas_cumprod,
        })
    }

    /// Training steps.
    pub fn num_train_timesteps(&self) -> usize {
        self.betas.len()
    }

    /// The f32 betas.
    pub fn betas(&self) -> &[f32] {
        &self.betas
    }

    /// The f32 cumulative products of the alphas.
    pub fn alphas_cumprod(&self) -> &[f32] {
        &self.alphas_cumprod
    }

    /// DDPM forward noising `sqrt(abar_t) x0 + sqrt(1 - abar_t) eps`, with one timestep per batch
    /// item (the first dimension of `x0` and `noise`).
    pub fn add_noise(&self, x0: &Tensor, noise: &Tensor, timesteps: &[usize]) -> Result<Tensor> {
        if x0.dims() != noise.dims() {
            return Err(SchedulerError::Shape(format!(
                "sample {:?} and noise {:?} differ",
                x0.dims(),
                noise.dims()
            )));
        }
        let b = *x0
            .dims()
            .first()
            .ok_or_else(|| SchedulerError::Shape("scalar sample".into()))?;
        if timesteps.len() != b {
            return Err(SchedulerError::Shape(format!(
                "{} timesteps for batch {b}",
                timesteps.len()
            )));
        }
        let max = self.alphas_cumprod.len();
        let mut sa = Vec::with_capacity(b);
        let mut so = Vec::with_capacity(b);
        for &t in timesteps {
            let ac = *self
                .alphas_cumprod
                .get(t)
                .ok_or(SchedulerError::Timestep { t, max })?;
            sa.push(ac.sqrt());
            so.push((1.0 - ac).sqrt());
        }
        let mut shape = vec![1usize; x0.rank()];
        shape[0] = b;
        let sa = Tensor::from_vec(sa, shape.as_slice(), x0.device())?.to_dtype(x0.dtype())?;
        let so = Tensor::from_vec(so, shape.as_slice(), x0.device())?.to_dtype(x0.dtype())?;
        Ok((x0.broadcast_mul(&sa)? + noise.broadcast_mul(&so)?)?)
    }
}

/// How one sampler step combines the current sample `x`, the current x0 prediction `m0` and
/// the previous one `m1`, in diffusers' f32 arithmetic:
/// first order `a*x - c1*m0`; second order `(a*x - c1*m0) - half_c1 * (inv_r0 * (m0 - m1))`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepCoefficients {
    pub a: f32,
    pub c1: f32,
    /// `Some((0.5 * c1, 1 / r0))` for a second-order step.
    pub second: Option<(f32, f32)>,
    /// The last step to sigma = 0 returns the x0 prediction exactly.
    pub to_zero: bool,
}

impl StepCoefficients {
    /// The step as `x' = A x + B m0 + C m1` (for inspection and tests).
    pub fn abc(&self) -> (f64, f64, f64) {
        if self.to_zero {
            return (0.0, 1.0, 0.0);
        }
        let (a, c1) = (self.a as f64, self.c1 as f64);
        match self.second {
            None => (a, -c1, 0.0),
            Some((h, r)) => (a, -c1 - h as f64 * r as f64, h as f64 * r as f64),
        }
    }
}

/// The DPM-Solver++ (2M) schedule for a given number of inference steps.
#[derive(Debug, Clone)]
pub struct DpmSolver {
    timesteps: Vec<usize>,
    sigmas: Vec<f32>,
    coefficients: Vec<StepCoefficients>,
}

/// `_sigma_to_alpha_sigma_t`: alpha = 1 / sqrt(sigma^2 + 1), sigma_t = sigma * alpha.
fn alpha_sigma(sigma: f32) -> (f32, f32) {
    let alpha = 1.0 / (sigma * sigma + 1.0).sqrt();
    (alpha, sigma * alpha)
}

fn lambda(sigma: f32) -> f32 {
    let (a, s) = alpha_sigma(sigma);
    a.ln() - s.ln()
}

impl DpmSolver {
    /// diffusers' `set_timesteps(n)` with `timestep_spacing = "linspace"`,
    /// `final_sigmas_type = "zero"`, `lambda_min_clipped = -inf`.
    pub fn new(schedule: &NoiseSchedule, num_inference_steps: usize) -> Result<DpmSolver> {
        let train = schedule.num_train_timesteps();
        if num_inference_steps == 0 || num_inference_steps > train {
            return Err(SchedulerError::Steps {
                got: num_inference_steps,
                max: train,
            });
        }
        // np.linspace(0, T - 1, n + 1).round()[::-1][:-1]; numpy rounds half to even.
        let last = (train - 1) as f64;
        let step = last / num_inference_steps as f64;
        let mut timesteps: Vec<usize> = (0..=num_inference_steps)
            .map(|i| {
                let v = if i == num_inference_steps {
                    last
                } else {
                    i as f64 * step
                };
                v.round_ties_even() as usize
            })
            .collect();
        timesteps.reverse();
        timesteps.pop();
        // sigma(t) = ((1 - abar) / abar) ** 0.5 in f32; interpolating at integer t is exact.
        let mut sigmas: Vec<f32> = timesteps
            .iter()
            .map(|&t| {
                let ac = schedule.alphas_cumprod[t];
                ((1.0 - ac) / ac).sqrt()
            })
            .collect();
        sigmas.push(0.0);
        let n = num_inference_steps;
        let coefficients = (0..n)
            .map(|i| {
                let s_next = sigmas[i + 1];
                // lower_order_final: the last step (< 15 steps, or final sigma zero) is first order.
                let lower_final = i == n - 1;
                let first_order = i == 0 || lower_final;
                if s_next == 0.0 {
                    // alpha_t = 1, sigma_t = 0, lambda_t = +inf, exp(-h) = 0: x' = m0.
                    return StepCoefficients {
                        a: 0.0,
                        c1: -1.0,
                        second: None,
                        to_zero: true,
                    };
                }
                let (alpha_t, sigma_t) = alpha_sigma(s_next);
                let (_, sigma_s0) = alpha_sigma(sigmas[i]);
                let h = lambda(s_next) - lambda(sigmas[i]);
                let a = sigma_t / sigma_s0;
                let c1 = alpha_t * ((-h).exp() - 1.0);
                let second = if first_order {
                    None
                } else {
                    let h0 = lambda(sigmas[i]) - lambda(sigmas[i - 1]);
                    let r0 = h0 / h;
                    Some((0.5 * c1, 1.0 / r0))
                };
                StepCoefficients {
                    a,
                    c1,
                    second,
                    to_zero: false,
                }
            })
            .collect();
        Ok(DpmSolver {
            timesteps,
            sigmas,
            coefficients,
        })
    }

    /// The integer timesteps, e.g. [999, 799, 599, 400, 200] for 5 steps.
    pub fn timesteps(&self) -> &[usize] {
        &self.timesteps
    }

    /// The f32 sigmas, one per step plus the final 0.
    pub fn sigmas(&self) -> &[f32] {
        &self.sigmas
    }

    /// The update rule of each step.
    pub fn coefficients(&self) -> &[StepCoefficients] {
        &self.coefficients
    }

    /// A fresh sampler state (what `set_timesteps` resets in diffusers).
    pub fn start(&self) -> DpmSampler<'_> {
        DpmSampler {
            solver: self,
            step: 0,
            prev_output: None,
        }
    }
}

/// The multistep state through one sampling run.
#[derive(Debug)]
pub struct DpmSampler<'a> {
    solver: &'a DpmSolver,
    step: usize,
    prev_output: Option<Tensor>,
}

impl DpmSampler<'_> {
    /// Index of the next step.
    pub fn step_index(&self) -> usize {
        self.step
    }

    /// The timestep the next model call must use, `None` when done.
    pub fn timestep(&self) -> Option<usize> {
        self.solver.timesteps.get(self.step).copied()
    }

    /// `scheduler.step(model_output, t, sample).prev_sample`: computes in f32 and returns the
    /// model output's dtype.
    pub fn step(&mut self, model_output: &Tensor, sample: &Tensor) -> Result<Tensor> {
        let c = *self
            .solver
            .coefficients
            .get(self.step)
            .ok_or(SchedulerError::Exhausted(self.solver.timesteps.len()))?;
        let out_dtype = model_output.dtype();
        let m0 = model_output.to_dtype(DType::F32)?;
        let x = sample.to_dtype(DType::F32)?;
        let next = if c.to_zero {
            m0.clone()
        } else {
            let first = ((&x * c.a as f64)? - (&m0 * c.c1 as f64)?)?;
            match (c.second, &self.prev_output) {
                (Some((half_c1, inv_r0)), Some(m1)) => {
                    let d1 = ((&m0 - m1)? * inv_r0 as f64)?;
                    (first - (d1 * half_c1 as f64)?)?
                }
                _ => first,
            }
        };
        self.prev_output = Some(m0);
        self.step += 1;
        Ok(next.to_dtype(out_dtype)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn five_step_schedule_matches_rdt_md() {
        let s = NoiseSchedule::squaredcos_cap_v2(1000).unwrap();
        let d = DpmSolver::new(&s, 5).unwrap();
        assert_eq!(d.timesteps(), &[999, 799, 599, 400, 200]);
        let want_sigmas = [20291.17, 3.103730, 1.390751, 0.740281, 0.337461, 0.0];
        for (a, b) in d.sigmas().iter().zip(want_sigmas) {
            assert!((*a as f64 - b).abs() <= 1e-4 * b.max(1.0), "{a} vs {b}");
        }
        // rdt.md section 2 (computed in f64): x' = A x + B m_cur + C m_prev.
        let table = [
            (0.95181636, 0.30662166, 0.0),
            (0.85300634, 0.33691926, -0.014720463),
            (0.73283038, 0.52355668, -0.14764113),
            (0.53739713, 0.83674039, -0.32116116),
            (0.0, 1.0, 0.0),
        ];
        for (i, (c, want)) in d.coefficients().iter().zip(table).enumerate() {
            let got = c.abc();
            for (g, w) in [(got.0, want.0), (got.1, want.1), (got.2, want.2)] {
                assert!((g - w).abs() < 2e-5, "step {i}: {got:?} vs {want:?}");
            }
        }
        assert!(d.coefficients()[0].second.is_none() && d.coefficients()[4].to_zero);
        assert!(d.coefficients()[1..4].iter().all(|c| c.second.is_some()));
    }

    #[test]
    fn any_step_count_works_and_bad_counts_fail() {
        let s = NoiseSchedule::squaredcos_cap_v2(1000).unwrap();
        for n in [1, 2, 3, 10, 25, 100, 1000] {
            let d = DpmSolver::new(&s, n).unwrap();
            assert_eq!(d.timesteps().len(), n);
            assert_eq!(d.timesteps()[0], 999);
            // Like diffusers, rounding the linspace can repeat a timestep when n is near 1000.
            assert!(d.timesteps().windows(2).all(|w| w[0] >= w[1]));
            if n <= 500 {
                assert!(d.timesteps().windows(2).all(|w| w[0] > w[1]));
            }
            assert!(d.coefficients().last().unwrap().to_zero);
        }
        // linspace(0, 999, 11) = 0, 99.9, 199.8, ... rounded.
        let d = DpmSolver::new(&s, 10).unwrap();
        assert_eq!(
            d.timesteps(),
            &[999, 899, 799, 699, 599, 500, 400, 300, 200, 100]
        );
        assert!(matches!(
            DpmSolver::new(&s, 0),
            Err(SchedulerError::Steps { .. })
        ));
        assert!(matches!(
            DpmSolver::new(&s, 1001),
            Err(SchedulerError::Steps { .. })
        ));
    }

    #[test]
    fn last_step_returns_the_x0_prediction_and_sampler_ends() {
        let s = NoiseSchedule::squaredcos_cap_v2(1000).unwrap();
        let d = DpmSolver::new(&s, 2).unwrap();
        let dev = candle_core::Device::Cpu;
        let x = Tensor::new(&[1f32, 2.], &dev).unwrap();
        let m = Tensor::new(&[0.5f32, -0.5], &dev).unwrap();
        let mut st = d.start();
        st.step(&m, &x).unwrap();
        let out = st.step(&m, &x).unwrap();
        assert_eq!(out.to_vec1::<f32>().unwrap(), vec![0.5, -0.5]);
        assert!(matches!(st.step(&m, &x), Err(SchedulerError::Exhausted(2))));
    }

    #[test]
    fn add_noise_mixes_by_alpha_bar() {
        let s = NoiseSchedule::squaredcos_cap_v2(1000).unwrap();
        let dev = candle_core::Device::Cpu;
        let x0 = Tensor::ones((2, 3), DType::F32, &dev).unwrap();
        let eps = Tensor::zeros((2, 3), DType::F32, &dev).unwrap();
        let y = s
            .add_noise(&x0, &eps, &[0, 999])
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        assert!((y[0][0] - s.alphas_cumprod()[0].sqrt()).abs() < 1e-7);
        assert!(y[1][0] < 0.01 && y[1][0] >= 0.0);
        assert!(s.add_noise(&x0, &eps, &[0]).is_err());
        assert!(s.add_noise(&x0, &eps, &[0, 1000]).is_err());
    }
}
