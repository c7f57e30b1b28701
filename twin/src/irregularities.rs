//! True rail irregularities of the twin's track: a spectral part (a sum of sinusoids
//! with random phases, wavelengths log-uniform between the shortest and longest,
//! amplitude ~ wavelength^exponent, scaled to a target RMS per channel) plus isolated
//! defects at the rail joints. Channels are alignment, vertical profile, gauge and
//! cross level in mm, the rail components follow by Eq. 5.6.

use crate::config::IrregularityConfig;
use crate::rng::Rng;
use stages::math;

/// The four channels on a uniform grid, in mm.
#[derive(Debug, Clone)]
pub struct Irregularities {
    pub s0_m: f64,
    pub step_m: f64,
    pub alignment_mm: Vec<f64>,
    pub vertical_mm: Vec<f64>,
    pub gauge_mm: Vec<f64>,
    pub cross_level_mm: Vec<f64>,
}

/// Values of the four channels at one s, in mm.
#[derive(Debug, Clone, Copy, Default)]
pub struct Sample {
    pub alignment_mm: f64,
    pub vertical_mm: f64,
    pub gauge_mm: f64,
    pub cross_level_mm: f64,
}

fn spectral(rng: &mut Rng, cfg: &IrregularityConfig, s: &[f64], rms_mm: f64) -> Vec<f64> {
    let (lmin, lmax) = (cfg.shortest_wavelength_m, cfg.longest_wavelength_m);
    let comps: Vec<(f64, f64, f64)> = (0..cfg.components)
        .map(|_| {
            let lambda = lmin * math::powf(lmax / lmin, rng.uniform());
            let amp = math::powf(lambda, cfg.amplitude_exponent);
            (std::f64::consts::TAU / lambda, amp, rng.range(0.0, std::f64::consts::TAU))
        })
        .collect();
    let mut v: Vec<f64> = s
        .iter()
        .map(|&x| comps.iter().map(|(k, a, ph)| a * math::sin(k * x + ph)).sum())
        .collect();
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    let rms = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
    let scale = if rms > 0.0 { rms_mm / rms } else { 0.0 };
    for x in &mut v {
        *x = (*x - mean) * scale;
    }
    v
}

impl Irregularities {
    pub fn generate(seed: u64, cfg: &IrregularityConfig, s0_m: f64, s1_m: f64) -> Irregularities {
        let n = ((s1_m - s0_m) / cfg.grid_step_m).round() as usize + 1;
        let s: Vec<f64> = (0..n).map(|i| s0_m + i as f64 * cfg.grid_step_m).collect();
        let mut rng = Rng::fork(seed, "irregularities");
        let mut alignment_mm = spectral(&mut rng, cfg, &s, cfg.alignment_rms_mm);
        let mut vertical_mm = spectral(&mut rng, cfg, &s, cfg.vertical_rms_mm);
        let mut gauge_mm = spectral(&mut rng, cfg, &s, cfg.gauge_rms_mm);
        let mut cross_level_mm = spectral(&mut rng, cfg, &s, cfg.cross_level_rms_mm);
        // rail joints: a dip, a kink, a slight widening, a twist, each of random size
        let mut sj = cfg.joint_first_m;
        while sj < s1_m {
            let dip = cfg.joint_dip_mm * rng.range(0.5, 1.5);
            let kink = cfg.joint_kink_mm * rng.range(-1.0, 1.0);
            let widen = 0.3 * cfg.joint_kink_mm * rng.range(0.0, 1.0);
            let twist = 0.5 * cfg.joint_dip_mm * rng.range(-1.0, 1.0);
            for (i, &x) in s.iter().enumerate() {
                let d = (x - sj) / cfg.joint_width_m;
                if d.abs() < 6.0 {
                    let g = math::exp(-0.5 * d * d);
                    vertical_mm[i] -= dip * g;
                    alignment_mm[i] += kink * g;
                    gauge_mm[i] += widen * g;
                    cross_level_mm[i] += twist * g;
                }
            }
            sj += cfg.joint_spacing_m;
        }
        Irregularities {
            s0_m,
            step_m: cfg.grid_step_m,
            alignment_mm,
            vertical_mm,
            gauge_mm,
            cross_level_mm,
        }
    }

    pub fn s(&self, i: usize) -> f64 {
        self.s0_m + i as f64 * self.step_m
    }

    pub fn len(&self) -> usize {
        self.alignment_mm.len()
    }

    pub fn is_empty(&self) -> bool {
        self.alignment_mm.is_empty()
    }

    /// Linear interpolation at s (clamped to the grid).
    pub fn at(&self, s: f64) -> Sample {
        let u = ((s - self.s0_m) / self.step_m).clamp(0.0, (self.len() - 1) as f64);
        let i = (u.floor() as usize).min(self.len() - 2);
        let f = u - i as f64;
        let lerp = |v: &[f64]| v[i] + f * (v[i + 1] - v[i]);
        Sample {
            alignment_mm: lerp(&self.alignment_mm),
            vertical_mm: lerp(&self.vertical_mm),
            gauge_mm: lerp(&self.gauge_mm),
            cross_level_mm: lerp(&self.cross_level_mm),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channels_have_their_target_rms_and_joint_dips() {
        let cfg = IrregularityConfig {
            joint_dip_mm: 0.0,
            joint_kink_mm: 0.0,
            ..Default::default()
        };
        let irr = Irregularities::generate(1, &cfg, 0.0, 90.0);
        let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
        assert!((rms(&irr.alignment_mm) - 0.8).abs() < 1e-9);
        assert!((rms(&irr.gauge_mm) - 0.3).abs() < 1e-9);
        let with_joints = Irregularities::generate(1, &IrregularityConfig::default(), 0.0, 90.0);
        let i = ((1.5 - 0.0) / cfg.grid_step_m) as usize;
        assert!(with_joints.vertical_mm[i] < irr.vertical_mm[i] - 0.1);
    }
}
