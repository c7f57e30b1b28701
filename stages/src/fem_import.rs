//! Stage `fem_import` (thesis 3.2.3-3.2.4, 4.2; docs/conventions.md): the wheel's FEM export
//! read into what the force estimators need.
//! - strain influence functions per contact point, one row per degree of the angle to
//!   the load line: Fourier coefficients A_k^Y, A_k^Z (cosine) and B_k^X (sine) for
//!   k = 0..n (Eq. 3.5), after checking the symmetry the method assumes (A even, B odd);
//! - the web deflection along the laser line per unit Fy, normalised to v = 1 at the
//!   contact point (Eq. 4.1), and per unit Fz (the contact-point effect);
//! - the lateral stiffness K_FEM (Eq. 4.3), checked against the deflection table;
//! - the separation of Eq. 3.43's two columns: how well the bridges can tell Fy from Fz.

use serde::{Deserialize, Serialize};

use crate::api::{ColumnDecl, InputDecl, Inputs, OutputDecl, Stage, StageError, StageOutput, Table};
use crate::models::forces::{self, HarmonicCoefficients};
use crate::models::fourier::PeriodicSeries;
use crate::table::{self, f64s, i64s, strs};

pub struct FemImport;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// Highest harmonic kept (the estimators use 1 and 2; more serve the bench checks).
    pub harmonics: usize,
    /// Largest admissible odd part of A^Y, A^Z (even part of B^X), as a fraction of
    /// the function's RMS.
    pub symmetry_tolerance: f64,
    /// The stiffness file and 1 / deflection at the contact point may differ by this.
    pub stiffness_tolerance: f64,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            harmonics: 8,
            symmetry_tolerance: 0.005,
            stiffness_tolerance: 0.01,
        }
    }
}

const COEFFICIENT_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "contact_point",
        doc: "P1, P2, P3 across the tread",
    },
    ColumnDecl {
        name: "k",
        doc: "harmonic",
    },
    ColumnDecl {
        name: "a_y_ue_per_n",
        doc: "A_k^Y, cosine amplitude of the strain per unit lateral force",
    },
    ColumnDecl {
        name: "a_z_ue_per_n",
        doc: "A_k^Z, per unit vertical force",
    },
    ColumnDecl {
        name: "b_x_ue_per_n",
        doc: "B_k^X, sine amplitude per unit longitudinal force",
    },
];
const FIT_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "contact_point",
        doc: "P1, P2 or P3 across the tread (thesis 3.2.4)",
    },
    ColumnDecl {
        name: "load",
        doc: "fx, fy or fz",
    },
    ColumnDecl {
        name: "peak_ue_per_n",
        doc: "largest |strain| over the turn",
    },
    ColumnDecl {
        name: "symmetry_defect",
        doc: "the part of the wrong parity over the function's RMS",
    },
    ColumnDecl {
        name: "truncation_rms_ue_per_n",
        doc: "RMS of the table minus the series cut at n",
    },
];
const SHAPE_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "contact_point",
        doc: "P1, P2 or P3 across the tread (thesis 3.2.4)",
    },
    ColumnDecl {
        name: "position_m",
        doc: "along the laser line through the axle, > 0 towards the contact point",
    },
    ColumnDecl {
        name: "shape_v",
        doc: "v(r): deflection per unit Fy over that at the contact point",
    },
    ColumnDecl {
        name: "deflection_fy_um_per_n",
        doc: "as exported",
    },
    ColumnDecl {
        name: "deflection_fz_um_per_n",
        doc: "as exported",
    },
];
const POINT_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "contact_point",
        doc: "P1, P2 or P3 across the tread (thesis 3.2.4)",
    },
    ColumnDecl {
        name: "contact_position_m",
        doc: "where v = 1",
    },
    ColumnDecl {
        name: "k_fem_n_per_m",
        doc: "lateral stiffness K_FEM",
    },
    ColumnDecl {
        name: "stiffness_mismatch",
        doc: "K_FEM times the deflection at the contact point, minus 1",
    },
    ColumnDecl {
        name: "eq_3_43_separation",
        doc: "|det| / (|A1Y A2Z| + |A1Z A2Y|): 1 separable, 0 singular",
    },
    ColumnDecl {
        name: "a1_z_over_a1_y",
        doc: "how much less the bridges see Fz than Fy",
    },
];

