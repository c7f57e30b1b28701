//! Stage `station_sync` (thesis 2.4.1.2-2.4.1.3, Eqs. 2.2-2.7): the rigid transform of
//! each linked pair of total-station set-ups, by least squares on the sync points both
//! set-ups measured, chained F3 -> F2 -> F1; then the centre line of every set-up in
//! F1, ordered along the track, with the stops two set-ups both measured kept once.
//!
//! A `sync` table holds the points of one pair, measured from both set-ups
//! (point_id, setup, x_m, y_m, z_m). The lower set-up id is the reference: the fit
//! gives p_lower = A p_higher + R (Eq. 2.3), and the list must form the chain
//! 1-2, 2-3, ... so that every set-up reaches F1 (Eq. 2.7).
//!
//! Overlap: stops near the end of set-up k that set-up k+1 also measured (closer than
//! `duplicate_distance_mm` once in F1) are cut at the middle of the shared stretch:
//! each set-up keeps the half nearer to its own part of the track.

use std::collections::BTreeMap;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::api::{ColumnDecl, InputDecl, Inputs, OutputDecl, Stage, StageError, StageOutput, Table};
use crate::models::rigid::{fit_rigid, RigidTransform};
use crate::table::{self, f64s, i64s, strs};

pub struct StationSync;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {
    /// A sync point misfitting by more than this is an error (a bar moved between
    /// the two set-ups, or a point confused with another).
    pub max_residual_mm: f64,
    pub duplicate_distance_mm: f64,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            max_residual_mm: 2.0,
            duplicate_distance_mm: 20.0,
        }
    }
}

const TRANSFORM_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "from_station",
        doc: "set-up whose coordinates are transformed",
    },
    ColumnDecl {
        name: "to_station",
        doc: "set-up whose frame they are expressed in",
    },
    ColumnDecl {
        name: "kind",
        doc: "pair (fitted on sync points) or chained (to F1)",
    },
    ColumnDecl {
        name: "tx_m",
        doc: "origin of the from-frame in the to-frame (R_12 of Eq. 2.3)",
    },
    ColumnDecl {
        name: "ty_m",
        doc: "translation, y",
    },
    ColumnDecl {
        name: "tz_m",
        doc: "translation, z",
    },
    ColumnDecl {
        name: "yaw_deg",
        doc: "psi, about Z; A = A_psi A_phi A_theta",
    },
    ColumnDecl {
        name: "roll_deg",
        doc: "phi, about X",
    },
    ColumnDecl {
        name: "pitch_deg",
        doc: "theta, about Y",
    },
    ColumnDecl {
        name: "residual_rms_mm",
        doc: "RMS sync-point residual of the fit (of the last link when chained)",
    },
    ColumnDecl {
        name: "n_points",
        doc: "sync points in the fit",
    },
];

const RESIDUAL_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "from_station",
        doc: "set-up whose frame is transformed",
    },
    ColumnDecl {
        name: "to_station",
        doc: "set-up whose frame it is transformed into",
    },
    ColumnDecl {
        name: "point_id",
        doc: "sync point",
    },
    ColumnDecl {
        name: "dx_mm",
        doc: "measured from to_station minus transformed from from_station, to-frame",
    },
    ColumnDecl {
        name: "dy_mm",
        doc: "residual, y",
    },
    ColumnDecl {
        name: "dz_mm",
        doc: "residual, z",
    },
    ColumnDecl {
        name: "norm_mm",
        doc: "residual length",
    },
];

const CENTRE_COLUMNS: &[ColumnDecl] = &[
    ColumnDecl {
        name: "order_index",
        doc: "position along the track",
    },
    ColumnDecl {
        name: "station_id",
        doc: "set-up that measured the point",
    },
    ColumnDecl {
        name: "step_index",
        doc: "plateau in that set-up's stream",
    },
    ColumnDecl {
        name: "x_m",
        doc: "F1 frame",
    },
    ColumnDecl {
        name: "y_m",
        doc: "F1 frame",
    },
    ColumnDecl {
        name: "z_m",
        doc: "F1 frame",
    },
    ColumnDecl {
        name: "chord_m",
        doc: "cumulative chord length from the first point",
    },
];

