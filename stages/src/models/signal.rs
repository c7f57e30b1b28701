//! Signal helpers for track channels on an s axis: linear resampling onto a uniform
//! grid, a zero-phase FFT band-pass by wavelength, standard deviation, and the largest
//! isolated peaks.

use crate::math;

/// Linear interpolation of (s, v), s increasing, at each of `at` (clamped at the ends).
pub fn resample_linear(s: &[f64], v: &[f64], at: &[f64]) -> Vec<f64> {
    let n = s.len();
    at.iter()
        .map(|&x| {
            if n == 0 {
                return f64::NAN;
            }
            if x <= s[0] {
                return v[0];
            }
            if x >= s[n - 1] {
                return v[n - 1];
            }
            let i = s.partition_point(|&si| si <= x) - 1;
            let f = (x - s[i]) / (s[i + 1] - s[i]);
            v[i] + f * (v[i + 1] - v[i])
        })
        .collect()
}

/// The uniform grid from the first multiple of `step` at or after `s0` to `s1`.
pub fn grid(s0: f64, s1: f64, step: f64) -> Vec<f64> {
    let first = (s0 / step - 1e-9).ceil() as i64;
    let last = (s1 / step + 1e-9).floor() as i64;
    (first..=last).map(|k| k as f64 * step).collect()
}

/// (sin, cos) of each twiddle's angle.
type Twiddles = std::rc::Rc<[(f64, f64)]>;

/// The twiddles e^(-+2 pi i k / n), k < n/2, of an FFT of size n. Every level's twiddle
/// is one of these: len and n are powers of two, so (2 pi / len) k is (2 pi / n) (k n /
/// len) to the last bit, and the table gives what a sine and cosine per level would.
fn twiddles(n: usize, inverse: bool) -> Twiddles {
    let angle = if inverse { 2.0 } else { -2.0 } * std::f64::consts::PI / n as f64;
    (0..n / 2).map(|k| math::sin_cos(angle * k as f64)).collect()
}

/// Each level's twiddles in the order its butterflies use them: the level of blocks
/// of `len` holds, from `len / 2 - 1` on, the sines and cosines of `twiddles(n)`'s
/// every (n / len)-th entry. Contiguous, so a level's butterflies vectorize; the same
/// values, so the same bytes as reading the shared table with a stride.
struct LevelTwiddles {
    sin: Vec<f64>,
    cos: Vec<f64>,
}

