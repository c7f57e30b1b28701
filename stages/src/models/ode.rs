//! Linearly implicit, adaptive integrators for stiff ODEs y' = f(t, y), both Rosenbrock
//! W-methods: they solve with I - h gamma J for a Jacobian J that may be inexact, so J
//! (by finite differences) is reused over steps and refreshed only when two steps in a
//! row fail or it has aged.
//! - `Method::Ode23s`: the second-order, L-stable formula of Shampine & Reichelt (SIAM
//!   J. Sci. Comput. 18, 1997; MATLAB's ode23s), with a third-order error estimate; four
//!   evaluations of f a step (one for df/dt). It keeps its order with an inexact J, but
//!   its estimate does not: with an aged J the estimate grows and the steps shrink.
//! - `Method::Ros34pw2`: the third-order, L-stable, stiffly accurate W-method ROS34PW2
//!   of Rang & Angermann (BIT 45, 2005) with its embedded second-order solution; both
//!   keep their order for any J, so the error estimate stays honest with an aged one.
//!   Five evaluations a step (one for df/dt, one at the new state).
//!
//! Deterministic: no threads, no clocks. A non-finite value of f, or a step size
//! collapsing, is an error naming the time.

use crate::math;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum OdeError {
    #[error("the right-hand side is not finite at t = {t_s:.6} s ({detail})")]
    NotFinite { t_s: f64, detail: String },
    #[error("the step size fell below {h_min_s:e} s at t = {t_s:.6} s: the solution diverges or is too stiff{}", last_trial.as_ref().map_or(String::new(), |m| format!("; the last trial step failed: {m}")))]
    StepTooSmall {
        t_s: f64,
        h_min_s: f64,
        /// Why the last rejected trial could not be evaluated (a stage state the model
        /// refused), where that is what shrank the steps.
        last_trial: Option<String>,
    },
    #[error("more than {0} steps")]
    TooManySteps(usize),
    #[error("the model failed at t = {t_s:.6} s: {message}")]
    Model { t_s: f64, message: String },
}

pub trait System {
    fn dim(&self) -> usize;
    /// dy = f(t, y); an Err is reported with the time.
    fn rhs(&mut self, t: f64, y: &[f64], dy: &mut [f64]) -> Result<(), String>;
    /// Called with every accepted step's new state: a model whose state must keep
    /// constraints may move it back onto them, and says whether it did (the integrator
    /// then evaluates f there afresh). The default leaves the state alone.
    fn project(&mut self, _t: f64, _y: &mut [f64]) -> Result<bool, String> {
        Ok(false)
    }
    /// Whether the system is second order in the integrator's sense: its state is
    /// positions then their rates, and dy[..n/2] = y[n/2..] exactly. The integrator
    /// then factors I - h d J through its n/2 x n/2 Schur complement (8 times fewer
    /// operations), since that half of J is [0 I].
    fn second_order(&self) -> bool {
        false
    }
}

/// The formula of a step (see the module's documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    Ode23s,
    Ros34pw2,
}

impl Method {
    /// The formula's diagonal coefficient: each step factors I - h diagonal J.
    fn diagonal(self) -> f64 {
        match self {
            Method::Ode23s => 1.0 / (2.0 + 2f64.sqrt()),
            Method::Ros34pw2 => ROS34PW2_GAMMA,
        }
    }
}

/// ROS34PW2's gamma, 0.4358665215...: the middle root of 6 g^3 - 18 g^2 + 9 g - 1.
const ROS34PW2_GAMMA: f64 = 0.435_866_521_508_459;

#[derive(Debug, Clone)]
pub struct Options {
    pub method: Method,
    pub rtol: f64,
    /// Absolute tolerance per component.
    pub atol: Vec<f64>,
    pub h_initial_s: f64,
    pub h_max_s: f64,
    pub h_min_s: f64,
    /// Accepted steps a Jacobian is kept for.
    pub jacobian_max_age: usize,
    pub max_steps: usize,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Stats {
    pub steps: usize,
    pub rejected: usize,
    pub rhs_evaluations: usize,
    pub jacobians: usize,
    /// Accepted steps whose state the model moved back onto its constraints.
    pub projections: usize,
}

struct Counted<'a, S: System> {
    sys: &'a mut S,
    evals: usize,
}

