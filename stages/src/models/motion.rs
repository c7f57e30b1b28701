//! The forward motion imposed on the rear wheelset (thesis 5.4: "this velocity is
//! imposed to the rear wheelset, body 1, that powers the vehicle"): a ramped profile or
//! a measured speed history, for either vehicle model.

/// Forward motion imposed on the rear wheelset: ramp up, cruise, ramp down, with
/// constant accelerations, over `distance_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpeedProfile {
    pub cruise_m_s: f64,
    pub ramp_up_m: f64,
    pub ramp_down_m: f64,
    pub distance_m: f64,
}

impl SpeedProfile {
    fn phases(&self) -> (f64, f64, f64, f64, f64) {
        let v = self.cruise_m_s;
        let a_up = v * v / (2.0 * self.ramp_up_m);
        let a_down = v * v / (2.0 * self.ramp_down_m);
        let t_up = v / a_up;
        let cruise = (self.distance_m - self.ramp_up_m - self.ramp_down_m).max(0.0);
        let t_cruise = cruise / v;
        (a_up, a_down, t_up, t_cruise, v / a_down)
    }

    pub fn check(&self) -> Result<(), String> {
        // named as an experiment entry names them (`experiments:` in pipeline.yaml)
        for (key, value) in [
            ("mean_speed_m_s", self.cruise_m_s),
            ("ramp_up_m", self.ramp_up_m),
            ("ramp_down_m", self.ramp_down_m),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(format!("`{key}: {value}` must be a positive number"));
            }
        }
        if !(self.distance_m.is_finite() && self.distance_m > 0.0) {
            return Err(format!(
                "the run's distance comes out as {} m: check the run's start and stop s",
                self.distance_m
            ));
        }
        if self.ramp_up_m + self.ramp_down_m > self.distance_m {
            return Err(format!(
                "`ramp_up_m: {}` and `ramp_down_m: {}` do not fit in the run's {:.3} m",
                self.ramp_up_m, self.ramp_down_m, self.distance_m
            ));
        }
        Ok(())
    }

    pub fn duration_s(&self) -> f64 {
        let (_, _, t_up, t_cruise, t_down) = self.phases();
        t_up + t_cruise + t_down
    }

    /// (sigma, speed, acceleration) at time t.
    pub fn at(&self, t: f64) -> (f64, f64, f64) {
        let (a_up, a_down, t_up, t_cruise, t_down) = self.phases();
        let v = self.cruise_m_s;
        if t <= 0.0 {
            (0.0, 0.0, 0.0)
        } else if t < t_up {
            (0.5 * a_up * t * t, a_up * t, a_up)
        } else if t < t_up + t_cruise {
            (self.ramp_up_m + v * (t - t_up), v, 0.0)
        } else if t < t_up + t_cruise + t_down {
            let u = t - t_up - t_cruise;
            (
                self.distance_m - self.ramp_down_m + v * u - 0.5 * a_down * u * u,
                v - a_down * u,
                -a_down,
            )
        } else {
            (self.distance_m, 0.0, 0.0)
        }
    }
}

/// The forward motion imposed on the rear wheelset: a ramped profile, or a measured
/// one (a run's odometry, or the twin's driven run).
#[derive(Debug, Clone, PartialEq)]
pub enum Motion {
    Ramped(SpeedProfile),
    Measured(std::sync::Arc<MeasuredSpeed>),
}

impl From<SpeedProfile> for Motion {
    fn from(p: SpeedProfile) -> Motion {
        Motion::Ramped(p)
    }
}

impl Motion {
    pub fn duration_s(&self) -> f64 {
        match self {
            Motion::Ramped(p) => p.duration_s(),
            Motion::Measured(m) => m.duration_s(),
        }
    }

    /// (sigma, speed, acceleration) at time t.
    pub fn at(&self, t: f64) -> (f64, f64, f64) {
        match self {
            Motion::Ramped(p) => p.at(t),
            Motion::Measured(m) => m.at(t),
        }
    }
}

/// A speed history on a uniform time grid from t = 0: the speed runs linearly between
/// samples, so the acceleration is constant on each step and the distance is its exact
/// integral (a continuous, consistent sigma, v, a for the integrator).
#[derive(Debug, Clone, PartialEq)]
pub struct MeasuredSpeed {
    step_s: f64,
    speed_m_s: Vec<f64>,
    /// Distance at each sample, the integral of the speed.
    sigma_m: Vec<f64>,
}

