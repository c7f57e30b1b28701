//! The arithmetic of the machine a stage runs on, as a fingerprint for the key's build
//! part: the guard that two machines which share keys compute the same bits.
//!
//! It used to differ by CPU. glibc's libm picks its sin, cos, exp, atan, tanh, log and
//! pow at load time by the CPU (an FMA variant on AVX2 + FMA machines, SSE2 code
//! otherwise), and faer's QR picked its SIMD kernels (with FMA) at run time: the binary
//! run under `qemu-x86_64 -cpu Nehalem` wrote another `geometry_fit`, every table of it
//! different in its last bits. Now the stages and the twin take their elementary
//! functions from math.rs (the libm crate, compiled in), nalgebra runs without
//! matrixmultiply's dispatched kernels, and the fits' QR is plain loops (models/lsq.rs),
//! so one build computes the same bits on every x86-64 level: measured equal natively
//! (AVX-512) and under qemu's Nehalem, Haswell and Skylake-Server (tests/cli.rs).
//!
//! The fingerprint is the hash of what this process computes: every math.rs function
//! the stages call, on fixed arguments across their ranges, a few nalgebra
//! decompositions, and one damped least-squares step of the fits. Machines that agree
//! on all of it share keys; any bit of difference (another target, a path that came to
//! depend on the CPU) separates them. It takes well under a millisecond, once a
//! process.

use crate::math;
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
    // one, the six of the least-squares solve and the decompositions'
    let mut out = Vec::with_capacity(17 * args.len() + 6 + 5 * 64);
    for &a in &args {
        let a = black_box(a);
        let (s, c) = math::sin_cos(a);
        out.extend([
            math::sin(a),
            math::cos(a),
            s,
            c,
            math::tan(a),
            math::atan(a),
            math::atan2(a, 0.7),
            math::tanh(a),
            math::exp(a / 4.0),
        ]);
    }
    for &u in &unit {
        out.push(math::asin(black_box(u)));
    }
    for &p in &positive {
        let p = black_box(p);
        out.extend([
            math::ln(p),
            math::log10(p),
            math::log2(p),
            math::powf(p, 1.37),
            math::powf(p, -0.5),
            math::cbrt(p),
            math::hypot(p, 0.3),
        ]);
    }
    out.extend(least_squares_probe());
    out.extend(decompositions_probe());
    out
}

/// One damped Gauss-Newton step of the fits' Levenberg-Marquardt (models/lsq.rs), its
/// Householder QR, on a fixed 40 x 6 system.
fn least_squares_probe() -> Vec<f64> {
    let (m, n) = (40, 6);
    let jac = nalgebra::DMatrix::<f64>::from_fn(m, n, |i, j| {
        black_box(((i * 7 + j * 13) % 17) as f64 / 17.0 - 0.4 + 0.01 * (i + j) as f64)
    });
    let residual: Vec<f64> = (0..m).map(|i| black_box(math::sin(i as f64 * 0.37))).collect();
    let scale: Vec<f64> = (0..n).map(|j| black_box(1.0 + 0.25 * j as f64)).collect();
    crate::models::lsq::damped_step(&jac, &residual, black_box(1e-3), &scale)
        .map_or_else(|| vec![f64::NAN; n], |step| step.iter().copied().collect())
}

/// The nalgebra decompositions the fits' covariances use (a product of dynamic
/// matrices, Cholesky, the symmetric eigen decomposition, the SVD, the inverse), on a
/// fixed 8 x 8 system: nalgebra takes their square roots and hypot from math.rs's libm
/// (libm-force) and multiplies without matrixmultiply's dispatched kernels.
fn decompositions_probe() -> Vec<f64> {
    let n = 8;
    let a = nalgebra::DMatrix::<f64>::from_fn(n, n, |i, j| {
        black_box(math::sin((i * n + j) as f64 * 0.71) + if i == j { 3.0 } else { 0.0 })
    });
    let spd = a.transpose() * &a;
    let mut out: Vec<f64> = spd.iter().copied().collect();
    if let Some(c) = spd.clone().cholesky() {
        out.extend(c.l().iter().copied());
    }
    out.extend(spd.symmetric_eigen().eigenvalues.iter().copied());
    out.extend(a.clone().svd(false, false).singular_values.iter().copied());
    if let Some(inv) = a.try_inverse() {
        out.extend(inv.iter().copied());
    }
    out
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
        assert_eq!(values[0].to_bits(), math::sin(a).to_bits());
        assert_eq!(values[1].to_bits(), math::cos(a).to_bits());
        // every argument gives distinct sines: the arguments are not all alike
        let sines: std::collections::BTreeSet<u64> = values.iter().step_by(9).take(257).map(|v| v.to_bits()).collect();
        assert_eq!(sines.len(), 257);
    }
}