impl<S: System> Counted<'_, S> {
    fn f(&mut self, t: f64, y: &[f64]) -> Result<Vec<f64>, OdeError> {
        let mut dy = vec![0.0; y.len()];
        self.f_into(t, y, &mut dy)?;
        Ok(dy)
    }

    /// `f` into a buffer of the state's length: what every step's stages call.
    fn f_into(&mut self, t: f64, y: &[f64], dy: &mut [f64]) -> Result<(), OdeError> {
        self.evals += 1;
        self.sys.rhs(t, y, dy).map_err(|message| OdeError::Model { t_s: t, message })?;
        if let Some(i) = dy.iter().position(|v| !v.is_finite()) {
            return Err(OdeError::NotFinite {
                t_s: t,
                detail: format!("component {i} of the derivative is {}", dy[i]),
            });
        }
        Ok(())
    }
}

/// A dense square matrix, row-major, with an in-place LU (partial pivoting): the
/// integrator factors I - h d J every step, so no allocation there.
struct Dense {
    n: usize,
    a: Vec<f64>,
    pivot: Vec<usize>,
}

impl Dense {
    fn zeros(n: usize) -> Dense {
        Dense {
            n,
            a: vec![0.0; n * n],
            pivot: vec![0; n],
        }
    }

    /// Overwrites self with I - scale J and factors it; false when singular.
    fn factor_shifted(&mut self, j: &Dense, scale: f64) -> bool {
        let n = self.n;
        for (r, (row, j_row)) in self.a.chunks_exact_mut(n).zip(j.a.chunks_exact(n)).enumerate() {
            for (c, (w, jv)) in row.iter_mut().zip(j_row).enumerate() {
                *w = if r == c { 1.0 } else { 0.0 } - scale * jv;
            }
        }
        self.lu()
    }

    /// LU with partial pivoting of self, in place; false when singular. Rows are
    /// slices, so the elimination's inner loop has no bounds checks and vectorizes:
    /// each entry gets the same single update as an indexed loop gives it, so the
    /// same bits (an 18 x 18 factor, the 3D model's every step, took 28 000
    /// instructions indexed).
    fn lu(&mut self) -> bool {
        let n = self.n;
        for k in 0..n {
            // the last row of the largest magnitude, as `Iterator::max_by` picks it
            let mut p = k;
            for r in k + 1..n {
                if self.a[p * n + k].abs().total_cmp(&self.a[r * n + k].abs()) != std::cmp::Ordering::Greater {
                    p = r;
                }
            }
            self.pivot[k] = p;
            if self.a[p * n + k] == 0.0 || !self.a[p * n + k].is_finite() {
                return false;
            }
            let (above, below) = self.a.split_at_mut((k + 1) * n);
            let pivot_row = &mut above[k * n..];
            if p != k {
                pivot_row.swap_with_slice(&mut below[(p - k - 1) * n..(p - k) * n]);
            }
            let d = pivot_row[k];
            let pivot_tail = &pivot_row[k + 1..];
            for row in below.chunks_exact_mut(n) {
                let f = row[k] / d;
                row[k] = f;
                if f != 0.0 {
                    for (x, u) in row[k + 1..].iter_mut().zip(pivot_tail) {
                        *x -= f * u;
                    }
                }
            }
        }
        true
    }

    fn solve(&self, b: &mut [f64]) {
        let n = self.n;
        for k in 0..n {
            b.swap(k, self.pivot[k]);
        }
        for r in 0..n {
            let row = &self.a[r * n..r * n + r];
            let v = b[r] - row.iter().zip(&b[..r]).map(|(a, x)| a * x).sum::<f64>();
            b[r] = v;
        }
        for r in (0..n).rev() {
            let row = &self.a[r * n + r + 1..(r + 1) * n];
            let v = b[r] - row.iter().zip(&b[r + 1..]).map(|(a, x)| a * x).sum::<f64>();
            b[r] = v / self.a[r * n + r];
        }
    }
}

/// I - gamma J, factored: whole, or for a second-order system (`System::second_order`)
/// through its Schur complement. With J = [[0, I], [A, B]] (A = da/dq, B = da/dv), the
/// system (I - gamma J) [x; y] = [r1; r2] gives x = r1 + gamma y and
/// (I - gamma B - gamma^2 A) y = r2 + gamma A r1.
struct Shifted {
    /// Some(m) for a second-order system of m coordinates.
    second_order: Option<usize>,
    w: Dense,
    /// A, m x m, row-major (second order only).
    a: Vec<f64>,
    gamma: f64,
    scratch: Vec<f64>,
}

