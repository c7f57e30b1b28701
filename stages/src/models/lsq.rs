//! Nonlinear least squares by Levenberg-Marquardt (Moré 1978, with Nielsen's damping
//! update): minimise 1/2 |r(p)|^2 over p.
//!
//! - Scaling: the damping acts on D = diag(J^T J), kept at its running maximum, so the
//!   method is invariant to the units of the parameters; D is floored at 1e-9 of the
//!   stiffest parameter's curvature (in units of each parameter's `typical`), so that a
//!   nearly free parameter does not take steps of any size (an early grade's 3.5 mm
//!   transition asked for a 2000 km step on one campaign, and the damping that the
//!   infeasible trials then raised made every step so small that the fit stopped).
//! - Jacobian: central differences with a per-parameter step h_j = eps^(1/3) *
//!   max(|p_j|, typical_j); a residual function that fails (an infeasible table) makes
//!   the step one-sided. Or the caller's closed form (`minimise_with_jacobian`).
//! - Step: the damped subproblem min |J d + r|^2 + lambda |D^1/2 d|^2 solved as the
//!   augmented least-squares system [J; sqrt(lambda D)] d = [-r; 0] by Householder QR
//!   (`householder_least_squares`), not through the normal equations, which would
//!   square J's condition number. The QR is written here, in plain loops, so that its
//!   bits do not depend on the CPU: faer's picks its SIMD kernels (FMA among them) at
//!   run time.
//! - Stopping: gradient, step and relative cost-reduction tolerances, or the iteration
//!   limit; the reason and final figures are reported, never hidden. Steps that shrink
//!   below the tolerance while rejected end the fit as converged (as MINPACK's xtol
//!   does) only once a step has been accepted: a fit that never left its start did not
//!   converge there.
//! - Bounds (optional): every trial point is projected onto the box, and the gain
//!   ratio is taken on the step actually made (the projected Levenberg-Marquardt method
//!   of Kanzow, Yamashita and Fukushima 2004), and a parameter on a bound that the
//!   gradient pushes outwards is held there for the step (an active set); differences
//!   are taken inwards at a bound.
//! - Expensive residuals (whole simulations): `minimise_batched` hands the points of
//!   one Jacobian to the caller at once, to evaluate in parallel; absolute differencing
//!   steps keep the differences above the noise of an error-controlled integration,
//!   and one-sided differences halve their cost.

use crate::math;
use nalgebra::{DMatrix, DVector};

/// The inverse of J^T J scaled to a unit diagonal, with the scale (the diagonal's
/// square roots): (J^T J)^-1_ij = inverse_ij / (scale_i scale_j). None where a column is
/// zero or not finite, or the scaled matrix fails a rank test (singular values below
/// 1e-12 of the largest).
fn scaled_normal_inverse(jacobian: &DMatrix<f64>, noise: Option<DMatrix<f64>>) -> Option<(DMatrix<f64>, DVector<f64>)> {
    let n = jacobian.ncols();
    let mut jtj = jacobian.transpose() * jacobian;
    if let Some(d) = noise {
        jtj = without_noise(&jtj, &d)?;
    }
    if (0..n).any(|j| !(jtj[(j, j)].is_finite() && jtj[(j, j)] > 0.0)) {
        return None;
    }
    let scale = DVector::from_fn(n, |j, _| jtj[(j, j)].sqrt());
    let scaled = DMatrix::from_fn(n, n, |i, j| jtj[(i, j)] / (scale[i] * scale[j]));
    let sv = scaled.clone().svd(false, false).singular_values;
    if sv.min() <= 1e-12 * sv.max() {
        return None;
    }
    Some((scaled.try_inverse()?, scale))
}

/// (J^T J)^-1, the sandwich's bread, from `scaled_normal_inverse` (with its checks).
fn bread(jacobian: &DMatrix<f64>, noise: Option<DMatrix<f64>>) -> Option<DMatrix<f64>> {
    let (inv_scaled, scale) = scaled_normal_inverse(jacobian, noise)?;
    let n = scale.len();
    Some(DMatrix::from_fn(n, n, |i, j| inv_scaled[(i, j)] / (scale[i] * scale[j])))
}

/// The most of a direction's curvature that a noise estimate may take off J^T J: the
/// estimate is itself noisy, and where it claims nearly all of a direction the
/// difference, and its inverse, would be the estimate's noise (variance at most 4x).
pub const MAX_NOISE_SHARE: f64 = 0.75;

/// J^T J with the noise D taken off direction by direction: in the metric of J^T J
/// (L L^T, Cholesky), the eigenvalues of L^-1 D L^-T are each direction's share of noise,
/// capped at `MAX_NOISE_SHARE`. None where J^T J is not positive definite.
fn without_noise(jtj: &DMatrix<f64>, d: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let (l, shares) = noise_shares(jtj, d)?;
    let kept = DMatrix::from_diagonal(&shares.eigenvalues.map(|s| 1.0 - s.clamp(0.0, MAX_NOISE_SHARE)));
    let v = &shares.eigenvectors;
    Some(&l * v * kept * v.transpose() * l.transpose())
}

/// The Cholesky factor L of J^T J and the eigen decomposition of L^-1 D L^-T.
fn noise_shares(jtj: &DMatrix<f64>, d: &DMatrix<f64>) -> Option<(DMatrix<f64>, nalgebra::SymmetricEigen<f64, nalgebra::Dyn>)> {
    if jtj.nrows() == 0 || d.shape() != jtj.shape() {
        return None;
    }
    let l = jtj.clone().cholesky()?.l();
    let l_inv = l.clone().try_inverse()?;
    let shares = (&l_inv * d * l_inv.transpose()).symmetric_eigen();
    Some((l, shares))
}

/// The damped Gauss-Newton step: least squares on [J; sqrt(lambda D)] d = [-r; 0].
/// The arithmetic fingerprint (arithmetic.rs) probes this very call.
pub(crate) fn damped_step(jac: &DMatrix<f64>, r: &[f64], lambda: f64, diag: &[f64]) -> Option<DVector<f64>> {
    let (m, n) = jac.shape();
    let rows = m + n;
    // column-major, as the QR walks columns (and as nalgebra stores J)
    let mut a = vec![0.0; rows * n];
    for (j, column) in a.chunks_exact_mut(rows).enumerate() {
        column[..m].copy_from_slice(&jac.as_slice()[j * m..(j + 1) * m]);
        column[m + j] = (lambda * diag[j]).sqrt();
    }
    let mut b: Vec<f64> = r.iter().map(|v| -v).chain(std::iter::repeat_n(0.0, n)).collect();
    let step = DVector::from_vec(householder_least_squares(&mut a, rows, n, &mut b)?);
    step.iter().all(|v| v.is_finite()).then_some(step)
}

