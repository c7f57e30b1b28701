//! The wheelset's calibration as the track runs and the bench read it back: the web
//! roughness pattern per degree (roughness.pattern), and the FEM's harmonic
//! coefficients at a contact point (fem_import.coefficients).

use crate::api::{StageError, Table};
use crate::models::forces::HarmonicCoefficients;
use crate::roughness::LASERS;
use crate::table;

/// The smoothed roughness per degree, for each laser.
pub struct Pattern {
    per_degree: [Vec<f64>; 3],
}

impl Pattern {
    /// Linear between degrees, periodic.
    pub fn at(&self, laser: usize, angle_deg: f64) -> f64 {
        let a = angle_deg.rem_euclid(360.0);
        let i = a.floor() as usize % 360;
        let f = a - a.floor();
        let p = &self.per_degree[laser];
        p[i] * (1.0 - f) + p[(i + 1) % 360] * f
    }
}

pub fn read_pattern(t: &Table) -> Result<Pattern, StageError> {
    let angle = table::i64_column(t, "angle_deg")?;
    if angle.len() != 360 || angle.iter().enumerate().any(|(i, a)| *a != i as i64) {
        return Err(StageError::Invalid {
            artifact: t.source.clone(),
            message: "the roughness pattern must give every degree 0..359 in order".into(),
        });
    }
    Ok(Pattern {
        per_degree: [
            table::f64_column(t, &format!("roughness_{}_um", LASERS[0]))?,
            table::f64_column(t, &format!("roughness_{}_um", LASERS[1]))?,
            table::f64_column(t, &format!("roughness_{}_um", LASERS[2]))?,
        ],
    })
}

/// A^Y, A^Z and B^X of harmonics 1 and 2 at one contact point, from fem_import's
/// coefficients table.
pub fn harmonic_coefficients(t: &Table, point: &str) -> Result<HarmonicCoefficients, StageError> {
    let names = table::str_column(t, "contact_point")?;
    let k = table::i64_column(t, "k")?;
    let y = table::f64_column(t, "a_y_ue_per_n")?;
    let z = table::f64_column(t, "a_z_ue_per_n")?;
    let x = table::f64_column(t, "b_x_ue_per_n")?;
    let row = |h: i64| {
        (0..names.len())
            .find(|&r| names[r] == point && k[r] == h)
            .ok_or_else(|| StageError::Invalid {
                artifact: t.source.clone(),
                message: format!("no coefficients of harmonic {h} for the contact point {point}"),
            })
    };
    let (r1, r2) = (row(1)?, row(2)?);
    Ok(HarmonicCoefficients {
        a1_y: y[r1],
        a1_z: z[r1],
        a2_y: y[r2],
        a2_z: z[r2],
        b1_x: x[r1],
        b2_x: x[r2],
    })
}