impl Shifted {
    fn new(n: usize, second_order: bool) -> Shifted {
        let m = n / 2;
        match second_order && n.is_multiple_of(2) {
            true => Shifted {
                second_order: Some(m),
                w: Dense::zeros(m),
                a: vec![0.0; m * m],
                gamma: 0.0,
                scratch: vec![0.0; m],
            },
            false => Shifted {
                second_order: None,
                w: Dense::zeros(n),
                a: Vec::new(),
                gamma: 0.0,
                scratch: Vec::new(),
            },
        }
    }

    /// Factors I - gamma J; false when singular.
    fn factor(&mut self, j: &Dense, gamma: f64) -> bool {
        self.gamma = gamma;
        let Some(m) = self.second_order else {
            return self.w.factor_shifted(j, gamma);
        };
        // J's lower rows are [A | B]
        let lower = j.a[m * j.n..].chunks_exact(j.n);
        for (r, ((a_row, w_row), j_row)) in self.a.chunks_exact_mut(m).zip(self.w.a.chunks_exact_mut(m)).zip(lower).enumerate() {
            let (j_a, j_b) = j_row.split_at(m);
            a_row.copy_from_slice(j_a);
            for (c, ((w, a), b)) in w_row.iter_mut().zip(j_a).zip(j_b).enumerate() {
                *w = if r == c { 1.0 } else { 0.0 } - gamma * b - gamma * gamma * a;
            }
        }
        self.w.lu()
    }

    fn solve(&mut self, rhs: &mut [f64]) {
        let Some(m) = self.second_order else {
            self.w.solve(rhs);
            return;
        };
        let (r1, r2) = rhs.split_at_mut(m);
        for (r, (t, b)) in self.scratch.iter_mut().zip(r2.iter()).enumerate() {
            let row = &self.a[r * m..(r + 1) * m];
            *t = b + self.gamma * row.iter().zip(r1.iter()).map(|(a, x)| a * x).sum::<f64>();
        }
        self.w.solve(&mut self.scratch);
        r2.copy_from_slice(&self.scratch);
        for (x, y) in r1.iter_mut().zip(&self.scratch) {
            *x += self.gamma * y;
        }
    }
}

fn jacobian<S: System>(c: &mut Counted<S>, t: f64, y: &[f64], f0: &[f64], atol: &[f64]) -> Result<Dense, OdeError> {
    let n = y.len();
    let mut j = Dense::zeros(n);
    let mut yp = y.to_vec();
    for k in 0..n {
        let delta = f64::EPSILON.sqrt() * y[k].abs().max(atol[k] * 1e3).max(1e-8);
        yp[k] = y[k] + delta;
        let fp = c.f(t, &yp)?;
        yp[k] = y[k];
        for i in 0..n {
            j.a[i * n + k] = (fp[i] - f0[i]) / delta;
        }
    }
    Ok(j)
}

/// df/dt by a forward difference, for the non-autonomous terms of the formula, into
/// `tcol` (`ft` holds f at the later time).
fn time_derivative<S: System>(c: &mut Counted<S>, t: f64, y: &[f64], f0: &[f64], tcol: &mut [f64], ft: &mut [f64]) -> Result<(), OdeError> {
    let dt = 1e-7 * t.abs().max(1e-2);
    c.f_into(t + dt, y, ft)?;
    for ((d, a), b) in tcol.iter_mut().zip(ft.iter()).zip(f0) {
        *d = (a - b) / dt;
    }
    Ok(())
}

/// The coefficients of ROS34PW2 (Rang & Angermann 2005, Table 4.1) in the form that
/// needs no product with J (Hairer & Wanner, IV.7, (7.25)): with u_i = sum_j gamma_ij k_j,
/// (I - h gamma J) u_i = h gamma f(t + alpha_i h, y + sum_j a_ij u_j)
///                       + gamma sum_j c_ij u_j + gamma gamma_i h^2 df/dt,
/// y1 = y + sum_j m_j u_j, and the embedded solution's difference sum_j e_j u_j;
/// a = alpha G^-1, c = -(G^-1) below its diagonal, m = b G^-1, e = (b - b_hat) G^-1.
struct Ros34pw2 {
    alpha: [f64; 4],
    gamma_sum: [f64; 4],
    a: [[f64; 4]; 4],
    c: [[f64; 4]; 4],
    m: [f64; 4],
    e: [f64; 4],
}