/// min |A x - b| for a column-major rows x n matrix A of full column rank, by Householder
/// QR (Golub and Van Loan, Matrix Computations, algorithms 5.1.1 and 5.3.2): Q^T is
/// applied to b as the reflections are made, then R x = (Q^T b)_1..n is solved by back
/// substitution. A and b are overwritten. Every sum runs in index order in plain f64
/// (no FMA, no SIMD reassociation), so the bits are the same on every CPU. None where a
/// column is zero or not finite at its turn (rank deficient).
fn householder_least_squares(a: &mut [f64], rows: usize, n: usize, b: &mut [f64]) -> Option<Vec<f64>> {
    debug_assert!(a.len() == rows * n && b.len() == rows && rows >= n);
    let mut diagonal = vec![0.0; n];
    for k in 0..n {
        let (done, rest) = a.split_at_mut((k + 1) * rows);
        let v = &mut done[k * rows + k..];
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if !(norm.is_finite() && norm > 0.0) {
            return None;
        }
        // alpha of the sign opposite to v_0: v_0 - alpha never cancels
        let alpha = if v[0] > 0.0 { -norm } else { norm };
        v[0] -= alpha;
        let v_norm2 = v.iter().map(|x| x * x).sum::<f64>();
        let reflect = |x: &mut [f64]| {
            let tau = 2.0 * v.iter().zip(x.iter()).map(|(vi, xi)| vi * xi).sum::<f64>() / v_norm2;
            for (xi, vi) in x.iter_mut().zip(v.iter()) {
                *xi -= tau * vi;
            }
        };
        for j in k + 1..n {
            reflect(&mut rest[(j - k - 1) * rows + k..(j - k) * rows]);
        }
        reflect(&mut b[k..]);
        diagonal[k] = alpha;
    }
    // back substitution on R (diagonal apart, above it in place)
    let mut x = vec![0.0; n];
    for k in (0..n).rev() {
        let above: f64 = (k + 1..n).map(|j| a[j * rows + k] * x[j]).sum();
        x[k] = (b[k] - above) / diagonal[k];
    }
    Some(x)
}

#[derive(Debug, Clone)]
pub struct Options {
    pub max_iterations: usize,
    /// Stop when max |J^T r| * typical_j is below this (in residual units squared).
    pub gradient_tolerance: f64,
    /// Stop when every |step_j| < step_tolerance * (|p_j| + typical_j).
    pub step_tolerance: f64,
    /// Stop when the cost falls by less than this fraction in an accepted step.
    pub cost_tolerance: f64,
    /// Per-parameter [lower, upper] bounds; None: unbounded.
    pub bounds: Option<Vec<[f64; 2]>>,
    /// Absolute differencing steps per parameter; None: eps^(1/3) max(|p_j|, typical_j).
    pub difference_steps: Option<Vec<f64>>,
    /// Forward differences (n evaluations per Jacobian) instead of central ones (2n).
    pub one_sided_differences: bool,
    /// On exit, the Jacobian at the solution (n or 2n more evaluations where the last
    /// one was taken at an earlier point), for the parameters' covariance.
    pub jacobian_at_solution: bool,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            max_iterations: 200,
            gradient_tolerance: 1e-12,
            step_tolerance: 1e-10,
            cost_tolerance: 1e-12,
            bounds: None,
            difference_steps: None,
            one_sided_differences: false,
            jacobian_at_solution: false,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stop {
    Gradient,
    Step,
    Cost,
    MaxIterations,
    /// The damping grew without finding a better point.
    NoProgress,
    /// The steps shrank below the step tolerance without one lowering the cost below
    /// the start's. On a rough cost (a model whose response to the params jumps, as a
    /// flange contact's timing does) the start is then a pit of the roughness at most,
    /// not the minimum the Jacobian's trend points to; on a smooth one, a start already
    /// at the minimum to rounding.
    NoDescent,
}

impl Stop {
    pub fn name(self) -> &'static str {
        match self {
            Stop::Gradient => "gradient below tolerance",
            Stop::Step => "step below tolerance",
            Stop::Cost => "cost reduction below tolerance",
            Stop::MaxIterations => "iteration limit",
            Stop::NoProgress => "no progress (damping exhausted)",
            Stop::NoDescent => "no step lowered the cost from the start",
        }
    }
    pub fn converged(self) -> bool {
        matches!(self, Stop::Gradient | Stop::Step | Stop::Cost)
    }
}

#[derive(Debug, Clone)]
pub struct Report {
    pub params: Vec<f64>,
    pub initial_cost: f64,
    /// 1/2 |r|^2 at the solution.
    pub cost: f64,
    pub residual_count: usize,
    pub iterations: usize,
    pub evaluations: usize,
    /// Of `evaluations`, the points whose residuals could not be evaluated (an
    /// infeasible table, a simulation that failed): a trial step there was rejected and
    /// the fit went on; a difference there was taken one-sided.
    pub failed_evaluations: usize,
    /// The reason the last of them failed.
    pub last_failure: Option<String>,
    pub gradient_norm: f64,
    pub stop: Stop,
    /// The residuals at `params`.
    pub residuals: Vec<f64>,
    /// The last Jacobian formed, and whether it was formed at `params`
    /// (`Options::jacobian_at_solution` makes sure it was).
    pub jacobian: DMatrix<f64>,
    pub jacobian_at_params: bool,
    /// The share of J^T J that the residuals' own noise puts into a Jacobian taken by
    /// differences (over every parameter), set by a caller that knows that noise:
    /// subtracted from J^T J in the covariances and the Gauss-Newton step. None: the
    /// differences are exact.
    pub jacobian_noise: Option<DMatrix<f64>>,
}

impl Report {
    /// The parameters' covariance from the Jacobian at the solution:
    /// s^2 (J^T J)^-1 with s^2 = |r|^2 / (m - n), the residuals' variance scaled by
    /// `variance_inflation` (1 for independent residuals). None where J^T J is singular,
    /// the Jacobian was not formed at the solution, or m <= n.
    pub fn covariance(&self, variance_inflation: f64) -> Option<DMatrix<f64>> {
        let all: Vec<usize> = (0..self.jacobian.ncols()).collect();
        self.covariance_of(&all, variance_inflation)
    }

    /// The covariance of the parameters `free` alone, the others held where they are
    /// (a parameter on its bound is not estimated: the data ask for a value beyond it).
    /// Rows and columns follow `free`.
    pub fn covariance_of(&self, free: &[usize], variance_inflation: f64) -> Option<DMatrix<f64>> {
        let m = self.jacobian.nrows();
        let n = free.len();
        if !self.jacobian_at_params || n == 0 || m <= n || free.iter().any(|&j| j >= self.jacobian.ncols()) {
            return None;
        }
        let jacobian = self.jacobian.select_columns(free);
        let variance = self.residuals.iter().map(|r| r * r).sum::<f64>() / (m - n) as f64 * variance_inflation;
        let (inv, scale) = scaled_normal_inverse(&jacobian, self.noise_of(free))?;
        Some(DMatrix::from_fn(n, n, |i, j| variance * inv[(i, j)] / (scale[i] * scale[j])))
    }