/// The level twiddles of an FFT of size n, kept per thread for the sizes in use: the
/// simulations band-pass four rails of the same length, forward and back, in every run.
fn level_twiddles(n: usize, inverse: bool) -> std::rc::Rc<LevelTwiddles> {
    thread_local! {
        static TABLES: std::cell::RefCell<Vec<(usize, bool, std::rc::Rc<LevelTwiddles>)>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    TABLES.with_borrow_mut(|tables| {
        if let Some((_, _, table)) = tables.iter().find(|(size, inv, _)| *size == n && *inv == inverse) {
            return table.clone();
        }
        let shared = twiddles(n, inverse);
        let (mut sin, mut cos) = (Vec::with_capacity(n), Vec::with_capacity(n));
        let mut len = 2;
        while len <= n {
            for &(s, c) in shared.iter().step_by(n / len).take(len / 2) {
                sin.push(s);
                cos.push(c);
            }
            len <<= 1;
        }
        let table = std::rc::Rc::new(LevelTwiddles { sin, cos });
        // a handful of sizes at most in a process; drop the oldest beyond that
        if tables.len() >= 8 {
            tables.remove(0);
        }
        tables.push((n, inverse, table.clone()));
        table
    })
}

/// One level of butterflies, on blocks of twice the twiddles' length (`HALF` of them
/// when not 0, which unrolls the block).
fn butterflies<const HALF: usize>(re: &mut [f64], im: &mut [f64], (sin, cos): (&[f64], &[f64])) {
    let half = if HALF == 0 { sin.len() } else { HALF };
    for (re_block, im_block) in re.chunks_exact_mut(2 * half).zip(im.chunks_exact_mut(2 * half)) {
        let (re_a, re_b) = re_block.split_at_mut(half);
        let (im_a, im_b) = im_block.split_at_mut(half);
        for k in 0..half {
            let (rb, ib, ws, wc) = (re_b[k], im_b[k], sin[k], cos[k]);
            let (tr, ti) = (rb * wc - ib * ws, rb * ws + ib * wc);
            re_b[k] = re_a[k] - tr;
            im_b[k] = im_a[k] - ti;
            re_a[k] += tr;
            im_a[k] += ti;
        }
    }
}

/// In-place radix-2 FFT; `re.len()` must be a power of two.
fn fft(re: &mut [f64], im: &mut [f64], inverse: bool) {
    let n = re.len();
    let mut j = 0;
    for i in 1..n {
        let mut bit = n >> 1;
        while j & bit != 0 {
            j ^= bit;
            bit >>= 1;
        }
        j |= bit;
        if i < j {
            re.swap(i, j);
            im.swap(i, j);
        }
    }
    let table = level_twiddles(n, inverse);
    let mut len = 2;
    while len <= n {
        // the butterflies of a level are independent, so running them block by block
        // (contiguous memory) gives the same bytes as running them twiddle by twiddle
        let half = len / 2;
        let twiddles = (&table.sin[half - 1..len - 1], &table.cos[half - 1..len - 1]);
        // the first levels' blocks are short: unrolled, their loops cost more than
        // their butterflies
        match half {
            1 => butterflies::<1>(re, im, twiddles),
            2 => butterflies::<2>(re, im, twiddles),
            4 => butterflies::<4>(re, im, twiddles),
            _ => butterflies::<0>(re, im, twiddles),
        }
        len <<= 1;
    }
    if inverse {
        // n is a power of two: times 1/n is over n, to the bit
        let scale = 1.0 / n as f64;
        for k in 0..n {
            re[k] *= scale;
            im[k] *= scale;
        }
    }
}

/// Keeps the wavelengths in [min_wavelength_m, max_wavelength_m] of a signal sampled
/// every `step_m`: mean removed, mirrored at both ends against wrap-around, brick-wall
/// in the frequency domain (zero phase). `f64::INFINITY` as the maximum keeps the
/// long waves (a low-pass by wavelength).
pub fn band_pass(v: &[f64], step_m: f64, min_wavelength_m: f64, max_wavelength_m: f64) -> Vec<f64> {
    let keep_mean = max_wavelength_m.is_infinite();
    spectral_filter(v, step_m, keep_mean, |f, _| {
        let keep = f > 0.0 && f <= 1.0 / min_wavelength_m && f >= 1.0 / max_wavelength_m;
        if keep || (f == 0.0 && keep_mean) {
            1.0
        } else {
            0.0
        }
    })
    .0
}

/// A signal's spectrum scaled by `gain(f, power)`, zero phase: f in cycles per metre,
/// power the periodogram (units of v squared times metres) averaged over +-10 % of f
/// (at least two bins each side). Mean removed and restored where `keep_mean`, the
/// signal mirrored at both ends against wrap-around. Also returns each bin of the
/// spectrum's one side, from f = 0 to the Nyquist frequency: (f, gain); the FFT's
/// length is twice their count less one.
fn spectral_filter(v: &[f64], step_m: f64, keep_mean: bool, gain: impl Fn(f64, f64) -> f64) -> (Vec<f64>, Vec<(f64, f64)>) {
    let n = v.len();
    if n < 2 {
        return (v.to_vec(), Vec::new());
    }
    let mean = v.iter().sum::<f64>() / n as f64;
    let mut mirrored: Vec<f64> = v.iter().map(|x| x - mean).collect();
    mirrored.extend(v.iter().rev().map(|x| x - mean));
    let size = mirrored.len().next_power_of_two();
    let mut re = vec![0.0; size];
    re[..mirrored.len()].copy_from_slice(&mirrored);
    // pad with the mirrored signal continued periodically so the join is smooth
    for k in mirrored.len()..size {
        re[k] = mirrored[k % mirrored.len()];
    }
    let mut im = vec![0.0; size];
    fft(&mut re, &mut im, false);
    let length = size as f64 * step_m;
    // the one-sided periodogram, then its running mean over a relative bandwidth
    let half = size / 2;
    let power: Vec<f64> = (0..=half).map(|k| (re[k] * re[k] + im[k] * im[k]) * step_m / size as f64).collect();
    let mut cumulative = vec![0.0; power.len() + 1];
    for k in 0..power.len() {
        cumulative[k + 1] = cumulative[k] + power[k];
    }
    let smoothed: Vec<f64> = (0..power.len())
        .map(|k| {
            let h = (k / 10).max(2);
            let (lo, hi) = (k.saturating_sub(h), (k + h + 1).min(power.len()));
            (cumulative[hi] - cumulative[lo]) / (hi - lo) as f64
        })
        .collect();
    let mut gains = Vec::with_capacity(half + 1);
    for k in 0..=half {
        let f = k as f64 / length; // cycles per metre
        let g = gain(f, smoothed[k]);
        gains.push((f, g));
        re[k] *= g;
        im[k] *= g;
        if k != 0 && k != half {
            re[size - k] *= g;
            im[size - k] *= g;
        }
    }
    fft(&mut re, &mut im, true);
    let dc = if keep_mean { mean } else { 0.0 };
    (re[..n].iter().map(|x| x + dc).collect(), gains)
}

/// The standard deviation of white noise on a smooth signal sampled at `s` (ascending),
/// from the pseudo-residuals of Gasser, Sroka and Jennen-Steinmetz (1986, "Residual
/// variance and residual pattern in nonlinear regression", Biometrika 73): each point
/// against the line through its neighbours. The median of their squares over that of
/// chi-square with one degree of freedom (0.4549), so that rail joints and the odd
/// gross point do not count as noise. None for fewer than 3 points.
pub fn difference_noise_sd(s: &[f64], x: &[f64]) -> Option<f64> {
    let n = s.len().min(x.len());
    if n < 3 {
        return None;
    }
    let squares: Vec<f64> = (1..n - 1)
        .filter_map(|i| {
            let span = s[i + 1] - s[i - 1];
            if span.is_nan() || span <= 0.0 {
                return None;
            }
            let (a, b) = ((s[i + 1] - s[i]) / span, (s[i] - s[i - 1]) / span);
            let e = a * x[i - 1] + b * x[i + 1] - x[i];
            Some(e * e / (a * a + b * b + 1.0))
        })
        .collect();
    (!squares.is_empty()).then(|| (median(squares) / CHI2_1_MEDIAN).sqrt())
}

/// The median of chi-square with one degree of freedom.
const CHI2_1_MEDIAN: f64 = 0.454_936_423_119_572_8;

/// The minimum mean-square-error estimate of a signal sampled every `step_m` under
/// additive noise of two-sided power density `noise(f)` (v squared times metres, f in
/// cycles per metre; white noise of variance sd^2 on the grid is sd^2 step_m): each
/// frequency scaled by Wiener's gain 1 - noise / power, the measured power averaged
/// over +-10 % of f, clipped to [0, 1]; the mean kept. Returns
/// the estimate and the standard deviation of its remaining error, from the gains
/// (the sum of gain * noise over the spectrum).
pub fn wiener_estimate(v: &[f64], step_m: f64, noise: impl Fn(f64) -> f64) -> (Vec<f64>, f64) {
    let (estimate, gains) = spectral_filter(v, step_m, true, |f, power| {
        if f == 0.0 {
            1.0
        } else if power > 0.0 {
            (1.0 - noise(f) / power).clamp(0.0, 1.0)
        } else {
            0.0
        }
    });
    // Parseval over both sides of the spectrum: every bin but f = 0 and the Nyquist
    // frequency stands for two
    let last = gains.len().saturating_sub(1);
    let size = 2.0 * last as f64;
    let variance: f64 = gains
        .iter()
        .enumerate()
        .map(|(k, (f, g))| {
            let sides = if k == 0 || k == last { 1.0 } else { 2.0 };
            sides * g * noise(*f) / (size * step_m)
        })
        .sum();
    (estimate, variance.sqrt())
}

/// The two-sided power density of white noise of standard deviation `sd` at points
/// `spacing_m` apart, linearly interpolated onto a finer grid: sd^2 spacing times the
/// interpolation's transfer sinc^4 (the triangle's spectrum, squared).
pub fn interpolated_white_noise_density(sd: f64, spacing_m: f64, f: f64) -> f64 {
    let x = std::f64::consts::PI * f * spacing_m;
    let sinc = if x == 0.0 { 1.0 } else { math::sin(x) / x };
    sd * sd * spacing_m * sinc.powi(4)
}

/// The median (NaN of no values).
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        f64::NAN
    } else if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