impl Ros34pw2 {
    // the tableau's index loops read as the formulas do
    #[allow(clippy::needless_range_loop)]
    fn new() -> Ros34pw2 {
        let g = ROS34PW2_GAMMA;
        let gam = [
            [g, 0.0, 0.0, 0.0],
            [-0.871_733_043_016_918, g, 0.0, 0.0],
            [-0.903_380_570_130_440_8, 0.054_180_672_388_095_33, g, 0.0],
            [0.242_123_807_060_953_5, -1.223_250_583_904_514_7, 0.545_260_255_335_102_1, g],
        ];
        let alpha = [
            [0.0; 4],
            [0.871_733_043_016_918, 0.0, 0.0, 0.0],
            [0.844_570_600_153_694_2, -0.112_990_642_364_841_9, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
        ];
        let b = [0.242_123_807_060_953_5, -1.223_250_583_904_514_7, 1.545_260_255_335_102, g];
        let b_hat = [0.378_109_031_458_193_7, -0.096_042_292_212_423_18, 0.5, 0.217_933_260_754_229_5];
        // G^-1 of the lower triangular G, by forward substitution
        let mut inv = [[0.0; 4]; 4];
        for col in 0..4 {
            for row in col..4 {
                let delta = if row == col { 1.0 } else { 0.0 };
                let sum: f64 = (col..row).map(|k| gam[row][k] * inv[k][col]).sum();
                inv[row][col] = (delta - sum) / gam[row][row];
            }
        }
        let times = |v: &[f64; 4], j: usize| (0..4).map(|k| v[k] * inv[k][j]).sum::<f64>();
        let mut a = [[0.0; 4]; 4];
        let mut c = [[0.0; 4]; 4];
        for i in 0..4 {
            for j in 0..i {
                a[i][j] = times(&alpha[i], j);
                c[i][j] = -inv[i][j];
            }
        }
        let diff: [f64; 4] = std::array::from_fn(|k| b[k] - b_hat[k]);
        Ros34pw2 {
            alpha: std::array::from_fn(|i| alpha[i].iter().sum()),
            gamma_sum: std::array::from_fn(|i| gam[i].iter().sum()),
            a,
            c,
            m: std::array::from_fn(|j| times(&b, j)),
            e: std::array::from_fn(|j| times(&diff, j)),
        }
    }
}

/// What one attempted step needs of the loop's state.
struct StepAt<'a> {
    t: f64,
    h: f64,
    y: &'a [f64],
    f0: &'a [f64],
    /// df/dt at (t, y).
    tcol: &'a [f64],
}

/// Solves with the factored I - gamma J in place; false when it is singular or the
/// solution is not finite (the step is then retried smaller).
type Solve<'a> = dyn FnMut(&mut [f64]) -> bool + 'a;

/// The buffers of a ROS34PW2 step, kept over the steps (a step allocated a dozen
/// vectors of the state's length before).
struct Stages {
    u: [Vec<f64>; 4],
    y_stage: Vec<f64>,
    f_stage: Vec<f64>,
}

impl Stages {
    fn new(n: usize) -> Stages {
        Stages {
            u: std::array::from_fn(|_| vec![0.0; n]),
            y_stage: vec![0.0; n],
            f_stage: vec![0.0; n],
        }
    }
}

/// The scaled RMS norm of an error estimate.
fn error_norm(err: impl Iterator<Item = f64>, y: &[f64], ynew: &[f64], opts: &Options) -> f64 {
    let mut err2 = 0.0;
    for (i, e) in err.enumerate() {
        let scale = opts.atol[i] + opts.rtol * y[i].abs().max(ynew[i].abs());
        err2 += (e / scale).powi(2);
    }
    (err2 / y.len() as f64).sqrt()
}

/// One step of ode23s, with W factored for h d (d = 1 / (2 + sqrt 2)).
fn ode23s_step<S: System>(c: &mut Counted<S>, at: &StepAt, solve: &mut Solve, opts: &Options) -> Result<Option<Trial>, OdeError> {
    let StepAt { t, h, y, f0, tcol } = *at;
    let n = y.len();
    let d = Method::Ode23s.diagonal();
    let e32 = 6.0 + 2f64.sqrt();
    let mut k1: Vec<f64> = (0..n).map(|i| f0[i] + h * d * tcol[i]).collect();
    if !solve(&mut k1) {
        return Ok(None);
    }
    let y1: Vec<f64> = (0..n).map(|i| y[i] + 0.5 * h * k1[i]).collect();
    let f1 = c.f(t + 0.5 * h, &y1)?;
    let mut k2a: Vec<f64> = (0..n).map(|i| f1[i] - k1[i]).collect();
    if !solve(&mut k2a) {
        return Ok(None);
    }
    let k2: Vec<f64> = (0..n).map(|i| k2a[i] + k1[i]).collect();
    let ynew: Vec<f64> = (0..n).map(|i| y[i] + h * k2[i]).collect();
    let f2 = c.f(t + h, &ynew)?;
    let mut k3: Vec<f64> = (0..n)
        .map(|i| f2[i] - e32 * (k2[i] - f1[i]) - 2.0 * (k1[i] - f0[i]) + h * d * tcol[i])
        .collect();
    if !solve(&mut k3) {
        return Ok(None);
    }
    let err = error_norm((0..n).map(|i| h / 6.0 * (k1[i] - 2.0 * k2[i] + k3[i])), y, &ynew, opts);
    Ok(Some((ynew, Some(f2), err)))
}

