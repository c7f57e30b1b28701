//! Ensembles of a simulation (docs/conventions.md, section 8): member 0 is the run as
//! it is; each later member runs on from member 0's state where the stretch its
//! statistics read begins, with the front wheelset set off sideways by a seeded,
//! physically negligible amount. The seed comes from the experiment and the member
//! index, so the same inputs give the same bytes; the members' spread is the chaotic
//! (and integrator) scatter of a statistic, which no single run shows.

use crate::math;

/// The member's perturbation as a multiple of the ensemble's size: a standard normal
/// draw seeded by the experiment's id and the member's index (member 0: none).
pub fn member_draw(experiment: &str, member: usize) -> f64 {
    if member == 0 {
        return 0.0;
    }
    let mut h = blake3::Hasher::new();
    h.update(b"wheelrail ensemble member\0");
    h.update(experiment.as_bytes());
    h.update(b"\0");
    h.update(&(member as u64).to_le_bytes());
    let bytes = h.finalize();
    let seed = u64::from_le_bytes(bytes.as_bytes()[..8].try_into().unwrap_or([0; 8]));
    let mut state = seed;
    // Box-Muller on two uniforms in (0, 1] from splitmix64
    let u1 = uniform_open(&mut state);
    let u2 = uniform_open(&mut state);
    (-2.0 * math::ln(u1)).sqrt() * math::cos(std::f64::consts::TAU * u2)
}

fn uniform_open(state: &mut u64) -> f64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    // 53 random bits, shifted off zero
    ((z >> 11) as f64 + 1.0) / (1u64 << 53) as f64
}

/// A statistic over an ensemble's members: their mean, their standard deviation and
/// the mean's standard error (sd / sqrt(n)); the last two need two members or more.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spread {
    pub mean: f64,
    pub sd: Option<f64>,
    pub se: Option<f64>,
    pub members: usize,
}

impl Spread {
    pub fn of(values: &[f64]) -> Option<Spread> {
        let n = values.len();
        if n == 0 {
            return None;
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let sd = (n >= 2).then(|| (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt());
        Some(Spread {
            mean,
            sd,
            se: sd.map(|s| s / (n as f64).sqrt()),
            members: n,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_seeded_by_experiment_and_member_and_look_standard_normal() {
        assert_eq!(member_draw("exp1", 0), 0.0);
        assert_eq!(member_draw("exp1", 3), member_draw("exp1", 3));
        assert_ne!(member_draw("exp1", 3), member_draw("exp2", 3));
        assert_ne!(member_draw("exp1", 3), member_draw("exp1", 4));
        let draws: Vec<f64> = (1..4001).map(|k| member_draw("exp1", k)).collect();
        let s = Spread::of(&draws).unwrap();
        assert!(s.mean.abs() < 0.06 && (s.sd.unwrap() - 1.0).abs() < 0.05, "{s:?}");
    }

    #[test]
    fn one_member_has_a_mean_and_no_spread() {
        let s = Spread::of(&[2.5]).unwrap();
        assert_eq!((s.mean, s.sd, s.se), (2.5, None, None));
        let s = Spread::of(&[1.0, 3.0]).unwrap();
        assert_eq!(s.mean, 2.0);
        assert!((s.sd.unwrap() - 2f64.sqrt()).abs() < 1e-15);
        assert!((s.se.unwrap() - 1.0).abs() < 1e-15);
        assert!(Spread::of(&[]).is_none());
    }
}