impl Stage for FemImport {
    const KIND: &'static str = "fem_import";
    const DOC: &'static str = "FEM influence tables to Fourier coefficients, deflection shape and K_FEM";
    const MODULE: &'static str = "fem_import.rs";
    const INPUTS: &'static [InputDecl] = &[
        InputDecl {
            slot: "strain",
            many: false,
            optional: false,
            doc: "strain per unit load per degree and contact point",
        },
        InputDecl {
            slot: "deflection",
            many: false,
            optional: false,
            doc: "web deflection along the laser line per unit load",
        },
        InputDecl {
            slot: "stiffness",
            many: false,
            optional: false,
            doc: "lateral stiffness per contact point",
        },
    ];
    const OUTPUTS: &'static [OutputDecl] = &[
        OutputDecl {
            name: "coefficients",
            doc: "Fourier coefficients of the influence functions",
            columns: COEFFICIENT_COLUMNS,
        },
        OutputDecl {
            name: "fit",
            doc: "symmetry and truncation of every influence function",
            columns: FIT_COLUMNS,
        },
        OutputDecl {
            name: "shape",
            doc: "deflection shape v(r) along the laser line",
            columns: SHAPE_COLUMNS,
        },
        OutputDecl {
            name: "points",
            doc: "per contact point: K_FEM and the conditioning of Eq. 3.43",
            columns: POINT_COLUMNS,
        },
    ];
    type Params = Params;

    fn run(params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        if params.harmonics < 2 {
            return Err(StageError::Invalid {
                artifact: "params of fem_import".into(),
                message: "`harmonics` must be at least 2: Eq. 3.43 needs the first and second".into(),
            });
        }
        let strain = inputs.one("strain")?;
        let influence = read_influence(strain)?;
        let mut out = StageOutput::default();
        let n = params.harmonics;

        let (mut c_point, mut c_k, mut c_y, mut c_z, mut c_x) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut f_point, mut f_load, mut f_peak, mut f_sym, mut f_trunc) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut coefficients = Vec::new();
        for p in &influence {
            let mut series = Vec::new();
            for (load, values, parity_even) in [("fx", &p.fx, false), ("fy", &p.fy, true), ("fz", &p.fz, true)] {
                let full = PeriodicSeries::fit_uniform(values, values.len() / 2);
                let (even, odd) = full.even_odd_rms();
                let total = (even * even + odd * odd).sqrt();
                let defect = if total > 0.0 {
                    if parity_even {
                        odd / total
                    } else {
                        even / total
                    }
                } else {
                    0.0
                };
                if defect > params.symmetry_tolerance {
                    return Err(StageError::Invalid {
                        artifact: strain.source.clone(),
                        message: format!(
                            "strain_{load}_ue_per_n of {} is not {} about the load line: the {} part is {:.2} % of it (tolerance {:.2} %); \
                             the harmonic method assumes A^Y, A^Z even and B^X odd (Eq. 3.5)",
                            p.name,
                            if parity_even { "even" } else { "odd" },
                            if parity_even { "odd" } else { "even" },
                            100.0 * defect,
                            100.0 * params.symmetry_tolerance
                        ),
                    });
                }
                let cut = PeriodicSeries::fit_uniform(values, n);
                let kept = PeriodicSeries {
                    cos: if parity_even { cut.cos.clone() } else { vec![0.0; cut.cos.len()] },
                    sin: if parity_even { vec![0.0; cut.sin.len()] } else { cut.sin.clone() },
                };
                let residual: Vec<f64> = values
                    .iter()
                    .enumerate()
                    .map(|(i, v)| v - kept.eval(std::f64::consts::TAU * i as f64 / values.len() as f64))
                    .collect();
                f_point.push(p.name.clone());
                f_load.push(load.to_owned());
                f_peak.push(values.iter().fold(0.0f64, |m, v| m.max(v.abs())));
                f_sym.push(defect);
                f_trunc.push(crate::models::signal::rms(&residual));
                series.push(kept);
            }
            let [x, y, z] = [&series[0], &series[1], &series[2]];
            for k in 0..=n.min(y.cos.len() - 1) {
                c_point.push(p.name.clone());
                c_k.push(k as i64);
                c_y.push(y.cos[k]);
                c_z.push(z.cos[k]);
                c_x.push(x.sin[k]);
            }
            coefficients.push((
                p.name.clone(),
                HarmonicCoefficients {
                    a1_y: y.cos[1],
                    a1_z: z.cos[1],
                    a2_y: y.cos[2],
                    a2_z: z.cos[2],
                    b1_x: x.sin[1],
                    b2_x: x.sin[2],
                },
            ));
        }
        out.tables.insert(
            "coefficients".into(),
            table::frame(vec![
                strs("contact_point", c_point),
                i64s("k", c_k),
                f64s("a_y_ue_per_n", c_y),
                f64s("a_z_ue_per_n", c_z),
                f64s("b_x_ue_per_n", c_x),
            ])?,
        );
        out.tables.insert(
            "fit".into(),
            table::frame(vec![
                strs("contact_point", f_point),
                strs("load", f_load),
                f64s("peak_ue_per_n", f_peak),
                f64s("symmetry_defect", f_sym),
                f64s("truncation_rms_ue_per_n", f_trunc),
            ])?,
        );

        // stiffness and the deflection shape
        let stiff = inputs.one("stiffness")?;
        table::require_rows(stiff, 1)?;
        let s_point = table::str_column(stiff, "contact_point")?;
        let s_pos = table::f64_column(stiff, "contact_position_m")?;
        let s_k = table::f64_column(stiff, "stiffness_n_per_um")?;
        table::require_magnitude(stiff, "contact_position_m", &s_pos, 1.0, "m")?;
        if let Some(row) = s_k.iter().position(|k| *k <= 0.0) {
            return Err(table::bad(stiff, "stiffness_n_per_um", row, "a stiffness must be positive"));
        }
        let defl = inputs.one("deflection")?;
        table::require_rows(defl, 3)?;
        let d_point = table::str_column(defl, "contact_point")?;
        let d_pos = table::f64_column(defl, "position_m")?;
        let d_y = table::f64_column(defl, "deflection_fy_um_per_n")?;
        let d_z = table::f64_column(defl, "deflection_fz_um_per_n")?;
        let (mut sh_point, mut sh_pos, mut sh_v, mut sh_y, mut sh_z) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut p_point, mut p_pos, mut p_k, mut p_mis, mut p_sep, mut p_ratio) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (name, c) in &coefficients {
            let Some(srow) = s_point.iter().position(|p| p == name) else {
                return Err(StageError::Invalid {
                    artifact: stiff.source.clone(),
                    message: format!("no stiffness for contact point {name}, which the strain table has"),
                });
            };
            let rows: Vec<usize> = (0..d_point.len()).filter(|&r| &d_point[r] == name).collect();
            if rows.len() < 3 {
                return Err(StageError::Invalid {
                    artifact: defl.source.clone(),
                    message: format!(
                        "contact point {name} has {} rows along the laser line, at least 3 needed",
                        rows.len()
                    ),
                });
            }
            let pos: Vec<f64> = rows.iter().map(|&r| d_pos[r]).collect();
            if let Some(i) = pos.windows(2).position(|w| w[1] <= w[0]) {
                return Err(table::bad(
                    defl,
                    "position_m",
                    rows[i + 1],
                    "positions must increase within a contact point",
                ));
            }
            let fy: Vec<f64> = rows.iter().map(|&r| d_y[r]).collect();
            let contact = s_pos[srow];
            if contact < pos[0] || contact > pos[pos.len() - 1] {
                return Err(table::bad(
                    stiff,
                    "contact_position_m",
                    srow,
                    &format!(
                        "{contact} m is outside the deflection table of {name} ({} .. {} m)",
                        pos[0],
                        pos[pos.len() - 1]
                    ),
                ));
            }
            let at_contact = crate::models::signal::resample_linear(&pos, &fy, &[contact])[0];
            if at_contact.abs() < 1e-300 {
                return Err(table::bad(
                    defl,
                    "deflection_fy_um_per_n",
                    rows[0],
                    "no deflection at the contact point",
                ));
            }
            for &r in &rows {
                sh_point.push(name.clone());
                sh_pos.push(d_pos[r]);
                sh_v.push(d_y[r] / at_contact);
                sh_y.push(d_y[r]);
                sh_z.push(d_z[r]);
            }
            let k = s_k[srow] * 1e6;
            let mismatch = k * at_contact * 1e-6 - 1.0;
            if mismatch.abs() > params.stiffness_tolerance {
                return Err(table::bad(
                    stiff,
                    "stiffness_n_per_um",
                    srow,
                    &format!(
                        "{name}: {} N/um disagrees with the deflection table's {:.4} um/N at the contact point by {:.2} %",
                        s_k[srow],
                        at_contact,
                        100.0 * mismatch
                    ),
                ));
            }
            p_point.push(name.clone());
            p_pos.push(contact);
            p_k.push(k);
            p_mis.push(mismatch);
            p_sep.push(forces::eq_3_43_separation(c));
            p_ratio.push(c.a1_z / c.a1_y);
        }
        out.summary.push(format!(
            "{} contact points, harmonics 0..{n}; K_FEM {:.3} N/um; Eq. 3.43 separation {}",
            p_point.len(),
            p_k.first().copied().unwrap_or(f64::NAN) * 1e-6,
            p_point
                .iter()
                .zip(&p_sep)
                .map(|(p, s)| format!("{p} {s:.1e}"))
                .collect::<Vec<_>>()
                .join(", ")
        ));
        out.tables.insert(
            "shape".into(),
            table::frame(vec![
                strs("contact_point", sh_point),
                f64s("position_m", sh_pos),
                f64s("shape_v", sh_v),
                f64s("deflection_fy_um_per_n", sh_y),
                f64s("deflection_fz_um_per_n", sh_z),
            ])?,
        );
        out.tables.insert(
            "points".into(),
            table::frame(vec![
                strs("contact_point", p_point),
                f64s("contact_position_m", p_pos),
                f64s("k_fem_n_per_m", p_k),
                f64s("stiffness_mismatch", p_mis),
                f64s("eq_3_43_separation", p_sep),
                f64s("a1_z_over_a1_y", p_ratio),
            ])?,
        );
        Ok(out)
    }
}