pub fn std_dev(v: &[f64]) -> f64 {
    let n = v.len().max(1) as f64;
    let mean = v.iter().sum::<f64>() / n;
    (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt()
}

/// The standard error of the mean of a correlated series (samples in time order):
/// the variance of the mean from the autocovariances summed up to Geyer's initial
/// positive sequence (pairs of lags summed while positive and not rising; Geyer 1992,
/// "Practical Markov chain Monte Carlo", Stat. Sci. 7), so that a slowly varying
/// signal is not counted as n independent samples. None for fewer than 4 samples.
pub fn mean_standard_error(x: &[f64]) -> Option<f64> {
    let n = x.len();
    if n < 4 {
        return None;
    }
    let mean = x.iter().sum::<f64>() / n as f64;
    let d: Vec<f64> = x.iter().map(|v| v - mean).collect();
    let gamma = |k: usize| d[..n - k].iter().zip(&d[k..]).map(|(a, b)| a * b).sum::<f64>() / n as f64;
    let g0 = gamma(0);
    if g0 <= 0.0 {
        return Some(0.0);
    }
    let mut sum = 0.0;
    let mut last = f64::INFINITY;
    let mut m = 0;
    while 2 * m + 1 < n {
        let pair = gamma(2 * m) + gamma(2 * m + 1);
        if pair <= 0.0 {
            break;
        }
        let pair = pair.min(last);
        sum += pair;
        last = pair;
        m += 1;
    }
    // sum over lags -inf..inf of the autocovariance, from the pairs
    let long_run = (2.0 * sum - g0).max(g0 / n as f64);
    Some((long_run / n as f64).sqrt())
}

pub fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

/// The `count` largest |v|, each at least `separation_m` from a larger one: (s, v).
pub fn peaks(s: &[f64], v: &[f64], count: usize, separation_m: f64) -> Vec<(f64, f64)> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[b].abs().total_cmp(&v[a].abs()).then(a.cmp(&b)));
    let mut out: Vec<(f64, f64)> = Vec::new();
    for i in order {
        if out.len() == count {
            break;
        }
        if out.iter().all(|(sp, _)| (sp - s[i]).abs() >= separation_m) {
            out.push((s[i], v[i]));
        }
    }
    out
}

