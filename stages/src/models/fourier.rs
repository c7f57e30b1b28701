//! Fourier series of periodic functions sampled on a uniform grid over one turn: the
//! influence functions of the wheel (Eq. 3.5) and the roughness patterns (thesis 4.4).
//! On a complete uniform grid the projection onto cos(k theta), sin(k theta) is the
//! least-squares fit, and harmonics up to N/2 are orthogonal.

use crate::math;

/// f(theta) = sum_k cos[k] cos(k theta) + sin[k] sin(k theta), k from 0.
#[derive(Debug, Clone, PartialEq)]
pub struct PeriodicSeries {
    pub cos: Vec<f64>,
    pub sin: Vec<f64>,
}

impl PeriodicSeries {
    /// Fits harmonics 0..=n to `values` at theta_i = 2 pi i / N (N = values.len()).
    /// Harmonics above N/2 are not resolved and are clamped to N/2.
    pub fn fit_uniform(values: &[f64], n: usize) -> PeriodicSeries {
        let len = values.len();
        let n = n.min(len / 2);
        let mut cos = vec![0.0; n + 1];
        let mut sin = vec![0.0; n + 1];
        if len == 0 {
            return PeriodicSeries { cos, sin };
        }
        for k in 0..=n {
            let (mut c, mut s) = (0.0, 0.0);
            for (i, v) in values.iter().enumerate() {
                // reduce k i mod N first so the angle stays exact for large k
                let theta = std::f64::consts::TAU * ((k * i) % len) as f64 / len as f64;
                let (sn, cs) = math::sin_cos(theta);
                c += v * cs;
                s += v * sn;
            }
            // the mean and the Nyquist term have half the weight of the others
            let w = if k == 0 || 2 * k == len {
                1.0 / len as f64
            } else {
                2.0 / len as f64
            };
            cos[k] = c * w;
            sin[k] = s * w;
        }
        sin[0] = 0.0;
        PeriodicSeries { cos, sin }
    }

    pub fn eval(&self, theta_rad: f64) -> f64 {
        self.cos
            .iter()
            .zip(&self.sin)
            .enumerate()
            .map(|(k, (c, s))| {
                let (sn, cs) = math::sin_cos(k as f64 * theta_rad);
                c * cs + s * sn
            })
            .sum()
    }

    /// RMS of the cosine and of the sine parts (the mean counted with the cosines).
    pub fn even_odd_rms(&self) -> (f64, f64) {
        let even = self.cos[0].powi(2) + self.cos.iter().skip(1).map(|c| 0.5 * c * c).sum::<f64>();
        let odd = self.sin.iter().skip(1).map(|s| 0.5 * s * s).sum::<f64>();
        (even.sqrt(), odd.sqrt())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_the_harmonics_of_a_sampled_function() {
        let f = |t: f64| 1.5 + 2.0 * math::cos(t) - 0.7 * math::sin(3.0 * t) + 0.01 * math::cos(12.0 * t);
        let values: Vec<f64> = (0..360).map(|d| f((d as f64).to_radians())).collect();
        let s = PeriodicSeries::fit_uniform(&values, 6);
        assert!((s.cos[0] - 1.5).abs() < 1e-12 && (s.cos[1] - 2.0).abs() < 1e-12 && (s.sin[3] + 0.7).abs() < 1e-12);
        // harmonic 12 is left out of a fit to 6 and does not leak into it
        assert!(s.cos[2].abs() < 1e-12 && s.cos[6].abs() < 1e-12);
        assert!((s.eval(0.3) - (f(0.3) - 0.01 * math::cos(3.6f64))).abs() < 1e-12);
        let (even, odd) = s.even_odd_rms();
        assert!((odd - 0.7 / 2f64.sqrt()).abs() < 1e-12 && even > 1.5);
    }
}