impl MeasuredSpeed {
    /// From speeds (>= 0) every `step_s`; refuses a history that is too short, has a
    /// bad step or a negative or non-finite speed, naming the sample.
    pub fn new(step_s: f64, speed_m_s: Vec<f64>) -> Result<MeasuredSpeed, String> {
        if !(step_s.is_finite() && step_s > 0.0) {
            return Err(format!("time step {step_s} s must be positive"));
        }
        if speed_m_s.len() < 2 {
            return Err("a speed history needs at least two samples".into());
        }
        if let Some(i) = speed_m_s.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err(format!(
                "speed sample {i} is {} m/s: it must be finite and not negative",
                speed_m_s[i]
            ));
        }
        let mut sigma_m = Vec::with_capacity(speed_m_s.len());
        let mut sigma = 0.0;
        sigma_m.push(0.0);
        for w in speed_m_s.windows(2) {
            sigma += 0.5 * (w[0] + w[1]) * step_s;
            sigma_m.push(sigma);
        }
        Ok(MeasuredSpeed {
            step_s,
            speed_m_s,
            sigma_m,
        })
    }

    pub fn duration_s(&self) -> f64 {
        (self.speed_m_s.len() - 1) as f64 * self.step_s
    }

    pub fn distance_m(&self) -> f64 {
        self.sigma_m[self.sigma_m.len() - 1]
    }

    /// The part of the history between the samples where the distance first reaches
    /// `from_m` and `to_m` (clamped to the history), as a history of its own from
    /// t = 0, with the distance run before it: a run simulated over a stretch only.
    /// None where the stretch holds fewer than two samples.
    pub fn window(&self, from_m: f64, to_m: f64) -> Option<(MeasuredSpeed, f64)> {
        let last = self.sigma_m.len() - 1;
        let first = self.sigma_m.partition_point(|&x| x < from_m).min(last);
        let end = self.sigma_m.partition_point(|&x| x < to_m).min(last);
        if end < first + 1 {
            return None;
        }
        let part = MeasuredSpeed::new(self.step_s, self.speed_m_s[first..=end].to_vec()).ok()?;
        Some((part, self.sigma_m[first]))
    }

    /// A ramped profile sampled every `step_s`, as a history.
    pub fn sampled(profile: &SpeedProfile, step_s: f64) -> Result<MeasuredSpeed, String> {
        let n = (profile.duration_s() / step_s).ceil() as usize + 1;
        MeasuredSpeed::new(step_s, (0..n).map(|i| profile.at(i as f64 * step_s).1.max(0.0)).collect())
    }

    pub fn at(&self, t: f64) -> (f64, f64, f64) {
        let last = self.speed_m_s.len() - 1;
        if t <= 0.0 {
            return (0.0, self.speed_m_s[0], 0.0);
        }
        let u = t / self.step_s;
        if u >= last as f64 {
            return (self.sigma_m[last], self.speed_m_s[last], 0.0);
        }
        let i = u.floor() as usize;
        let tau = t - i as f64 * self.step_s;
        let (v0, v1) = (self.speed_m_s[i], self.speed_m_s[i + 1]);
        let a = (v1 - v0) / self.step_s;
        (self.sigma_m[i] + v0 * tau + 0.5 * a * tau * tau, v0 + a * tau, a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math;

    #[test]
    fn a_window_of_a_history_runs_on_from_where_it_starts() {
        let speed: Vec<f64> = (0..1000).map(|i| 1.0 + 0.5 * math::sin(i as f64 * 0.01)).collect();
        let full = MeasuredSpeed::new(0.01, speed).unwrap();
        let (part, before) = full.window(2.0, 5.0).unwrap();
        assert!((2.0..2.0 + 0.02).contains(&before), "{before}");
        // the same motion, shifted by the samples cut off
        let first = (0..1000).find(|&i| full.at(i as f64 * 0.01).0 >= 2.0).unwrap();
        for k in [0usize, 13, 150] {
            let (a, b) = (full.at((first + k) as f64 * 0.01), part.at(k as f64 * 0.01));
            assert!((a.0 - before - b.0).abs() < 1e-12 && (a.1 - b.1).abs() < 1e-12, "{a:?} {b:?}");
        }
        assert!(before + part.distance_m() >= 5.0 && before + part.distance_m() < 5.03);
        assert!(full.window(20.0, 30.0).is_none(), "past the end");
        let ramp = SpeedProfile {
            cruise_m_s: 2.0,
            ramp_up_m: 1.0,
            ramp_down_m: 1.0,
            distance_m: 10.0,
        };
        let sampled = MeasuredSpeed::sampled(&ramp, 1e-3).unwrap();
        assert!((sampled.distance_m() - 10.0).abs() < 1e-3, "{}", sampled.distance_m());
    }
}