#[cfg(test)]
mod tests {

    /// A rail-like channel: a 3 m wave of 1 mm and a 0.6 m wave of 0.3 mm, surveyed every
    /// 50 mm with 0.1 mm of white noise and interpolated onto a 10 mm grid. The noise is
    /// found from the points, and the estimate's error is the remaining error it says.
    #[test]
    fn the_survey_s_noise_is_found_from_its_points_and_filtered_out_of_the_rails() {
        let truth = |s: f64| 1.0 * math::sin(std::f64::consts::TAU * s / 3.0) + 0.3 * math::sin(std::f64::consts::TAU * s / 0.6 + 1.0);
        let points: Vec<f64> = (0..1600).map(|i| i as f64 * 0.05).collect();
        let sd = 0.1;
        let measured: Vec<f64> = points
            .iter()
            .enumerate()
            .map(|(i, s)| truth(*s) + sd * crate::models::ensemble::member_draw("survey", i))
            .collect();
        let found = difference_noise_sd(&points, &measured).unwrap();
        assert!((found / sd - 1.0).abs() < 0.1, "noise {found} against {sd}");
        let grid = super::grid(0.0, 79.95, 0.01);
        let on_grid = resample_linear(&points, &measured, &grid);
        let (estimate, error_sd) = wiener_estimate(&on_grid, 0.01, |f| interpolated_white_noise_density(found, 0.05, f));
        let inner = 100..grid.len() - 100;
        let error = |v: &[f64]| rms(&inner.clone().map(|i| v[i] - truth(grid[i])).collect::<Vec<_>>());
        let (raw, filtered) = (error(&on_grid), error(&estimate));
        assert!(filtered < 0.5 * raw, "error {filtered} mm against the raw {raw} mm");
        assert!((error_sd / filtered - 1.0).abs() < 0.5, "said {error_sd} mm, is {filtered} mm");
        // the signal's waves pass: the 0.6 m wave keeps most of its amplitude
        let short = band_pass(&estimate, 0.01, 0.4, 1.0);
        assert!((rms(&short[inner.clone()]) / (0.3 / 2f64.sqrt()) - 1.0).abs() < 0.15);
    }