/// One step of ROS34PW2, with W factored for h gamma; the derivative at the new state is
/// left to the caller (only an accepted step needs it).
fn ros34pw2_step<S: System>(
    c: &mut Counted<S>,
    at: &StepAt,
    solve: &mut Solve,
    opts: &Options,
    r: &Ros34pw2,
    stages: &mut Stages,
) -> Result<Option<Trial>, OdeError> {
    let StepAt { t, h, y, f0, tcol } = *at;
    let n = y.len();
    let Stages { u, y_stage, f_stage } = stages;
    for i in 0..4 {
        let (done, rest) = u.split_at_mut(i);
        if i > 0 {
            for (k, yk) in y_stage.iter_mut().enumerate() {
                *yk = y[k] + (0..i).map(|j| r.a[i][j] * done[j][k]).sum::<f64>();
            }
            c.f_into(t + r.alpha[i] * h, y_stage, f_stage)?;
        }
        let fi: &[f64] = if i == 0 { f0 } else { f_stage };
        let ui = &mut rest[0];
        for (k, uk) in ui.iter_mut().enumerate() {
            *uk = h * ROS34PW2_GAMMA * fi[k]
                + ROS34PW2_GAMMA * (0..i).map(|j| r.c[i][j] * done[j][k]).sum::<f64>()
                + ROS34PW2_GAMMA * r.gamma_sum[i] * h * h * tcol[k];
        }
        if !solve(ui) {
            return Ok(None);
        }
    }
    let ynew: Vec<f64> = (0..n).map(|k| y[k] + (0..4).map(|j| r.m[j] * u[j][k]).sum::<f64>()).collect();
    let err = error_norm((0..n).map(|k| (0..4).map(|j| r.e[j] * u[j][k]).sum::<f64>()), y, &ynew, opts);
    Ok(Some((ynew, None, err)))
}