    /// The covariance of the parameters `free` where the residuals are correlated along
    /// a coordinate (a track's irregularities along s): the sandwich
    /// (J^T J)^-1 J^T Sigma J (J^T J)^-1 of Newey and West (1987), Sigma_ij the
    /// residuals' own autocovariance at the distance |x_i - x_j| (estimated from them,
    /// pooled in bins of `lag_bin` up to `bandwidth`) tapered by Bartlett's window
    /// 1 - |x_i - x_j| / bandwidth, zero beyond. With independent residuals it is the
    /// usual s^2 (J^T J)^-1 (without the m - n correction). `positions` gives each
    /// residual's coordinate; None as for `covariance_of`.
    pub fn covariance_correlated(&self, positions: &[f64], lag_bin: f64, bandwidth: f64, free: &[usize]) -> Option<DMatrix<f64>> {
        let m = self.jacobian.nrows();
        let n = free.len();
        if !self.jacobian_at_params
            || n == 0
            || m <= n
            || positions.len() != m
            || !(lag_bin > 0.0 && bandwidth >= lag_bin)
            || free.iter().any(|&j| j >= self.jacobian.ncols())
        {
            return None;
        }
        let jacobian = self.jacobian.select_columns(free);
        let mut order: Vec<usize> = (0..m).collect();
        order.sort_by(|&a, &b| positions[a].total_cmp(&positions[b]));
        let r = &self.residuals;
        // the autocovariance per lag bin, pooled over the whole record
        let bins = (bandwidth / lag_bin).ceil() as usize + 1;
        let (mut sum, mut count) = (vec![0.0; bins], vec![0usize; bins]);
        let bin_of = |d: f64| ((d / lag_bin).round() as usize).min(bins - 1);
        for (a, &i) in order.iter().enumerate() {
            for &j in &order[a..] {
                let d = positions[j] - positions[i];
                if d > bandwidth {
                    break;
                }
                let k = bin_of(d);
                sum[k] += r[i] * r[j];
                count[k] += 1;
            }
        }
        let autocovariance: Vec<f64> = sum
            .iter()
            .zip(&count)
            .map(|(s, &c)| if c > 0 { s / c as f64 } else { 0.0 })
            .collect();
        // the middle of the sandwich, J^T Sigma J, over the pairs within the bandwidth
        let mut meat = DMatrix::<f64>::zeros(n, n);
        for (a, &i) in order.iter().enumerate() {
            for &j in &order[a..] {
                let d = positions[j] - positions[i];
                if d > bandwidth {
                    break;
                }
                let sigma = autocovariance[bin_of(d)] * (1.0 - d / bandwidth);
                // each unordered pair once, both orders in the sum
                let weight = if i == j { sigma } else { 2.0 * sigma };
                for p in 0..n {
                    let (jip, jjp) = (jacobian[(i, p)], jacobian[(j, p)]);
                    for q in 0..n {
                        meat[(p, q)] += 0.5 * weight * (jip * jacobian[(j, q)] + jjp * jacobian[(i, q)]);
                    }
                }
            }
        }
        let bread = bread(&jacobian, self.noise_of(free))?;
        let cov = &bread * meat * &bread;
        (0..n).all(|j| cov[(j, j)].is_finite() && cov[(j, j)] >= 0.0).then_some(cov)
    }

    /// The covariance of the parameters `free` where the residuals come in independent
    /// clusters, each free to be correlated within (the bins of one run share its
    /// chaotic realisation and whatever biases that run): the cluster-robust sandwich
    /// (J^T J)^-1 (sum_g J_g^T r_g r_g^T J_g) (J^T J)^-1 with the small-sample factor
    /// G/(G - 1) (m - 1)/(m - n) (Liang and Zeger 1986; Cameron and Miller 2015, "A
    /// practitioner's guide to cluster-robust inference", J. Human Resources 50). The
    /// scatter between clusters is what it measures: read it with Student's t on G - 1
    /// degrees of freedom. `cluster` gives each residual's cluster; None as for
    /// `covariance_of`, or with fewer than two clusters.
    pub fn covariance_clustered(&self, cluster: &[usize], free: &[usize]) -> Option<DMatrix<f64>> {
        let m = self.jacobian.nrows();
        let n = free.len();
        let groups = cluster.iter().copied().max().map_or(0, |g| g + 1);
        let used = (0..groups).filter(|g| cluster.contains(g)).count();
        if !self.jacobian_at_params
            || n == 0
            || m <= n
            || cluster.len() != m
            || used < 2
            || free.iter().any(|&j| j >= self.jacobian.ncols())
        {
            return None;
        }
        let jacobian = self.jacobian.select_columns(free);
        let scores = self.cluster_scores(cluster, &jacobian, groups);
        let meat = scores.iter().fold(DMatrix::<f64>::zeros(n, n), |acc, g| acc + g * g.transpose());
        let bread = bread(&jacobian, self.noise_of(free))?;
        let factor = used as f64 / (used - 1) as f64 * (m - 1) as f64 / (m - n) as f64;
        let cov = (&bread * meat * &bread) * factor;
        (0..n).all(|j| cov[(j, j)].is_finite() && cov[(j, j)] >= 0.0).then_some(cov)
    }

    /// The gradient J^T r of the cost at `params` over the parameters `free`, against
    /// its own noise from the clusters' scatter (the square root of the diagonal of
    /// sum_g J_g^T r_g r_g^T J_g): per parameter, gradient / noise. Near an optimum
    /// found to its noise each is within about 2 (a rough cost whose start is one of
    /// its pits included); far beyond, a descent direction was missed.
    pub fn gradient_in_noise(&self, cluster: &[usize], free: &[usize]) -> Option<Vec<f64>> {
        let m = self.jacobian.nrows();
        if !self.jacobian_at_params || cluster.len() != m || free.iter().any(|&j| j >= self.jacobian.ncols()) {
            return None;
        }
        let jacobian = self.jacobian.select_columns(free);
        let groups = cluster.iter().copied().max().map_or(0, |g| g + 1);
        let scores = self.cluster_scores(cluster, &jacobian, groups);
        let gradient: DVector<f64> = scores.iter().fold(DVector::zeros(free.len()), |acc, g| acc + g);
        Some(
            (0..free.len())
                .map(|j| {
                    let noise = scores.iter().map(|g| g[j] * g[j]).sum::<f64>().sqrt();
                    if noise > 0.0 {
                        gradient[j] / noise
                    } else {
                        0.0
                    }
                })
                .collect(),
        )
    }