    /// An AR(1) series x_k = phi x_(k-1) + e_k: the mean's variance is
    /// sigma_e^2 / (1 - phi)^2 / n for large n; white noise gives sigma / sqrt(n).
    #[test]
    fn the_mean_s_standard_error_counts_the_correlation() {
        let n = 20000;
        let noise: Vec<f64> = (1..=n).map(|k| crate::models::ensemble::member_draw("ar1", k)).collect();
        let white = mean_standard_error(&noise).unwrap();
        assert!((white * (n as f64).sqrt() - 1.0).abs() < 0.1, "{white}");
        let phi = 0.9;
        let mut x = vec![0.0; n];
        for k in 1..n {
            x[k] = phi * x[k - 1] + noise[k];
        }
        let se = mean_standard_error(&x).unwrap();
        let expected = 1.0 / (1.0 - phi) / (n as f64).sqrt();
        assert!((se / expected - 1.0).abs() < 0.25, "{se} against {expected}");
        // a naive sigma / sqrt(n) would be sqrt((1 - phi) / (1 + phi)) = 0.23 of it
        assert!(se > 3.0 * std_dev(&x) / (n as f64).sqrt());
        assert!(mean_standard_error(&x[..3]).is_none());
    }
    use super::*;

    #[test]
    fn band_pass_keeps_the_band_and_removes_the_rest() {
        let step = 0.01;
        let s = grid(0.0, 60.0, step);
        let wave = |l: f64, a: f64| s.iter().map(|x| a * math::sin(std::f64::consts::TAU * x / l)).collect::<Vec<f64>>();
        let (short, mid, long) = (wave(0.12, 1.0), wave(1.0, 2.0), wave(12.0, 3.0));
        let sum: Vec<f64> = (0..s.len()).map(|i| short[i] + mid[i] + long[i]).collect();
        let out = band_pass(&sum, step, 0.3, 2.5);
        // compare away from the ends
        let inner = 500..s.len() - 500;
        let err = rms(&inner.clone().map(|i| out[i] - mid[i]).collect::<Vec<_>>());
        assert!(err < 0.05, "band-pass error {err}");
        let low = band_pass(&sum, step, 0.5, f64::INFINITY);
        let err = rms(&inner.map(|i| low[i] - mid[i] - long[i]).collect::<Vec<_>>());
        assert!(err < 0.05, "low-pass error {err}");
    }

    #[test]
    fn one_twiddle_table_gives_every_level_its_own_sines_to_the_bit() {
        let n = 1 << 12;
        for inverse in [false, true] {
            let table = level_twiddles(n, inverse);
            let mut len = 2;
            while len <= n {
                let angle = if inverse { 2.0 } else { -2.0 } * std::f64::consts::PI / len as f64;
                for k in 0..len / 2 {
                    let own = math::sin_cos(angle * k as f64);
                    let shared = (table.sin[len / 2 - 1 + k], table.cos[len / 2 - 1 + k]);
                    assert_eq!(
                        (own.0.to_bits(), own.1.to_bits()),
                        (shared.0.to_bits(), shared.1.to_bits()),
                        "len {len}, k {k}"
                    );
                }
                len <<= 1;
            }
        }
    }

    #[test]
    fn fft_matches_the_discrete_fourier_transform_and_inverts() {
        let n = 64;
        let re0: Vec<f64> = (0..n).map(|i| ((i * 37 % 11) as f64 - 5.0) * 0.3).collect();
        let im0: Vec<f64> = (0..n).map(|i| ((i * 13 % 7) as f64 - 3.0) * 0.2).collect();
        let (mut re, mut im) = (re0.clone(), im0.clone());
        fft(&mut re, &mut im, false);
        for k in 0..n {
            let (mut sr, mut si) = (0.0, 0.0);
            for j in 0..n {
                let (s, c) = math::sin_cos(-std::f64::consts::TAU * (j * k) as f64 / n as f64);
                sr += re0[j] * c - im0[j] * s;
                si += re0[j] * s + im0[j] * c;
            }
            assert!((re[k] - sr).abs() < 1e-12 && (im[k] - si).abs() < 1e-12, "bin {k}");
        }
        fft(&mut re, &mut im, true);
        for j in 0..n {
            assert!((re[j] - re0[j]).abs() < 1e-14 && (im[j] - im0[j]).abs() < 1e-14, "sample {j}");
        }
    }

    #[test]
    fn resampling_and_peaks() {
        let s = [0.0, 1.0, 2.0];
        let v = [0.0, 10.0, 0.0];
        assert_eq!(resample_linear(&s, &v, &[0.5, 1.5, -1.0, 3.0]), vec![5.0, 5.0, 0.0, 0.0]);
        let s: Vec<f64> = (0..100).map(|i| i as f64 * 0.1).collect();
        let mut v = vec![0.0; 100];
        v[10] = 3.0;
        v[11] = 2.9;
        v[50] = -4.0;
        assert_eq!(peaks(&s, &v, 2, 0.5), vec![(5.0, -4.0), (1.0, 3.0)]);
    }
}