/// Integrates from (t0, y0) and calls `output(t, y, dy)` at every time of `t_out`
/// (increasing, within [t0, t_end]), by cubic Hermite interpolation inside steps.
pub fn integrate<S: System>(
    sys: &mut S,
    t0: f64,
    y0: &[f64],
    t_end: f64,
    t_out: &[f64],
    opts: &Options,
    mut output: impl FnMut(&mut S, f64, &[f64]) -> Result<(), OdeError>,
) -> Result<Stats, OdeError> {
    let n = sys.dim();
    let ros = Ros34pw2::new();
    let w_scale = opts.method.diagonal();
    let mut stats = Stats::default();
    let mut c = Counted { sys, evals: 0 };
    let mut t = t0;
    let mut y = y0.to_vec();
    let mut f0 = c.f(t, &y)?;
    let mut h = opts.h_initial_s.min(opts.h_max_s);
    let mut next_out = 0usize;
    while next_out < t_out.len() && t_out[next_out] <= t0 {
        output(c.sys, t_out[next_out], &y)?;
        next_out += 1;
    }
    let mut jac = jacobian(&mut c, t, &y, &f0, &opts.atol)?;
    let mut w = Shifted::new(n, c.sys.second_order());
    let (mut tcol, mut f_later, mut stages) = (vec![0.0; n], vec![0.0; n], Stages::new(n));
    // the h gamma that `w` holds factored with the current `jac`: a step of the same
    // size (every step at `h_max_s`) reuses it, which gives the same bytes
    let mut factored_for: Option<f64> = None;
    stats.jacobians += 1;
    let mut age = 0usize;
    let mut fresh = true;
    let mut rejected_in_a_row = 0usize;
    let mut last_trial_failure: Option<String> = None;
    while t < t_end {
        if stats.steps + stats.rejected > opts.max_steps {
            return Err(OdeError::TooManySteps(opts.max_steps));
        }
        h = h.min(t_end - t).min(opts.h_max_s);
        if h < opts.h_min_s && t_end - t > opts.h_min_s {
            return Err(OdeError::StepTooSmall {
                t_s: t,
                h_min_s: opts.h_min_s,
                last_trial: last_trial_failure,
            });
        }
        // df/dt at this step's start: a stale one would force the stiff components
        // off their slow manifold (the Jacobian may be old, the time derivative not)
        time_derivative(&mut c, t, &y, &f0, &mut tcol, &mut f_later)?;
        let h_gamma = h * w_scale;
        let factored = factored_for == Some(h_gamma) || w.factor(&jac, h_gamma);
        factored_for = factored.then_some(h_gamma);
        let mut solve = |rhs: &mut [f64]| -> bool {
            if !factored {
                return false;
            }
            w.solve(rhs);
            rhs.iter().all(|v| v.is_finite())
        };
        let at = StepAt {
            t,
            h,
            y: &y,
            f0: &f0,
            tcol: &tcol,
        };
        let attempt = match opts.method {
            Method::Ode23s => ode23s_step(&mut c, &at, &mut solve, opts),
            Method::Ros34pw2 => ros34pw2_step(&mut c, &at, &mut solve, opts, &ros, &mut stages),
        };
        // a trial step's stage states are extrapolations: a non-finite derivative or a
        // state the model refuses there (a body the trial put off its track frame) is a
        // step too large, retried smaller; only the accepted states must be sound
        let outcome = match attempt {
            Ok(v) => v,
            Err(e @ (OdeError::NotFinite { .. } | OdeError::Model { .. })) if h > 4.0 * opts.h_min_s => {
                last_trial_failure = Some(e.to_string());
                None
            }
            Err(e) => return Err(e),
        };
        match outcome {
            Some((mut ynew, f_new, err)) if err <= 1.0 => {
                let t_new = t + h;
                let projected = c
                    .sys
                    .project(t_new, &mut ynew)
                    .map_err(|message| OdeError::Model { t_s: t_new, message })?;
                let f2 = match (f_new, projected) {
                    (Some(f), false) => f,
                    (_, true) | (None, false) => c.f(t_new, &ynew)?,
                };
                stats.projections += usize::from(projected);
                while next_out < t_out.len() && t_out[next_out] <= t_new + 1e-12 {
                    let to = t_out[next_out];
                    let yi = hermite(t, &y, &f0, t_new, &ynew, &f2, to);
                    output(c.sys, to, &yi)?;
                    next_out += 1;
                }
                t = t_new;
                y = ynew;
                f0 = f2;
                stats.steps += 1;
                age += 1;
                fresh = false;
                rejected_in_a_row = 0;
                last_trial_failure = None;
                let factor = if err > 0.0 {
                    (0.8 * math::powf(err, -1.0 / 3.0)).clamp(0.2, 5.0)
                } else {
                    5.0
                };
                h *= factor;
                if age >= opts.jacobian_max_age && t < t_end {
                    jac = jacobian(&mut c, t, &y, &f0, &opts.atol)?;
                    factored_for = None;
                    stats.jacobians += 1;
                    age = 0;
                    fresh = true;
                }
            }
            other => {
                stats.rejected += 1;
                rejected_in_a_row += 1;
                let err = other.map_or(f64::INFINITY, |o| o.2);
                h *= if err.is_finite() {
                    (0.8 * math::powf(err, -1.0 / 3.0)).clamp(0.1, 0.5)
                } else {
                    0.25
                };
                // a single rejection is the error control at work; a second in a row, or
                // a failed solve, suggests the Jacobian no longer describes the system
                if !fresh && (rejected_in_a_row >= 2 || !err.is_finite()) {
                    jac = jacobian(&mut c, t, &y, &f0, &opts.atol)?;
                    factored_for = None;
                    stats.jacobians += 1;
                    age = 0;
                    fresh = true;
                }
            }
        }
    }
    stats.rhs_evaluations = c.evals;
    Ok(stats)
}

/// An attempted step: the new state, its derivative where the formula computed it, and
/// the scaled error norm.
type Trial = (Vec<f64>, Option<Vec<f64>>, f64);