impl Stage for StationSync {
    const KIND: &'static str = "station_sync";
    const DOC: &'static str = "rigid transforms between set-ups and the merged centre line in F1";
    const MODULE: &'static str = "station_sync.rs";
    const INPUTS: &'static [InputDecl] = &[
        InputDecl {
            slot: "points",
            many: false,
            optional: false,
            doc: "survey_ingest.points",
        },
        InputDecl {
            slot: "sync",
            many: true,
            optional: false,
            doc: "sync points of each linked pair, in chain order",
        },
    ];
    const OUTPUTS: &'static [OutputDecl] = &[
        OutputDecl {
            name: "transforms",
            doc: "pair and chained transforms with Euler angles",
            columns: TRANSFORM_COLUMNS,
        },
        OutputDecl {
            name: "residuals",
            doc: "per sync point residuals of each pair fit",
            columns: RESIDUAL_COLUMNS,
        },
        OutputDecl {
            name: "centre_line",
            doc: "merged centre line in F1, ordered along the track",
            columns: CENTRE_COLUMNS,
        },
    ];
    type Params = Params;

    fn run(params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        let stations = read_points(inputs.one("points")?)?;
        let mut to_f1: BTreeMap<i64, (RigidTransform, f64)> = BTreeMap::new();
        let first = *stations.keys().next().ok_or_else(|| StageError::Empty {
            artifact: inputs.one("points").unwrap().source.clone(),
        })?;
        to_f1.insert(first, (RigidTransform::identity(), 0.0));
        let mut transforms = TransformRows::default();
        let mut residuals = ResidualRows::default();
        let mut summary = Vec::new();
        for table in inputs.many("sync")? {
            let pair = read_pair(table)?;
            let fit = fit_rigid(&pair.from_points, &pair.to_points).map_err(|e| StageError::Invalid {
                artifact: table.source.clone(),
                message: e.to_string(),
            })?;
            let mut sum_sq = 0.0;
            for (k, id) in pair.ids.iter().enumerate() {
                let r = (pair.to_points[k] - fit.apply(&pair.from_points[k])) * 1e3;
                if r.norm() > params.max_residual_mm {
                    return Err(StageError::BadValue {
                        artifact: table.source.clone(),
                        column: "x_m, y_m, z_m".into(),
                        row: pair.rows[k],
                        message: format!(
                            "sync point {id} misfits by {:.2} mm after the fit (limit {} mm): was a bar moved, or a point confused?",
                            r.norm(),
                            params.max_residual_mm
                        ),
                    });
                }
                sum_sq += r.norm_squared();
                residuals.push(pair.from, pair.to, id, r);
            }
            let rms = (sum_sq / pair.ids.len() as f64).sqrt();
            transforms.push(pair.from, pair.to, "pair", &fit, rms, pair.ids.len());
            summary.push(format!(
                "F{} -> F{}: {} sync points, residual RMS {rms:.3} mm",
                pair.from,
                pair.to,
                pair.ids.len()
            ));
            let (base, _) = to_f1.get(&pair.to).copied().ok_or_else(|| StageError::Invalid {
                artifact: table.source.clone(),
                message: format!(
                    "set-up {} is not yet linked to F{first}: list the sync pairs in chain order",
                    pair.to
                ),
            })?;
            to_f1.insert(pair.from, (base.compose(&fit), rms));
        }
        for (&station, (t, rms)) in &to_f1 {
            transforms.push(station, first, "chained", t, *rms, 0);
        }
        let missing: Vec<String> = stations
            .keys()
            .filter(|s| !to_f1.contains_key(s))
            .map(|s| format!("F{s}"))
            .collect();
        if !missing.is_empty() {
            return Err(StageError::Invalid {
                artifact: "sync".into(),
                message: format!("no sync pair links {} to F{first}", missing.join(", ")),
            });
        }
        let (centre, overlap_notes) = merge(&stations, &to_f1, params.duplicate_distance_mm * 1e-3);
        summary.extend(overlap_notes);
        summary.push(format!("centre line: {} points in F{first}", centre.order.len()));
        let mut out = StageOutput {
            summary,
            ..Default::default()
        };
        out.tables.insert("transforms".into(), transforms.into_frame()?);
        out.tables.insert("residuals".into(), residuals.into_frame()?);
        out.tables.insert("centre_line".into(), centre.into_frame()?);
        Ok(out)
    }
}

/// Kept points of one set-up, in stream order: (step_index, position).
type Points = Vec<(i64, Vector3<f64>)>;
/// Kept points of each set-up.
type StationPoints = BTreeMap<i64, Points>;

fn read_points(table: &Table) -> Result<StationPoints, StageError> {
    table::require_rows(table, 1)?;
    let station = table::i64_column(table, "station_id")?;
    let step = table::i64_column(table, "step_index")?;
    let x = table::f64_column(table, "x_m")?;
    let y = table::f64_column(table, "y_m")?;
    let z = table::f64_column(table, "z_m")?;
    let kept = table::bool_column(table, "kept")?;
    let mut out: StationPoints = BTreeMap::new();
    for i in 0..station.len() {
        if kept[i] {
            out.entry(station[i]).or_default().push((step[i], Vector3::new(x[i], y[i], z[i])));
        }
    }
    for points in out.values_mut() {
        points.sort_by_key(|p| p.0);
    }
    Ok(out)
}