    /// The undamped Gauss-Newton step -(J^T J)^-1 J^T r over the parameters `free`, for
    /// residuals `r` other than the report's own (an ensemble's mean residual at the
    /// solution, say): the minimum of the cost linearised about `params`. None where
    /// the Jacobian was not formed there, J^T J is singular or the lengths differ.
    pub fn gauss_newton_step(&self, r: &[f64], free: &[usize]) -> Option<DVector<f64>> {
        let m = self.jacobian.nrows();
        if !self.jacobian_at_params || r.len() != m || free.is_empty() || free.iter().any(|&j| j >= self.jacobian.ncols()) {
            return None;
        }
        let jacobian = self.jacobian.select_columns(free);
        let bread = bread(&jacobian, self.noise_of(free))?;
        let gradient = jacobian.transpose() * DVector::from_column_slice(r);
        let n = free.len();
        let step = DVector::from_fn(n, |i, _| -(0..n).map(|j| bread[(i, j)] * gradient[j]).sum::<f64>());
        step.iter().all(|x| x.is_finite()).then_some(step)
    }

    /// The largest share of J^T J's curvature, over the directions of the parameters
    /// `free`, that `jacobian_noise` accounts for (before the cap `MAX_NOISE_SHARE`).
    /// None without a noise estimate or a positive definite J^T J.
    pub fn noise_share(&self, free: &[usize]) -> Option<f64> {
        let d = self.noise_of(free)?;
        let jacobian = self.jacobian.select_columns(free);
        let (_, shares) = noise_shares(&(jacobian.transpose() * &jacobian), &d)?;
        Some(shares.eigenvalues.max())
    }

    /// `jacobian_noise` over the parameters `free`.
    fn noise_of(&self, free: &[usize]) -> Option<DMatrix<f64>> {
        self.jacobian_noise.as_ref().map(|d| d.select_rows(free).select_columns(free))
    }

    /// The noise that differences of a noisy function put into J^T J (an errors-in-
    /// variables bias): with residual i of variance `variances[i]` in every evaluation,
    /// independent between evaluations, one-sided steps `steps` from a shared base point,
    /// and that base the mean of `base_evaluations` evaluations, E[J^T J] exceeds the
    /// exact one by sum_i var_i ([k = l] + 1 / base_evaluations) / (h_k h_l).
    pub fn difference_noise(variances: &[f64], steps: &[f64], base_evaluations: usize) -> DMatrix<f64> {
        let total: f64 = variances.iter().sum();
        let base = 1.0 / base_evaluations.max(1) as f64;
        let n = steps.len();
        DMatrix::from_fn(n, n, |k, l| total * (if k == l { 1.0 } else { 0.0 } + base) / (steps[k] * steps[l]))
    }