fn hermite(t0: f64, y0: &[f64], f0: &[f64], t1: f64, y1: &[f64], f1: &[f64], t: f64) -> Vec<f64> {
    let h = t1 - t0;
    if h <= 0.0 {
        return y1.to_vec();
    }
    let s = ((t - t0) / h).clamp(0.0, 1.0);
    let (h00, h10, h01, h11) = (
        2.0 * s.powi(3) - 3.0 * s * s + 1.0,
        s.powi(3) - 2.0 * s * s + s,
        -2.0 * s.powi(3) + 3.0 * s * s,
        s.powi(3) - s * s,
    );
    (0..y0.len())
        .map(|i| h00 * y0[i] + h10 * h * f0[i] + h01 * y1[i] + h11 * h * f1[i])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The LU on row slices against the indexed one it replaced: the same pivots
    /// (ties to the last row of the largest magnitude, as `Iterator::max_by` gives
    /// them), the same factors and the same solution, bit for bit.
    #[test]
    fn the_sliced_lu_pivots_factors_and_solves_as_the_indexed_one_bit_for_bit() {
        fn indexed_lu(a: &mut [f64], pivot: &mut [usize], n: usize) {
            for k in 0..n {
                let p = (k..n)
                    .max_by(|&x, &y| a[x * n + k].abs().total_cmp(&a[y * n + k].abs()))
                    .unwrap_or(k);
                pivot[k] = p;
                if p != k {
                    for c in 0..n {
                        a.swap(k * n + c, p * n + c);
                    }
                }
                let d = a[k * n + k];
                for r in k + 1..n {
                    let f = a[r * n + k] / d;
                    a[r * n + k] = f;
                    if f != 0.0 {
                        for c in k + 1..n {
                            a[r * n + c] -= f * a[k * n + c];
                        }
                    }
                }
            }
        }
        // factors `entries` both ways and compares pivots and factors bit for bit
        let factor_both = |entries: &[f64], n: usize| -> Dense {
            let mut sliced = Dense::zeros(n);
            sliced.a.copy_from_slice(entries);
            assert!(sliced.lu());
            let (mut a, mut pivot) = (entries.to_vec(), vec![0; n]);
            indexed_lu(&mut a, &mut pivot, n);
            assert_eq!(sliced.pivot, pivot);
            assert!(sliced.a.iter().zip(&a).all(|(x, y)| x.to_bits() == y.to_bits()));
            sliced
        };
        // a diagonally dominant matrix with its rows in reverse order, so that the
        // pivoting swaps rows
        let n = 18;
        let entries: Vec<f64> = (0..n * n)
            .map(|i| {
                let (r, c) = ((n - 1 - i / n), i % n);
                let v = ((r * 7 + c * 3) % 5) as f64 - 2.0;
                if r == c {
                    v + 40.0 + r as f64 * 0.37
                } else {
                    v
                }
            })
            .collect();
        let sliced = factor_both(&entries, n);
        assert!(sliced.pivot.iter().enumerate().any(|(k, &p)| p != k), "no row was swapped");
        // ties: the first column's magnitudes are 1, 3, 3
        let tied = factor_both(&[1.0, 2.0, 0.0, -3.0, 1.0, 1.0, 3.0, 0.0, 1.0], 3);
        assert_eq!(tied.pivot[0], 2, "the last row of the largest magnitude");
        // and the solve recovers x of A x = b
        let x: Vec<f64> = (0..n).map(|i| 0.5 * i as f64 - 3.0).collect();
        let mut b: Vec<f64> = (0..n).map(|r| (0..n).map(|c| entries[r * n + c] * x[c]).sum()).collect();
        sliced.solve(&mut b);
        assert!(b.iter().zip(&x).all(|(u, v)| (u - v).abs() < 1e-12), "{b:?}");
    }

    /// A stiff linear oscillator with a fast decaying mode: y'' + 2 zeta w y' + w^2 y = 0
    /// plus z' = -lambda (z - cos t).
    struct Stiff {
        lambda: f64,
    }
    impl System for Stiff {
        fn dim(&self) -> usize {
            3
        }
        fn rhs(&mut self, t: f64, y: &[f64], dy: &mut [f64]) -> Result<(), String> {
            let w = 2.0 * std::f64::consts::PI;
            dy[0] = y[1];
            dy[1] = -w * w * y[0] - 0.2 * w * y[1];
            dy[2] = -self.lambda * (y[2] - math::cos(t));
            Ok(())
        }
    }

    fn opts() -> Options {
        Options {
            method: Method::Ode23s,
            rtol: 1e-5,
            atol: vec![1e-8; 3],
            h_initial_s: 1e-4,
            h_max_s: 0.05,
            h_min_s: 1e-12,
            jacobian_max_age: 20,
            max_steps: 1_000_000,
        }
    }

    #[test]
    fn tracks_a_stiff_problem_with_few_steps_and_the_analytic_answer() {
        for method in [Method::Ode23s, Method::Ros34pw2] {
            let mut s = Stiff { lambda: 1e6 };
            let mut at = Vec::new();
            let o = Options { method, ..opts() };
            let stats = integrate(&mut s, 0.0, &[1.0, 0.0, 1.0], 3.0, &[1.0, 3.0], &o, |_, t, y| {
                at.push((t, y.to_vec()));
                Ok(())
            })
            .unwrap();
            let w = 2.0 * std::f64::consts::PI;
            let (zeta, wd) = (0.1, w * (1.0f64 - 0.01).sqrt());
            let exact = |t: f64| math::exp(-zeta * w * t) * (math::cos(wd * t) + zeta * w / wd * math::sin(wd * t));
            for (t, y) in &at {
                assert!((y[0] - exact(*t)).abs() < 2e-3, "{method:?} t {t}: {} vs {}", y[0], exact(*t));
                // the stiff component sits on its slow manifold, z = cos t + O(1/lambda)
                assert!((y[2] - math::cos(*t)).abs() < 1e-4, "{method:?} t {t}: {}", y[2]);
            }
            // an explicit method would need ~1e6 steps for stability
            assert!(stats.steps < 3000, "{method:?} {stats:?}");
            assert!(stats.jacobians < stats.steps, "{method:?} {stats:?}");
        }
    }

    /// Non-autonomous and nonlinear, with its Jacobian changing along the solution:
    /// y0' = -2 t y0^2 (y0 = 1 / (1 + t^2)) and y1' = -y1 + sin t
    /// (y1 = (sin t - cos t + e^-t) / 2).
    struct Smooth;
    impl System for Smooth {
        fn dim(&self) -> usize {
            2
        }
        fn rhs(&mut self, t: f64, y: &[f64], dy: &mut [f64]) -> Result<(), String> {
            dy[0] = -2.0 * t * y[0] * y[0];
            dy[1] = -y[1] + math::sin(t);
            Ok(())
        }
    }

    /// The error at t = 2 of fixed steps of `h` (a relative tolerance so loose that every
    /// step is accepted; the absolute one sets the Jacobian's differencing steps), with
    /// the Jacobian refreshed every `jacobian_max_age` steps.
    fn fixed_step_error(method: Method, h: f64, jacobian_max_age: usize) -> f64 {
        let o = Options {
            method,
            rtol: 1e9,
            atol: vec![1e-9; 2],
            h_initial_s: h,
            h_max_s: h,
            h_min_s: 1e-12,
            jacobian_max_age,
            max_steps: 1_000_000,
        };
        let mut end = Vec::new();
        let stats = integrate(&mut Smooth, 0.0, &[1.0, 0.0], 2.0, &[2.0], &o, |_, _, y| {
            end.extend_from_slice(y);
            Ok(())
        })
        .unwrap();
        assert_eq!(stats.rejected, 0, "{stats:?}");
        let t: f64 = 2.0;
        let exact = [1.0 / (1.0 + t * t), 0.5 * (math::sin(t) - math::cos(t) + math::exp(-t))];
        math::hypot(end[0] - exact[0], end[1] - exact[1])
    }

    #[test]
    fn ros34pw2_converges_at_third_order_with_a_fresh_or_a_stale_jacobian() {
        // halving the step divides the error by 2^order
        let order = |method, age| math::log2(fixed_step_error(method, 0.1, age) / fixed_step_error(method, 0.05, age));
        let fresh = order(Method::Ros34pw2, 1);
        // the Jacobian of t = 0 only (where df0/dy0 = 0): a W-method keeps its order
        let stale = order(Method::Ros34pw2, usize::MAX);
        assert!((2.7..3.5).contains(&fresh), "{fresh}");
        assert!((2.7..3.5).contains(&stale), "{stale}");
        // ode23s advances its second-order solution: the test tells the orders apart
        let ode23s = order(Method::Ode23s, usize::MAX);
        assert!((1.7..2.5).contains(&ode23s), "{ode23s}");
    }

    struct Blows;
    impl System for Blows {
        fn dim(&self) -> usize {
            1
        }
        fn rhs(&mut self, t: f64, y: &[f64], dy: &mut [f64]) -> Result<(), String> {
            dy[0] = if t > 0.5 { f64::NAN } else { y[0] };
            Ok(())
        }
    }

    #[test]
    fn a_non_finite_derivative_is_an_error_naming_the_time() {
        let o = Options {
            atol: vec![1e-8],
            h_min_s: 1e-9,
            ..opts()
        };
        let e = integrate(&mut Blows, 0.0, &[1.0], 1.0, &[], &o, |_, _, _| Ok(())).unwrap_err();
        match e {
            OdeError::NotFinite { t_s, .. } => assert!((0.5..0.51).contains(&t_s), "{t_s}"),
            other => panic!("{other}"),
        }
    }
}