struct Pair {
    from: i64,
    to: i64,
    ids: Vec<String>,
    rows: Vec<usize>,
    from_points: Vec<Vector3<f64>>,
    to_points: Vec<Vector3<f64>>,
}

fn read_pair(table: &Table) -> Result<Pair, StageError> {
    table::require_rows(table, 6)?;
    let ids = table::str_column(table, "point_id")?;
    let setup = table::i64_column(table, "setup")?;
    let x = table::f64_column(table, "x_m")?;
    let y = table::f64_column(table, "y_m")?;
    let z = table::f64_column(table, "z_m")?;
    let mut setups: Vec<i64> = setup.clone();
    setups.sort_unstable();
    setups.dedup();
    let [to, from] = setups[..] else {
        return Err(StageError::Invalid {
            artifact: table.source.clone(),
            message: format!("a sync table links exactly two set-ups; found {setups:?} in column `setup`"),
        });
    };
    let mut seen: BTreeMap<(String, i64), usize> = BTreeMap::new();
    for (row, (id, s)) in ids.iter().zip(&setup).enumerate() {
        if let Some(first) = seen.insert((id.clone(), *s), row) {
            return Err(table::bad(
                table,
                "point_id",
                row,
                &format!("point {id} from set-up {s} already given at row {first}"),
            ));
        }
    }
    let mut pair = Pair {
        from,
        to,
        ids: Vec::new(),
        rows: Vec::new(),
        from_points: Vec::new(),
        to_points: Vec::new(),
    };
    for ((id, s), &row) in &seen {
        if *s != to {
            continue;
        }
        let Some(&other) = seen.get(&(id.clone(), from)) else {
            return Err(table::bad(
                table,
                "point_id",
                row,
                &format!("point {id} was measured from set-up {to} but not from set-up {from}"),
            ));
        };
        pair.ids.push(id.clone());
        pair.rows.push(other);
        pair.to_points.push(Vector3::new(x[row], y[row], z[row]));
        pair.from_points.push(Vector3::new(x[other], y[other], z[other]));
    }
    if let Some(((id, _), &row)) = seen.iter().find(|((id, s), _)| *s == from && !seen.contains_key(&(id.clone(), to))) {
        return Err(table::bad(
            table,
            "point_id",
            row,
            &format!("point {id} was measured from set-up {from} but not from set-up {to}"),
        ));
    }
    Ok(pair)
}

#[derive(Default)]
struct CentreRows {
    order: Vec<i64>,
    station: Vec<i64>,
    step: Vec<i64>,
    p: Vec<Vector3<f64>>,
}

fn merge(stations: &StationPoints, to_f1: &BTreeMap<i64, (RigidTransform, f64)>, dup_m: f64) -> (CentreRows, Vec<String>) {
    let mut lists: Vec<(i64, Points)> = stations
        .iter()
        .map(|(&s, pts)| {
            let t = to_f1[&s].0;
            (s, pts.iter().map(|(k, p)| (*k, t.apply(p))).collect())
        })
        .collect();
    let mut notes = Vec::new();
    for k in 0..lists.len().saturating_sub(1) {
        let (left, right) = lists.split_at_mut(k + 1);
        let (a_id, a) = &mut left[k];
        let (b_id, b) = &mut right[0];
        // stops of b that a also measured: (index in a, index in b)
        let shared: Vec<(usize, usize)> = b
            .iter()
            .enumerate()
            .filter_map(|(j, (_, pb))| {
                a.iter()
                    .enumerate()
                    .map(|(i, (_, pa))| (i, (pa - pb).norm()))
                    .min_by(|x, y| x.1.total_cmp(&y.1))
                    .filter(|(_, d)| *d < dup_m)
                    .map(|(i, _)| (i, j))
            })
            .collect();
        if let Some(&(i_mid, j_mid)) = shared.get(shared.len() / 2) {
            a.truncate(i_mid + 1);
            b.drain(..=j_mid);
            notes.push(format!(
                "F{a_id}-F{b_id} overlap: {} stops measured twice, cut at the middle",
                shared.len()
            ));
        } else {
            notes.push(format!("F{a_id}-F{b_id}: no shared stops (a gap between set-ups?)"));
        }
    }
    let mut rows = CentreRows::default();
    for (station, pts) in lists {
        for (step, p) in pts {
            rows.order.push(rows.order.len() as i64);
            rows.station.push(station);
            rows.step.push(step);
            rows.p.push(p);
        }
    }
    (rows, notes)
}