    /// Per cluster, J_g^T r_g.
    fn cluster_scores(&self, cluster: &[usize], jacobian: &DMatrix<f64>, groups: usize) -> Vec<DVector<f64>> {
        let n = jacobian.ncols();
        let mut scores = vec![DVector::<f64>::zeros(n); groups];
        for (i, &g) in cluster.iter().enumerate() {
            for p in 0..n {
                scores[g][p] += jacobian[(i, p)] * self.residuals[i];
            }
        }
        scores
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LsqError {
    #[error("the residuals cannot be evaluated at the starting point: {0}")]
    BadStart(String),
    #[error("no residuals")]
    Empty,
    /// A caller's closed-form Jacobian of the wrong shape: a programming error, which
    /// taking differences instead would hide as slowness.
    #[error("the Jacobian has {got_rows} x {got_cols} entries, expected {rows} x {cols} (residuals x parameters)")]
    JacobianShape {
        rows: usize,
        cols: usize,
        got_rows: usize,
        got_cols: usize,
    },
}

/// `residuals(p)` returns the residual vector, or Err for an infeasible p.
/// `typical` gives each parameter's scale (used for differencing steps and tolerances).
pub fn minimise<F>(residuals: F, start: &[f64], typical: &[f64], opts: &Options) -> Result<Report, LsqError>
where
    F: Fn(&[f64]) -> Result<Vec<f64>, String>,
{
    minimise_batched(
        |points: &[Vec<f64>]| points.iter().map(|p| residuals(p)).collect(),
        start,
        typical,
        opts,
    )
}

/// As `minimise`, the points of each Jacobian evaluated in parallel (`parallel::map`):
/// the same arithmetic per point, so the same report, on any number of cores.
pub fn minimise_parallel<F>(residuals: F, start: &[f64], typical: &[f64], opts: &Options) -> Result<Report, LsqError>
where
    F: Fn(&[f64]) -> Result<Vec<f64>, String> + Sync,
{
    minimise_batched(
        |points: &[Vec<f64>]| crate::parallel::map(points, |p| residuals(p)),
        start,
        typical,
        opts,
    )
}

/// As `minimise`, with the residuals of several points asked for at once (the points of
/// one Jacobian), so that the caller can evaluate them in parallel: `residuals(points)`
/// returns one result per point, in order.
pub fn minimise_batched<F>(residuals: F, start: &[f64], typical: &[f64], opts: &Options) -> Result<Report, LsqError>
where
    F: FnMut(&[Vec<f64>]) -> Vec<Result<Vec<f64>, String>>,
{
    levenberg_marquardt(residuals, None, start, typical, opts)
}

/// As `minimise`, with the Jacobian from `jacobian(p)` (m rows, one per residual, n
/// columns), derived in closed form by the caller, instead of by differences: one
/// evaluation per Jacobian instead of 2n. A Jacobian that cannot be formed at a point
/// (Err) is taken by differences there; one of the wrong shape is an error.
pub fn minimise_with_jacobian<F, J>(residuals: F, jacobian: J, start: &[f64], typical: &[f64], opts: &Options) -> Result<Report, LsqError>
where
    F: Fn(&[f64]) -> Result<Vec<f64>, String>,
    J: Fn(&[f64]) -> Result<DMatrix<f64>, String>,
{
    levenberg_marquardt(
        |points: &[Vec<f64>]| points.iter().map(|p| residuals(p)).collect(),
        Some(&jacobian),
        start,
        typical,
        opts,
    )
}

type AnalyticJacobian<'a> = &'a dyn Fn(&[f64]) -> Result<DMatrix<f64>, String>;

fn levenberg_marquardt<F>(
    mut residuals: F,
    analytic: Option<AnalyticJacobian<'_>>,
    start: &[f64],
    typical: &[f64],
    opts: &Options,
) -> Result<Report, LsqError>
where
    F: FnMut(&[Vec<f64>]) -> Vec<Result<Vec<f64>, String>>,
{
    let n = start.len();
    let mut evaluations = 0usize;
    // points that could not be evaluated (a trial step rejected, a difference made
    // one-sided), counted and the last reason kept for the report
    let mut failed_evaluations = 0usize;
    let mut last_failure: Option<String> = None;
    let mut eval_batch = |points: &[Vec<f64>]| {
        evaluations += points.len();
        let mut out = residuals(points);
        out.resize_with(points.len(), || Err("no residuals returned for this point".into()));
        for e in out.iter().filter_map(|o| o.as_ref().err()) {
            failed_evaluations += 1;
            last_failure = Some(e.clone());
        }
        out
    };
    let jacobian_at = |eval_batch: &mut _, p: &[f64], r: &[f64]| match analytic.map(|j| j(p)) {
        Some(Ok(jac)) if jac.shape() != (r.len(), p.len()) => Err(LsqError::JacobianShape {
            rows: r.len(),
            cols: p.len(),
            got_rows: jac.nrows(),
            got_cols: jac.ncols(),
        }),
        Some(Ok(jac)) => Ok(jac),
        _ => Ok(jacobian(eval_batch, p, r, typical, opts)),
    };
    let project = |p: &mut [f64]| {
        if let Some(b) = &opts.bounds {
            for (x, [lo, hi]) in p.iter_mut().zip(b) {
                *x = x.clamp(*lo, *hi);
            }
        }
    };
    let mut p = start.to_vec();
    project(&mut p);
    let mut r = eval_batch(std::slice::from_ref(&p)).remove(0).map_err(LsqError::BadStart)?;
    if r.is_empty() {
        return Err(LsqError::Empty);
    }
    let cost_of = |r: &[f64]| 0.5 * r.iter().map(|x| x * x).sum::<f64>();
    let mut cost = cost_of(&r);
    let initial_cost = cost;
    let m = r.len();
    let mut lambda = 0.0;
    let mut nu = 2.0;
    let mut diag = vec![0.0f64; n];
    let mut iterations = 0;
    let mut stop = Stop::MaxIterations;
    let mut gradient_norm = f64::INFINITY;
    let mut jac = DMatrix::<f64>::zeros(m, n);
    let mut jacobian_point: Vec<f64> = Vec::new();
    let mut descended = false;
    while iterations < opts.max_iterations {
        iterations += 1;
        jac = jacobian_at(&mut eval_batch, &p, &r)?;
        jacobian_point.clone_from(&p);
        let rv = DVector::from_vec(r.clone());
        // a parameter on a bound that the gradient pushes outwards is held there: its
        // column is left out of the step, and of the gradient test (an active set)
        let active: Vec<bool> = match &opts.bounds {
            None => vec![false; n],
            Some(b) => {
                let g = jac.transpose() * &rv;
                (0..n)
                    .map(|j| (p[j] <= b[j][0] && g[j] > 0.0) || (p[j] >= b[j][1] && g[j] < 0.0))
                    .collect()
            }
        };
        let jac = if active.iter().any(|a| *a) {
            let mut free = jac.clone();
            for j in (0..n).filter(|&j| active[j]) {
                free.column_mut(j).fill(0.0);
            }
            free
        } else {
            jac.clone()
        };
        let jtj = jac.transpose() * &jac;
        let g = jac.transpose() * &rv;
        gradient_norm = (0..n).map(|j| (g[j] * typical[j]).abs()).fold(0.0, f64::max);
        if gradient_norm < opts.gradient_tolerance {
            stop = Stop::Gradient;
            break;
        }
        for j in 0..n {
            diag[j] = diag[j].max(jtj[(j, j)]).max(1e-300);
        }
        // a nearly free parameter (its column next to nothing) would take Gauss-Newton
        // steps of any size under a damping scaled by its own curvature: give every
        // parameter at least 1e-9 of the stiffest one's curvature in units of `typical`
        let stiffest = (0..n).map(|j| diag[j] * typical[j] * typical[j]).fold(0.0, f64::max);
        for j in 0..n {
            diag[j] = diag[j].max(1e-9 * stiffest / (typical[j] * typical[j]));
        }
        if lambda == 0.0 {
            lambda = 1e-3 * (0..n).map(|j| jtj[(j, j)]).fold(0.0, f64::max).max(1e-300) / diag.iter().fold(0.0, |a: f64, b| a.max(*b));
        }
        // inner loop: find an accepted step
        let mut accepted = false;
        for _ in 0..60 {
            let Some(mut step) = damped_step(&jac, &r, lambda, &diag) else {
                lambda *= nu;
                nu *= 2.0;
                continue;
            };
            // a held parameter stays exactly where it is: its zeroed column leaves a
            // rounding-sized step in the QR's solution (2e-14 seen), which would take
            // it off its bound and out of the active set
            for j in (0..n).filter(|&j| active[j]) {
                step[j] = 0.0;
            }
            let mut trial: Vec<f64> = p.iter().zip(step.iter()).map(|(x, d)| x + d).collect();
            // at a bound, the step made is the projected one
            let step = if opts.bounds.is_some() {
                project(&mut trial);
                DVector::from_fn(n, |j, _| trial[j] - p[j])
            } else {
                step
            };
            let small_step = (0..n).all(|j| step[j].abs() < opts.step_tolerance * (p[j].abs() + typical[j]));
            let trial_r = eval_batch(std::slice::from_ref(&trial)).remove(0);
            let trial_cost = match &trial_r {
                Ok(tr) if tr.len() == m => cost_of(tr),
                _ => f64::INFINITY,
            };
            // gain ratio: actual over predicted reduction
            let predicted = -(step.dot(&g) + 0.5 * step.dot(&(&jtj * &step)));
            let rho = if predicted > 0.0 { (cost - trial_cost) / predicted } else { -1.0 };
            if rho > 0.0 && trial_cost.is_finite() {
                let reduction = (cost - trial_cost) / cost.max(1e-300);
                p = trial;
                r = trial_r.unwrap_or_default();
                cost = trial_cost;
                lambda *= (1.0f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3));
                nu = 2.0;
                accepted = true;
                descended = true;
                if small_step {
                    stop = Stop::Step;
                } else if reduction < opts.cost_tolerance {
                    stop = Stop::Cost;
                }
                break;
            }
            if small_step {
                stop = if descended { Stop::Step } else { Stop::NoDescent };
                accepted = true;
                break;
            }
            lambda *= nu;
            nu *= 2.0;
        }
        if !accepted {
            stop = Stop::NoProgress;
            break;
        }
        if stop != Stop::MaxIterations {
            break;
        }
    }
    if opts.jacobian_at_solution && jacobian_point != p {
        jac = jacobian_at(&mut eval_batch, &p, &r)?;
        jacobian_point.clone_from(&p);
        let g = jac.transpose() * DVector::from_column_slice(&r);
        gradient_norm = (0..n).map(|j| (g[j] * typical[j]).abs()).fold(0.0, f64::max);
    }
    let jacobian_at_params = jacobian_point == p;
    Ok(Report {
        params: p,
        initial_cost,
        cost,
        residual_count: m,
        iterations,
        evaluations,
        failed_evaluations,
        last_failure,
        gradient_norm,
        stop,
        residuals: r,
        jacobian: jac,
        jacobian_at_params,
        jacobian_noise: None,
    })
}

/// The Jacobian at p by finite differences, the points of all its columns evaluated as
/// one batch. Central differences with h_j = eps^(1/3) max(|p_j|, typical_j) unless the
/// options give the steps or ask for one-sided ones; a side that fails (an infeasible
/// table) or lies past a bound makes the difference one-sided; a column with neither
/// side is zero.
fn jacobian<E>(eval_batch: &mut E, p: &[f64], r: &[f64], typical: &[f64], opts: &Options) -> DMatrix<f64>
where
    E: FnMut(&[Vec<f64>]) -> Vec<Result<Vec<f64>, String>>,
{
    let (m, n) = (r.len(), p.len());
    let h_rel = math::cbrt(f64::EPSILON);
    let inside = |j: usize, x: f64| opts.bounds.as_ref().is_none_or(|b| x >= b[j][0] && x <= b[j][1]);
    // per column: (step, whether a point above, whether a point below)
    let mut plan: Vec<(f64, bool, bool)> = Vec::with_capacity(n);
    let mut points: Vec<Vec<f64>> = Vec::new();
    for j in 0..n {
        let h = match &opts.difference_steps {
            Some(steps) => steps[j],
            None => h_rel * p[j].abs().max(typical[j]),
        };
        let (up, mut down) = (inside(j, p[j] + h), inside(j, p[j] - h));
        if opts.one_sided_differences && up {
            // forwards, unless the upper bound is in the way
            down = false;
        }
        for (wanted, sign) in [(up, 1.0), (down, -1.0)] {
            if wanted {
                let mut q = p.to_vec();
                q[j] += sign * h;
                points.push(q);
            }
        }
        plan.push((h, up, down));
    }
    let mut results = eval_batch(&points).into_iter();
    let mut jac = DMatrix::<f64>::zeros(m, n);
    for (j, &(h, up, down)) in plan.iter().enumerate() {
        let ok = |x: Option<Result<Vec<f64>, String>>| x.and_then(Result::ok).filter(|v| v.len() == m);
        let hi = if up { ok(results.next()) } else { None };
        let lo = if down { ok(results.next()) } else { None };
        let col: Vec<f64> = match (hi, lo) {
            (Some(a), Some(b)) => a.iter().zip(&b).map(|(x, y)| (x - y) / (2.0 * h)).collect(),
            (Some(a), None) => a.iter().zip(r).map(|(x, y)| (x - y) / h).collect(),
            (None, Some(b)) => r.iter().zip(&b).map(|(x, y)| (x - y) / h).collect(),
            (None, None) => vec![0.0; m],
        };
        for (i, v) in col.into_iter().enumerate() {
            jac[(i, j)] = v;
        }
    }
    jac
}

/// P(|T| <= t) for Student's t with `dof` degrees of freedom, in closed form
/// (Abramowitz and Stegun 26.7.3, 26.7.4).
pub fn student_t_two_sided(t: f64, dof: usize) -> f64 {
    let dof = dof.max(1);
    let theta = math::atan(t.abs() / (dof as f64).sqrt());
    let (s, c) = math::sin_cos(theta);
    let c2 = c * c;
    if dof % 2 == 1 {
        // 1 + 2/3 c^2 + 2 4/(3 5) c^4 + ... up to c^(dof-3)
        let (mut term, mut sum) = (1.0, 0.0);
        if dof >= 3 {
            sum = 1.0;
            for k in 1..=(dof - 3) / 2 {
                term *= (2 * k) as f64 / (2 * k + 1) as f64 * c2;
                sum += term;
            }
        }
        2.0 / std::f64::consts::PI * (theta + s * c * sum)
    } else {
        // 1 + 1/2 c^2 + 1 3/(2 4) c^4 + ... up to c^(dof-2)
        let (mut term, mut sum) = (1.0, 1.0);
        for k in 1..=(dof - 2) / 2 {
            term *= (2 * k - 1) as f64 / (2 * k) as f64 * c2;
            sum += term;
        }
        s * sum
    }
}

/// The t with P(|T| <= t) = `level` (0.95 for a 95 % interval), by bisection.
pub fn student_t_quantile(level: f64, dof: usize) -> f64 {
    let (mut lo, mut hi) = (0.0f64, 1e4f64);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if student_t_two_sided(mid, dof) < level {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo < 1e-12 * hi.max(1.0) {
            break;
        }
    }
    0.5 * (lo + hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_householder_qr_solves_least_squares_as_the_normal_equations_do_and_refuses_a_rank_deficient_matrix() {
        let (rows, n) = (30, 4);
        let at = |i: usize, j: usize| ((i * 7 + j * 13) % 11) as f64 / 11.0 - 0.3 + 0.05 * (i * j) as f64 / rows as f64;
        let truth = [1.5, -0.25, 3.0, 0.125];
        // a consistent system: the solution itself, to rounding
        let column_major = |f: &dyn Fn(usize, usize) -> f64| {
            (0..n)
                .flat_map(|j| (0..rows).map(move |i| (i, j)))
                .map(|(i, j)| f(i, j))
                .collect::<Vec<f64>>()
        };
        let mut a = column_major(&at);
        let mut b: Vec<f64> = (0..rows).map(|i| (0..n).map(|j| at(i, j) * truth[j]).sum()).collect();
        let x = householder_least_squares(&mut a, rows, n, &mut b).unwrap();
        for j in 0..n {
            assert!((x[j] - truth[j]).abs() < 1e-12, "{j}: {}", x[j]);
        }
        // an inconsistent one: the normal equations' solution (well conditioned here)
        let noisy: Vec<f64> = (0..rows)
            .map(|i| (0..n).map(|j| at(i, j) * truth[j]).sum::<f64>() + 0.1 * ((i % 5) as f64 - 2.0))
            .collect();
        let jac = DMatrix::from_fn(rows, n, at);
        let normal = (jac.transpose() * &jac)
            .lu()
            .solve(&(jac.transpose() * DVector::from_vec(noisy.clone())))
            .unwrap();
        let (mut a, mut b) = (column_major(&at), noisy);
        let x = householder_least_squares(&mut a, rows, n, &mut b).unwrap();
        for j in 0..n {
            assert!((x[j] - normal[j]).abs() < 1e-10, "{j}: {} against {}", x[j], normal[j]);
        }
        // a repeated column: no solution claimed
        let twin_columns = |i: usize, j: usize| at(i, j.min(2));
        let (mut a, mut b) = (column_major(&twin_columns), vec![1.0; rows]);
        let x = householder_least_squares(&mut a, rows, n, &mut b);
        assert!(
            x.is_none() || x.unwrap().iter().any(|v| v.abs() > 1e6),
            "a rank-deficient matrix gave a finite, moderate solution"
        );
    }

    /// A line fitted to points: the step for the report's own residuals is nil, and for
    /// residuals raised by c everywhere (another realisation's offset) it moves the
    /// intercept by -c and leaves the slope, as refitting would.
    #[test]
    fn the_gauss_newton_step_for_other_residuals_is_the_refit_s_move() {
        let xs: Vec<f64> = (0..20).map(|i| i as f64 * 0.5).collect();
        let ys: Vec<f64> = xs
            .iter()
            .enumerate()
            .map(|(i, x)| 1.0 + 2.0 * x + 0.1 * ((i * 7 % 5) as f64 - 2.0))
            .collect();
        let r = |p: &[f64]| Ok(xs.iter().zip(&ys).map(|(x, y)| p[0] + p[1] * x - y).collect::<Vec<f64>>());
        let opts = Options {
            jacobian_at_solution: true,
            ..Options::default()
        };
        let rep = minimise(r, &[0.0, 0.0], &[1.0, 1.0], &opts).unwrap();
        let own = rep.gauss_newton_step(&rep.residuals, &[0, 1]).unwrap();
        assert!(own.norm() < 1e-9, "{own}");
        let raised: Vec<f64> = rep.residuals.iter().map(|v| v + 0.3).collect();
        let step = rep.gauss_newton_step(&raised, &[0, 1]).unwrap();
        assert!((step[0] + 0.3).abs() < 1e-9 && step[1].abs() < 1e-9, "{step}");
        // the slope held: the intercept alone takes the offset
        let held = rep.gauss_newton_step(&raised, &[0]).unwrap();
        assert!((held[0] + 0.3).abs() < 1e-9);
        assert!(rep.gauss_newton_step(&raised[1..], &[0, 1]).is_none());
    }

    /// A slope fitted through a function that gives a fresh noise draw at every call (a
    /// chaotic simulation's residuals): differences at a small step see mostly noise in
    /// J^T J, and taking off `difference_noise` gives back the true curvature.
    #[test]
    fn the_noise_a_jacobian_by_differences_carries_is_taken_off_its_normal_matrix() {
        let xs: Vec<f64> = (0..400).map(|i| math::sin(i as f64 * 0.37)).collect();
        let calls = std::cell::Cell::new(0usize);
        let sd = 0.05;
        let r = |p: &[f64]| {
            let call = calls.get();
            calls.set(call + 1);
            Ok(xs
                .iter()
                .enumerate()
                .map(|(i, x)| (p[0] - 1.0) * x + sd * crate::models::ensemble::member_draw("noisy", 1 + call * 1000 + i))
                .collect::<Vec<f64>>())
        };
        let h = 0.1;
        let opts = Options {
            jacobian_at_solution: true,
            difference_steps: Some(vec![h]),
            one_sided_differences: true,
            max_iterations: 3,
            ..Options::default()
        };
        let mut rep = minimise(r, &[0.8], &[1.0], &opts).unwrap();
        let exact: f64 = xs.iter().map(|x| x * x).sum();
        let seen = rep.jacobian.column(0).norm_squared();
        // the noise's share is about half here: twice the curvature seen
        assert!(seen > 1.6 * exact, "the differences should carry the noise: {seen} against {exact}");
        let d = Report::difference_noise(&vec![sd * sd; xs.len()], &[h], 1);
        assert!(
            ((seen - d[(0, 0)]) / exact - 1.0).abs() < 0.3,
            "{} against {exact}",
            seen - d[(0, 0)]
        );
        // the intervals follow: with the noise taken off the covariance is the exact one's
        let naive = rep.covariance_of(&[0], 1.0).unwrap()[(0, 0)];
        rep.jacobian_noise = Some(d);
        let corrected = rep.covariance_of(&[0], 1.0).unwrap()[(0, 0)];
        assert!(corrected > 1.6 * naive, "{corrected} against {naive}");
    }

    #[test]
    fn rosenbrock_converges_from_the_classic_start() {
        let r = |p: &[f64]| Ok(vec![10.0 * (p[1] - p[0] * p[0]), 1.0 - p[0]]);
        let rep = minimise(r, &[-1.2, 1.0], &[1.0, 1.0], &Options::default()).unwrap();
        assert!(rep.stop.converged(), "{:?}", rep.stop);
        assert!(
            (rep.params[0] - 1.0).abs() < 1e-8 && (rep.params[1] - 1.0).abs() < 1e-8,
            "{:?}",
            rep.params
        );
    }

    #[test]
    fn exponential_decay_fit_recovers_parameters_of_very_different_scales() {
        // y = a exp(-t / tau) with a ~ 1e3, tau ~ 1e-2
        let t: Vec<f64> = (0..50).map(|i| i as f64 * 1e-3).collect();
        let y: Vec<f64> = t.iter().map(|t| 1500.0 * math::exp(-t / 0.012)).collect();
        let r = |p: &[f64]| Ok(t.iter().zip(&y).map(|(t, y)| p[0] * math::exp(-t / p[1]) - y).collect());
        let rep = minimise(r, &[1000.0, 0.02], &[1000.0, 0.01], &Options::default()).unwrap();
        assert!(rep.stop.converged());
        assert!(
            (rep.params[0] - 1500.0).abs() < 1e-6 && (rep.params[1] - 0.012).abs() < 1e-12,
            "{:?}",
            rep.params
        );
    }

    /// A nearly free parameter whose Gauss-Newton step runs into an infeasible region
    /// drives the damping up; the fit must then go on to the minimum of the others,
    /// not stop there on a step the damping made small.
    #[test]
    fn a_nearly_free_parameter_beside_a_wall_does_not_stop_the_others() {
        let r = |p: &[f64]| {
            if p[2].abs() > 1.0 {
                return Err("p2 beyond its wall".to_string());
            }
            Ok(vec![
                p[0] - 3.0,
                2.0 * (p[1] + 1.0),
                1e-9 * p[2] + 1e-3,
                0.5 * (p[0] - 3.0) + (p[1] + 1.0),
            ])
        };
        let rep = minimise(r, &[0.0, 0.0, 0.5], &[1.0, 1.0, 1.0], &Options::default()).unwrap();
        assert!(rep.stop.converged(), "{:?}", rep.stop);
        assert!(
            (rep.params[0] - 3.0).abs() < 1e-6 && (rep.params[1] + 1.0).abs() < 1e-6,
            "{:?}",
            rep.params
        );
        // the trials past the wall were rejected and counted, with the reason
        assert!(rep.failed_evaluations > 0);
        assert_eq!(rep.last_failure.as_deref(), Some("p2 beyond its wall"));
    }

    #[test]
    fn infeasible_regions_are_refused_and_reported() {
        let r = |p: &[f64]| {
            if p[0] < 0.5 {
                Err("p0 below 0.5".to_string())
            } else {
                Ok(vec![p[0] - 0.6])
            }
        };
        let rep = minimise(r, &[2.0], &[1.0], &Options::default()).unwrap();
        assert!((rep.params[0] - 0.6).abs() < 1e-8);
        assert!(matches!(
            minimise(r, &[0.1], &[1.0], &Options::default()),
            Err(LsqError::BadStart(_))
        ));
    }

    /// A start in a narrow pit of the cost (the residual's trend points to 2, but every
    /// step out of the pit costs more than staying): the steps shrink below the
    /// tolerance rejected, and the fit says it found no descent instead of claiming
    /// convergence at its start.
    #[test]
    fn a_fit_that_never_leaves_its_start_is_not_called_converged() {
        let r = |p: &[f64]| Ok(vec![p[0] - 2.0 + 0.9 * (1.0 - ((p[0] - 1.0).abs() / 1e-3).min(1.0))]);
        let rep = minimise(r, &[1.0], &[1.0], &Options::default()).unwrap();
        assert_eq!(rep.stop, Stop::NoDescent);
        assert!(!rep.stop.converged());
        assert_eq!(rep.params, vec![1.0]);
        assert_eq!(rep.cost, rep.initial_cost);
        // outside the pit the same function is fitted as before
        let rep = minimise(r, &[1.5], &[1.0], &Options::default()).unwrap();
        assert!(rep.stop.converged(), "{:?}", rep.stop);
        assert!((rep.params[0] - 2.0).abs() < 1e-8);
    }

    /// A minimum outside the box is found on its face, the bound held exactly, and the
    /// free parameter still goes to its own minimum there.
    #[test]
    fn a_bounded_fit_stops_on_the_bound_the_minimum_lies_beyond() {
        let r = |p: &[f64]| Ok(vec![p[0] - 5.0, 3.0 * (p[1] - 0.25) + 0.1 * (p[0] - 5.0)]);
        let opts = Options {
            bounds: Some(vec![[0.0, 2.0], [-1.0, 1.0]]),
            ..Options::default()
        };
        let rep = minimise(r, &[1.0, 0.0], &[1.0, 1.0], &opts).unwrap();
        assert!(rep.stop.converged(), "{:?}", rep.stop);
        assert_eq!(rep.params[0], 2.0);
        // 3 (p1 - 0.25) = 0.3 at p0 = 2
        assert!((rep.params[1] - 0.35).abs() < 1e-8, "{:?}", rep.params);
        // a start outside the box is projected first
        let rep = minimise(r, &[9.0, 0.0], &[1.0, 1.0], &opts).unwrap();
        assert_eq!(rep.params[0], 2.0);
    }

    /// Straight-line regression, where the covariance is known in closed form: the
    /// batched, one-sided, fixed-step fit ends with the Jacobian at the solution and
    /// s^2 (X^T X)^-1; every point of a Jacobian comes in one batch.
    #[test]
    fn the_covariance_at_the_solution_is_the_regression_s() {
        let x: Vec<f64> = (0..20).map(|i| i as f64 * 0.5).collect();
        // a line with a deterministic scatter
        let y: Vec<f64> = x
            .iter()
            .enumerate()
            .map(|(i, x)| 1.5 + 0.8 * x + 0.3 * ((i * 7 % 5) as f64 - 2.0))
            .collect();
        let mut batches = Vec::new();
        let residuals = |points: &[Vec<f64>]| {
            batches.push(points.len());
            points
                .iter()
                .map(|p| Ok(x.iter().zip(&y).map(|(x, y)| p[0] + p[1] * x - y).collect()))
                .collect()
        };
        let opts = Options {
            difference_steps: Some(vec![0.01, 0.01]),
            one_sided_differences: true,
            jacobian_at_solution: true,
            ..Options::default()
        };
        let rep = minimise_batched(residuals, &[0.0, 0.0], &[1.0, 1.0], &opts).unwrap();
        assert!(rep.jacobian_at_params);
        assert!(batches.contains(&2), "a Jacobian's two points in one batch: {batches:?}");
        let cov = rep.covariance(1.0).unwrap();
        // closed form
        let n = x.len() as f64;
        let (sx, sxx) = (x.iter().sum::<f64>(), x.iter().map(|v| v * v).sum::<f64>());
        let det = n * sxx - sx * sx;
        let s2 = rep.residuals.iter().map(|r| r * r).sum::<f64>() / (n - 2.0);
        let expected = [[s2 * sxx / det, -s2 * sx / det], [-s2 * sx / det, s2 * n / det]];
        for i in 0..2 {
            for j in 0..2 {
                assert!((cov[(i, j)] - expected[i][j]).abs() < 1e-9 * expected[i][i].abs(), "{cov}");
            }
        }
        // a parameter the residuals do not see has no covariance
        let flat = |p: &[f64]| Ok(vec![p[0] - 1.0, p[0] + 1.0, 2.0 * p[0]]);
        let rep = minimise(
            flat,
            &[0.0, 0.0],
            &[1.0, 1.0],
            &Options {
                jacobian_at_solution: true,
                ..Options::default()
            },
        )
        .unwrap();
        assert!(rep.covariance(1.0).is_none());
    }

    /// A closed-form Jacobian gives the differenced fit's answer in fewer evaluations; one
    /// that cannot be formed (Err) is differenced; one of the wrong shape is an error, not
    /// a silent fall-back to differences.
    #[test]
    fn a_closed_form_jacobian_is_used_and_a_misshapen_one_refused() {
        let r = |p: &[f64]| Ok(vec![10.0 * (p[1] - p[0] * p[0]), 1.0 - p[0]]);
        let exact = |p: &[f64]| Ok(DMatrix::from_row_slice(2, 2, &[-20.0 * p[0], 10.0, -1.0, 0.0]));
        let opts = Options::default();
        let differenced = minimise(r, &[-1.2, 1.0], &[1.0, 1.0], &opts).unwrap();
        let closed = minimise_with_jacobian(r, exact, &[-1.2, 1.0], &[1.0, 1.0], &opts).unwrap();
        for (a, b) in closed.params.iter().zip(&differenced.params) {
            assert!((a - b).abs() < 1e-6 && (a - 1.0).abs() < 1e-6, "{:?}", closed.params);
        }
        assert!(
            closed.evaluations < differenced.evaluations,
            "{} {}",
            closed.evaluations,
            differenced.evaluations
        );
        let unavailable = |_: &[f64]| Err::<DMatrix<f64>, String>("not here".into());
        let fallback = minimise_with_jacobian(r, unavailable, &[-1.2, 1.0], &[1.0, 1.0], &opts).unwrap();
        assert_eq!(fallback.params, differenced.params);
        let misshapen = |_: &[f64]| Ok(DMatrix::zeros(2, 3));
        match minimise_with_jacobian(r, misshapen, &[-1.2, 1.0], &[1.0, 1.0], &opts) {
            Err(LsqError::JacobianShape {
                rows: 2,
                cols: 2,
                got_rows: 2,
                got_cols: 3,
            }) => {}
            other => panic!("expected a shape error, got {:?}", other.map(|r| r.params)),
        }
    }

    #[test]
    fn student_s_t_quantiles_are_the_tabled_ones() {
        // two-sided 95 %: the tables' 12.706, 4.303, 2.776, 2.571, 2.228, 2.042, 1.984
        for (dof, t) in [
            (1, 12.706),
            (2, 4.303),
            (4, 2.776),
            (5, 2.571),
            (10, 2.228),
            (30, 2.042),
            (100, 1.984),
        ] {
            let q = student_t_quantile(0.95, dof);
            assert!((q - t).abs() < 1e-3, "dof {dof}: {q}");
        }
        assert!((student_t_quantile(0.95, 100_000) - 1.95996).abs() < 1e-4);
    }
}
