//! The elementary functions of the stages and the twin, one implementation for every
//! machine: the `libm` crate, Rust's port of musl's libm, compiled into the binary.
//!
//! Why not `f64::sin` and its kin: they call the system's libm, and glibc picks its
//! sin, cos, exp, atan, log and pow at load time by the CPU (FMA variants on AVX2 +
//! FMA machines, SSE2 code otherwise), whose last bits differ. The 3D model is chaotic,
//! so a last bit becomes tenths of a newton in a curve mean. These functions are plain
//! Rust with no runtime dispatch and no FMA on the x86-64 baseline, so the same binary
//! computes the same bits on every x86-64 CPU (stages/src/arithmetic.rs probes them).
//!
//! clippy.toml disallows the `f64` methods in the whole workspace; `sqrt`, `powi`,
//! `abs`, `floor` and the like stay methods: IEEE 754 rounds sqrt exactly, and powi is
//! compiler-rt's loop of multiplications, the same everywhere.
//!
//! The names are Rust's method names (`ln`, `powf`, `sin_cos`), so that `x.ln()` reads
//! `math::ln(x)`.

pub use libm::{asin, atan, atan2, cbrt, cos, exp, hypot, log10, log2, sin, tan, tanh};

/// The natural logarithm (`f64::ln`).
#[inline]
pub fn ln(x: f64) -> f64 {
    libm::log(x)
}

/// x to the power y (`f64::powf`).
#[inline]
pub fn powf(x: f64, y: f64) -> f64 {
    libm::pow(x, y)
}

/// The sine and the cosine at once (`f64::sin_cos`): musl's sincos shares the argument
/// reduction.
#[inline]
pub fn sin_cos(x: f64) -> (f64, f64) {
    libm::sincos(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_functions_agree_with_the_systems_to_a_few_ulps_and_are_exact_where_they_must_be() {
        // correctness against the system's libm (the bits may differ, the values not)
        for i in 0..2000 {
            let x = -30.0 + 0.0301 * i as f64;
            let close = |a: f64, b: f64| (a - b).abs() <= 4.0 * f64::EPSILON * b.abs().max(1e-300);
            #[allow(clippy::disallowed_methods)]
            let reference = [x.sin(), x.cos(), x.atan(), x.tanh(), (x / 8.0).exp(), x.abs().cbrt()];
            let ours = [sin(x), cos(x), atan(x), tanh(x), exp(x / 8.0), cbrt(x.abs())];
            for (k, (a, b)) in ours.iter().zip(reference).enumerate() {
                assert!(close(*a, b), "function {k} at {x}: {a} against {b}");
            }
            let (s, c) = sin_cos(x);
            assert_eq!((s.to_bits(), c.to_bits()), (sin(x).to_bits(), cos(x).to_bits()), "sincos at {x}");
        }
        assert_eq!(sin(0.0), 0.0);
        assert_eq!(cos(0.0), 1.0);
        assert_eq!(ln(1.0), 0.0);
        assert_eq!(powf(2.0, 10.0), 1024.0);
        assert_eq!(hypot(3.0, 4.0), 5.0);
        assert_eq!(atan2(0.0, -1.0), std::f64::consts::PI);
    }
}