impl CentreRows {
    fn into_frame(self) -> Result<polars_core::prelude::DataFrame, StageError> {
        let mut chord = Vec::with_capacity(self.p.len());
        let mut acc = 0.0;
        for (i, p) in self.p.iter().enumerate() {
            if i > 0 {
                acc += (p - self.p[i - 1]).norm();
            }
            chord.push(acc);
        }
        table::frame(vec![
            i64s("order_index", self.order),
            i64s("station_id", self.station),
            i64s("step_index", self.step),
            f64s("x_m", self.p.iter().map(|p| p.x).collect()),
            f64s("y_m", self.p.iter().map(|p| p.y).collect()),
            f64s("z_m", self.p.iter().map(|p| p.z).collect()),
            f64s("chord_m", chord),
        ])
    }
}

#[derive(Default)]
struct TransformRows {
    from: Vec<i64>,
    to: Vec<i64>,
    kind: Vec<String>,
    t: [Vec<f64>; 3],
    angles: [Vec<f64>; 3],
    rms: Vec<f64>,
    n: Vec<i64>,
}

impl TransformRows {
    fn push(&mut self, from: i64, to: i64, kind: &str, t: &RigidTransform, rms: f64, n: usize) {
        self.from.push(from);
        self.to.push(to);
        self.kind.push(kind.to_owned());
        for k in 0..3 {
            self.t[k].push(t.translation[k]);
        }
        let e = t.euler();
        for (k, a) in [e.yaw, e.roll, e.pitch].into_iter().enumerate() {
            self.angles[k].push(a.to_degrees());
        }
        self.rms.push(rms);
        self.n.push(n as i64);
    }
    fn into_frame(self) -> Result<polars_core::prelude::DataFrame, StageError> {
        let [tx, ty, tz] = self.t;
        let [yaw, roll, pitch] = self.angles;
        table::frame(vec![
            i64s("from_station", self.from),
            i64s("to_station", self.to),
            strs("kind", self.kind),
            f64s("tx_m", tx),
            f64s("ty_m", ty),
            f64s("tz_m", tz),
            f64s("yaw_deg", yaw),
            f64s("roll_deg", roll),
            f64s("pitch_deg", pitch),
            f64s("residual_rms_mm", self.rms),
            i64s("n_points", self.n),
        ])
    }
}

#[derive(Default)]
struct ResidualRows {
    from: Vec<i64>,
    to: Vec<i64>,
    id: Vec<String>,
    r: [Vec<f64>; 4],
}