struct PointInfluence {
    name: String,
    fx: Vec<f64>,
    fy: Vec<f64>,
    fz: Vec<f64>,
}

/// The strain table, one contact point after another, each with every degree 0..359.
fn read_influence(t: &Table) -> Result<Vec<PointInfluence>, StageError> {
    table::require_rows(t, 1)?;
    let point = table::str_column(t, "contact_point")?;
    let angle = table::i64_column(t, "angle_deg")?;
    let fx = table::f64_column(t, "strain_fx_ue_per_n")?;
    let fy = table::f64_column(t, "strain_fy_ue_per_n")?;
    let fz = table::f64_column(t, "strain_fz_ue_per_n")?;
    let mut out = Vec::new();
    for (name, rows) in table::group_rows(&point) {
        if let Some(w) = rows.windows(2).find(|w| w[1] != w[0] + 1) {
            return Err(table::bad(
                t,
                "contact_point",
                w[1],
                &format!("the rows of {name} are not contiguous: each contact point's degrees must follow one another"),
            ));
        }
        for (i, &r) in rows.iter().enumerate() {
            if angle[r] != i as i64 {
                let message = if i > 0 && angle[r] > angle[r - 1] + 1 {
                    format!(
                        "{name}: the angle jumps from {} to {} deg; the table must give every degree 0..359",
                        angle[r - 1],
                        angle[r]
                    )
                } else {
                    format!(
                        "{name}: expected {i} deg here, found {} deg; the table must give every degree 0..359 in order",
                        angle[r]
                    )
                };
                return Err(table::bad(t, "angle_deg", r, &message));
            }
        }
        if rows.len() != 360 {
            return Err(table::bad(
                t,
                "angle_deg",
                rows[rows.len() - 1],
                &format!("{name} ends at {} deg; the table must give every degree 0..359", rows.len() - 1),
            ));
        }
        out.push(PointInfluence {
            name,
            fx: rows.iter().map(|&r| fx[r]).collect(),
            fy: rows.iter().map(|&r| fy[r]).collect(),
            fz: rows.iter().map(|&r| fz[r]).collect(),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math;

    /// A synthetic FEM export: Fy even with an odd part of `odd` (relative), Fz even, Fx odd.
    fn inputs(odd: f64, skip_degree: Option<i64>) -> Inputs {
        let (mut point, mut angle, mut fx, mut fy, mut fz) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for d in (0..360i64).filter(|d| Some(*d) != skip_degree) {
            let t = (d as f64).to_radians();
            point.push("P2".to_owned());
            angle.push(d);
            fx.push(0.02 * math::sin(t) + 0.01 * math::sin(2.0 * t));
            fy.push(1.0 + 2.0 * math::cos(t) + 1.2 * math::cos(2.0 * t) + 0.3 * math::cos(3.0 * t) + odd * 2.0 * math::sin(t));
            fz.push(0.002 * math::cos(t) + 0.0015 * math::cos(2.0 * t));
        }
        let strain = table::frame(vec![
            strs("contact_point", point),
            i64s("angle_deg", angle),
            f64s("strain_fx_ue_per_n", fx),
            f64s("strain_fy_ue_per_n", fy),
            f64s("strain_fz_ue_per_n", fz),
        ])
        .unwrap();
        let pos: Vec<f64> = (0..=10).map(|i| 0.03 + 0.0035 * i as f64).collect();
        let defl = table::frame(vec![
            strs("contact_point", vec!["P2".into(); pos.len()]),
            f64s(
                "deflection_fy_um_per_n",
                pos.iter().map(|p| 1.2 * ((p - 0.03) / 0.035).powi(2)).collect(),
            ),
            f64s("deflection_fz_um_per_n", vec![0.0; pos.len()]),
            f64s("position_m", pos),
        ])
        .unwrap();
        let stiff = table::frame(vec![
            strs("contact_point", vec!["P2".into()]),
            f64s("contact_position_m", vec![0.065]),
            f64s("stiffness_n_per_um", vec![1.0 / 1.2]),
        ])
        .unwrap();
        let mut i = Inputs::default();
        for (slot, frame) in [("strain", strain), ("deflection", defl), ("stiffness", stiff)] {
            i.slots.insert(
                slot.into(),
                vec![Table {
                    source: format!("{slot}.csv"),
                    frame,
                }],
            );
        }
        i
    }

    #[test]
    fn coefficients_shape_and_stiffness_of_a_clean_export() {
        let out = FemImport::run(&Params::default(), &inputs(0.0, None)).unwrap();
        let c = &out.tables["coefficients"];
        let t = Table {
            source: "c".into(),
            frame: c.clone(),
        };
        let ay = table::f64_column(&t, "a_y_ue_per_n").unwrap();
        let bx = table::f64_column(&t, "b_x_ue_per_n").unwrap();
        assert!((ay[0] - 1.0).abs() < 1e-12 && (ay[1] - 2.0).abs() < 1e-12 && (ay[3] - 0.3).abs() < 1e-12);
        assert!((bx[1] - 0.02).abs() < 1e-12 && (bx[2] - 0.01).abs() < 1e-12);
        let p = Table {
            source: "p".into(),
            frame: out.tables["points"].clone(),
        };
        assert!((table::f64_column(&p, "k_fem_n_per_m").unwrap()[0] - 1e6 / 1.2).abs() < 1e-6);
        let s = Table {
            source: "s".into(),
            frame: out.tables["shape"].clone(),
        };
        let v = table::f64_column(&s, "shape_v").unwrap();
        assert!((v[10] - 1.0).abs() < 1e-12 && v[0] == 0.0);
    }

    #[test]
    fn an_asymmetric_influence_function_or_a_missing_degree_is_refused() {
        let e = FemImport::run(&Params::default(), &inputs(0.02, None)).unwrap_err().to_string();
        assert!(
            e.contains("strain.csv") && e.contains("strain_fy_ue_per_n of P2 is not even"),
            "{e}"
        );
        // a 0.2 % odd part is within the default tolerance
        assert!(FemImport::run(&Params::default(), &inputs(0.002, None)).is_ok());
        let e = FemImport::run(&Params::default(), &inputs(0.0, Some(42))).unwrap_err().to_string();
        assert!(e.contains("column `angle_deg`, row 42") && e.contains("jumps from 41 to 43"), "{e}");
    }
}
