//! The arithmetic of the machine a stage runs on, as a fingerprint for the key's build
//! part. The same binary does not compute the same bits everywhere: the system's libm
//! (glibc) picks its sin, cos, exp, atan, tanh, log and pow at load time by the CPU
//! (an FMA variant on AVX2 + FMA machines, SSE2 code otherwise), and faer's QR picks
//! its SIMD kernels (with FMA) at run time. Measured: the binary run under
//! `qemu-x86_64 -cpu Nehalem` (no AVX, no FMA) wrote another `geometry_fit` than on
//! this machine, every table of it different in its last bits. So a key that named
//! only the crates and the compiler would hand one machine's results out as another's,
//! and a re-derivation on the other would not reproduce them.
//!
//! The fingerprint is the hash of what this process computes: every libm function the
//! stages call, on fixed arguments across their ranges, and one damped least-squares
//! step of the fits, which faer's QR solves. Machines that agree on all of it share
//! keys; any bit of difference separates them. It takes well under a millisecond, once
//! a process.

use std::hint::black_box;

/// Blake3 hex of the probes' bits, computed once a process.
pub fn fingerprint() -> &'static str {
    static FINGERPRINT: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    FINGERPRINT.get_or_init(|| digest_of(&probe_values()))
}

/// The digest of a list of values, bit for bit (-0.0 and 0.0, and every NaN payload,
/// are different values here).
fn digest_of(values: &[f64]) -> String {
    let mut hasher = blake3::Hasher::new();
    hasher.update(b"wheelrail-arithmetic-v1\0");
    for v in values {
        hasher.update(&v.to_bits().to_le_bytes());
    }
    hasher.finalize().to_hex().to_string()
}

/// The probes' results, in a fixed order. Arguments pass through `black_box`, so that
/// no call is folded by the compiler (that would use the building machine's libm).
fn probe_values() -> Vec<f64> {
    // 257 arguments from -40 to 40, irregularly spaced so that they are not round
    // numbers (where every libm is exact), and their magnitudes for the one-sided ones
    let args: Vec<f64> = (0..257)
        .map(|i| -40.0 + 80.0 * (i as f64 / 256.0).powi(3) + 1e-3 * (i as f64).sqrt())
        .collect();
    let unit: Vec<f64> = args.iter().map(|a| (a / 40.0).clamp(-1.0, 1.0) * 0.999).collect();
    let positive: Vec<f64> = args.iter().map(|a| a.abs() + 1e-3).collect();
    // nine results of each argument, one of each unit value, seven of each positive
    // one, and the six of the least-squares solve
    let mut out = Vec::with_capacity(17 * args.len() + 6);
    for &a in &args {
        let a = black_box(a);
        let (s, c) = a.sin_cos();
        out.extend([a.sin(), a.cos(), s, c, a.tan(), a.atan(), a.atan2(0.7), a.tanh(), (a / 4.0).exp()]);
    }
    for &u in &unit {
        out.push(black_box(u).asin());
    }
    for &p in &positive {
        let p = black_box(p);
        out.extend([p.ln(), p.log10(), p.log2(), p.powf(1.37), p.powf(-0.5), p.cbrt(), p.hypot(0.3)]);
    }
    out.extend(least_squares_probe());
    out
}

/// One damped Gauss-Newton step of the fits' Levenberg-Marquardt (models/lsq.rs), the
/// call that reaches faer's QR, on a fixed 40 x 6 system.
fn least_squares_probe() -> Vec<f64> {
    let (m, n) = (40, 6);
    let jac = nalgebra::DMatrix::<f64>::from_fn(m, n, |i, j| {
        black_box(((i * 7 + j * 13) % 17) as f64 / 17.0 - 0.4 + 0.01 * (i + j) as f64)
    });
    let residual: Vec<f64> = (0..m).map(|i| black_box((i as f64 * 0.37).sin())).collect();
    let scale: Vec<f64> = (0..n).map(|j| black_box(1.0 + 0.25 * j as f64)).collect();
    crate::models::lsq::damped_step(&jac, &residual, black_box(1e-3), &scale)
        .map_or_else(|| vec![f64::NAN; n], |step| step.iter().copied().collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fingerprint_is_stable_within_a_process_and_covers_every_bit_of_every_probe() {
        let values = probe_values();
        assert_eq!(digest_of(&values), fingerprint());
        assert_eq!(probe_values().len(), values.len());
        // the least-squares step solved (a NaN would mean the probe tested nothing)
        assert!(values.iter().all(|v| v.is_finite()), "a probe is not finite");
        // one ulp of any one value, and the sign of a zero, give another fingerprint
        for k in [0, values.len() / 2, values.len() - 1] {
            let mut moved = values.clone();
            moved[k] = f64::from_bits(moved[k].to_bits() ^ 1);
            assert_ne!(digest_of(&moved), digest_of(&values), "value {k}");
        }
        assert_ne!(digest_of(&[0.0]), digest_of(&[-0.0]));
    }

    #[test]
    fn the_probes_are_the_functions_results_not_constants() {
        let values = probe_values();
        // the first argument's sine and cosine, as this machine computes them
        let a = -40.0 + 80.0 * 0.0f64.powi(3);
        assert_eq!(values[0].to_bits(), a.sin().to_bits());
        assert_eq!(values[1].to_bits(), a.cos().to_bits());
        // every argument gives distinct sines: the arguments are not all alike
        let sines: std::collections::BTreeSet<u64> = values.iter().step_by(9).take(257).map(|v| v.to_bits()).collect();
        assert_eq!(sines.len(), 257);
    }
}