impl ResidualRows {
    fn push(&mut self, from: i64, to: i64, id: &str, r: Vector3<f64>) {
        self.from.push(from);
        self.to.push(to);
        self.id.push(id.to_owned());
        for k in 0..3 {
            self.r[k].push(r[k]);
        }
        self.r[3].push(r.norm());
    }
    fn into_frame(self) -> Result<polars_core::prelude::DataFrame, StageError> {
        let [dx, dy, dz, norm] = self.r;
        table::frame(vec![
            i64s("from_station", self.from),
            i64s("to_station", self.to),
            strs("point_id", self.id),
            f64s("dx_mm", dx),
            f64s("dy_mm", dy),
            f64s("dz_mm", dz),
            f64s("norm_mm", norm),
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::rigid::EulerZxy;
    use crate::table::{bools, f64_column, i64_column, str_column};

    fn frames() -> Vec<RigidTransform> {
        vec![
            RigidTransform::from_euler(
                EulerZxy {
                    yaw: 0.3,
                    roll: 0.0002,
                    pitch: -0.0001,
                },
                Vector3::new(5.0, -15.0, 1.0),
            ),
            RigidTransform::from_euler(
                EulerZxy {
                    yaw: -2.0,
                    roll: -0.0003,
                    pitch: 0.0002,
                },
                Vector3::new(25.0, 15.0, 0.8),
            ),
            RigidTransform::from_euler(
                EulerZxy {
                    yaw: 1.1,
                    roll: 0.0001,
                    pitch: 0.0003,
                },
                Vector3::new(45.0, -15.0, 1.2),
            ),
        ]
    }

    /// A gently curving line of stops every 50 mm, each set-up seeing its third plus
    /// an overlap of 1 m with the next.
    fn inputs() -> Inputs {
        let poses = frames();
        let track = |s: f64| Vector3::new(s, 0.002 * s * s, 0.01 * s);
        let ranges = [(0.0, 21.0), (20.0, 41.0), (40.0, 60.0)];
        let (mut st, mut step, mut x, mut y, mut z) = (vec![], vec![], vec![], vec![], vec![]);
        for (k, (a, b)) in ranges.iter().enumerate() {
            let to_local = poses[k].inverse();
            let mut i = 0;
            let mut s = *a;
            while s <= *b + 1e-9 {
                let p = to_local.apply(&track(s));
                st.push(k as i64 + 1);
                step.push(i);
                x.push(p.x);
                y.push(p.y);
                z.push(p.z);
                i += 1;
                s += 0.05;
            }
        }
        let n = st.len();
        let points = table::frame(vec![
            i64s("station_id", st),
            i64s("step_index", step),
            f64s("x_m", x),
            f64s("y_m", y),
            f64s("z_m", z),
            bools("kept", vec![true; n]),
        ])
        .unwrap();
        let mut sync = Vec::new();
        for (pair, middle) in [(0usize, 20.5), (1, 40.5)] {
            let (mut ids, mut setup, mut x, mut y, mut z) = (vec![], vec![], vec![], vec![], vec![]);
            for j in 0..12 {
                let g = track(middle + (j / 3) as f64 - 1.5) + Vector3::new(0.0, if j % 2 == 0 { 0.6 } else { -0.6 }, 0.5 * (j % 3) as f64);
                for k in [pair, pair + 1] {
                    let p = poses[k].inverse().apply(&g);
                    ids.push(format!("S{j}"));
                    setup.push(k as i64 + 1);
                    x.push(p.x);
                    y.push(p.y);
                    z.push(p.z);
                }
            }
            let frame = table::frame(vec![
                strs("point_id", ids),
                i64s("setup", setup),
                f64s("x_m", x),
                f64s("y_m", y),
                f64s("z_m", z),
            ])
            .unwrap();
            sync.push(Table {
                source: format!("sync{pair}"),
                frame,
            });
        }
        let mut inputs = Inputs::default();
        inputs.slots.insert(
            "points".into(),
            vec![Table {
                source: "points".into(),
                frame: points,
            }],
        );
        inputs.slots.insert("sync".into(), sync);
        inputs
    }

    #[test]
    fn recovers_the_chained_transforms_and_merges_overlaps_once() {
        let out = StationSync::run(&Params::default(), &inputs()).unwrap();
        let t = Table {
            source: "transforms".into(),
            frame: out.tables["transforms"].clone(),
        };
        let from = i64_column(&t, "from_station").unwrap();
        let kind = str_column(&t, "kind").unwrap();
        let tx = f64_column(&t, "tx_m").unwrap();
        let yaw = f64_column(&t, "yaw_deg").unwrap();
        let poses = frames();
        for i in 0..from.len() {
            if kind[i] == "chained" {
                let truth = poses[0].inverse().compose(&poses[from[i] as usize - 1]);
                assert!((tx[i] - truth.translation.x).abs() < 1e-9, "F{} tx", from[i]);
                assert!((yaw[i] - truth.euler().yaw.to_degrees()).abs() < 1e-9);
            }
        }
        let c = Table {
            source: "centre".into(),
            frame: out.tables["centre_line"].clone(),
        };
        let x = f64_column(&c, "x_m").unwrap();
        let y = f64_column(&c, "y_m").unwrap();
        // 0..60 m every 50 mm: 1201 distinct stops, none twice, all in F1 order
        assert_eq!(x.len(), 1201);
        let g: Vec<Vector3<f64>> = (0..x.len())
            .map(|i| poses[0].apply(&Vector3::new(x[i], y[i], f64_column(&c, "z_m").unwrap()[i])))
            .collect();
        for w in g.windows(2) {
            assert!(((w[1] - w[0]).norm() - 0.05).abs() < 2e-3, "step {}", (w[1] - w[0]).norm());
        }
    }

    #[test]
    fn a_point_seen_from_one_setup_only_is_named_with_its_row() {
        let mut inp = inputs();
        let sync = &mut inp.slots.get_mut("sync").unwrap()[0];
        sync.frame = sync.frame.slice(1, sync.frame.height() - 1);
        let e = StationSync::run(&Params::default(), &inp).unwrap_err().to_string();
        assert!(e.contains("sync0") && e.contains("point S0") && e.contains("row"), "{e}");
    }

    #[test]
    fn pairs_out_of_chain_order_are_refused() {
        let mut inp = inputs();
        inp.slots.get_mut("sync").unwrap().reverse();
        let e = StationSync::run(&Params::default(), &inp).unwrap_err().to_string();
        assert!(e.contains("chain order"), "{e}");
    }
}
