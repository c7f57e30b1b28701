//! Stage `simulation_summary` (thesis 6, Table 6.2; docs/conventions.md 4, 5): Table 6.2
//! whole. For every experiment, the second-curve mean lateral force on the instrumented
//! wheel by both models (the reduced one of 5.2 and the full 3D one of 5.3, as the
//! thesis compares them in 6.1.3) and, where the experiment is a measured run, by the lasers
//! and the strain gauges (track_run), beside the thesis's three columns for the run of
//! the thesis with the same direction and speed; and whether the table's shape holds on
//! each column: backward above forward, forward falling with speed, backward rising.

use serde::{Deserialize, Serialize};

use crate::api::{InputDecl, Inputs, OutputDecl, Stage, StageError, StageOutput, Table};
use crate::table::{self, f64s, optional_f64s, optional_i64s, strs};

pub struct SimulationSummary;

/// A measured run's second-curve means: (experiment, lasers, strain gauges, the twin's truth).
type Measured = (String, Option<f64>, Option<f64>, Option<f64>);

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {}

const TABLE_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "experiment" => "id of the experiments: entry",
    "direction" => "forward or backward",
    "mean_speed_m_s" => "cruise speed of the entry",
    "kind" => "measured (the entry has a log) or simulation only",
    "simulation_n" => "this pipeline's simulation by the reduced model (thesis 5.2), second-curve mean lateral force",
    "simulation_3d_n" => "the same by the full 3D model (thesis 5.3); null where it did not run",
    "simulation_calibrated_n" => "the reduced model at its friction and flange clearance identified from the runs (calibration, target runs); null where it did not run",
    "simulation_3d_calibrated_n" => "the full 3D model at its identified params (target runs); null where it did not run",
    "lasers_n" => "measured by the lasers (track_run); null for a simulation-only entry",
    "strain_gauges_n" => "measured by the strain gauges (track_run); null for a simulation-only entry",
    "twin_truth_n" => "a twin campaign's true mean over the measured samples; null for a real campaign or a simulation-only entry",
    "thesis_experiment" => "the thesis's run with this direction and speed (6.1.2); null where none matches",
    "thesis_simulation_n" => "its Table 6.2 simulation value; null where no run matches",
    "thesis_lasers_n" => "its Table 6.2 lasers value",
    "thesis_strain_gauges_n" => "its Table 6.2 strain gauges value",
];

impl Stage for SimulationSummary {
    const KIND: &'static str = "simulation_summary";
    const DOC: &'static str = "Table 6.2 whole: simulation, lasers and strain gauges per experiment beside the thesis's";
    const MODULE: &'static str = "simulation_summary.rs";
    const INPUTS: &'static [InputDecl] = &[
        InputDecl {
            slot: "runs",
            many: true,
            optional: false,
            doc: "simulation@*.summary (the reduced model)",
        },
        InputDecl {
            slot: "runs_3d",
            many: true,
            optional: false,
            doc: "simulation_3d@*.summary (the full 3D model), optional",
        },
        InputDecl {
            slot: "runs_calibrated",
            many: true,
            optional: true,
            doc: "simulation_calibrated@*.summary (the reduced model at its identified params), optional",
        },
        InputDecl {
            slot: "runs_3d_calibrated",
            many: true,
            optional: true,
            doc: "simulation_3d_calibrated@*.summary (the full 3D model at its identified params), optional",
        },
        InputDecl {
            slot: "measured",
            many: true,
            optional: false,
            doc: "track_run@*.summary (the experiments with a log)",
        },
    ];
    const SUMMARY_OUTPUTS: &'static [&'static str] = &["table_6_2"];
    /// It summarises what succeeded: a failed run leaves its rows out.
    const PARTIAL: bool = true;
    const OUTPUTS: &'static [OutputDecl] = &[OutputDecl {
        name: "table_6_2",
        doc: "one row per experiment",
        columns: TABLE_COLUMNS,
    }];
    type Params = Params;

    fn run(_params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        // the measured runs by experiment id: (lasers, strain gauges)
        let mut measured: Vec<Measured> = Vec::new();
        for t in inputs.many_or_none("measured") {
            table::require_rows(t, 1)?;
            let id = table::str_column(t, "experiment")?;
            let lasers = table::optional_f64_column(t, "table_6_2_lasers_n")?;
            let gauges = table::optional_f64_column(t, "table_6_2_gauges_n")?;
            let truth = table::optional_f64_column(t, "table_6_2_truth_n")?;
            measured.push((id[0].clone(), lasers[0], gauges[0], truth[0]));
        }
        // the other models' second-curve means by experiment id
        let [full_3d, calibrated, calibrated_3d] = [
            second_curve_means(inputs, "runs_3d")?,
            second_curve_means(inputs, "runs_calibrated")?,
            second_curve_means(inputs, "runs_3d_calibrated")?,
        ];
        let of = |means: &[(String, f64)], id: &str| means.iter().find(|(e, _)| e == id).map(|(_, v)| *v);
        let mut rows: Vec<Row> = Vec::new();
        for t in inputs.many_or_none("runs") {
            let mut row = Row::read(t, &measured)?;
            row.simulation_3d_n = of(&full_3d, &row.experiment);
            row.simulation_calibrated_n = of(&calibrated, &row.experiment);
            row.simulation_3d_calibrated_n = of(&calibrated_3d, &row.experiment);
            rows.push(row);
        }
        let mut out = StageOutput::default();
        for (column, pick) in [
            ("simulation", (|r: &Row| Some(r.simulation_n)) as fn(&Row) -> Option<f64>),
            ("simulation 3D", |r: &Row| r.simulation_3d_n),
            ("simulation calibrated", |r: &Row| r.simulation_calibrated_n),
            ("simulation 3D calibrated", |r: &Row| r.simulation_3d_calibrated_n),
            ("lasers", |r: &Row| r.lasers_n),
            ("strain gauges", |r: &Row| r.strain_gauges_n),
        ] {
            if let Some(line) = shape(&rows, pick) {
                out.summary.push(format!("Table 6.2's shape, {column}: {line}"));
            }
        }
        let n = |v: Option<f64>| v.map_or("-".to_owned(), |v| format!("{v:.2}"));
        for r in &rows {
            let thesis = match r.thesis_experiment {
                Some(e) => format!(
                    "thesis experiment {e}: {} / {} / {} N",
                    n(r.thesis[0]),
                    n(r.thesis[1]),
                    n(r.thesis[2])
                ),
                None => "no run of the thesis at this direction and speed".into(),
            };
            let truth = r.twin_truth_n.map_or(String::new(), |v| format!(", the twin's truth {v:.2} N"));
            let calibrated = match (r.simulation_calibrated_n, r.simulation_3d_calibrated_n) {
                (None, None) => String::new(),
                (a, b) => format!(", calibrated {} / {} N", n(a), n(b)),
            };
            out.summary.push(format!(
                "{} {} {} m/s ({}): simulation {:.2} N (3D {} N{calibrated}), lasers {} N, strain gauges {} N{truth} ({thesis})",
                r.experiment,
                r.direction,
                r.mean_speed_m_s,
                r.kind(),
                r.simulation_n,
                n(r.simulation_3d_n),
                n(r.lasers_n),
                n(r.strain_gauges_n)
            ));
        }
        out.tables.insert(
            "table_6_2".into(),
            table::frame(vec![
                strs("experiment", rows.iter().map(|r| r.experiment.clone()).collect()),
                strs("direction", rows.iter().map(|r| r.direction.clone()).collect()),
                f64s("mean_speed_m_s", rows.iter().map(|r| r.mean_speed_m_s).collect()),
                strs("kind", rows.iter().map(|r| r.kind().to_owned()).collect()),
                f64s("simulation_n", rows.iter().map(|r| r.simulation_n).collect()),
                optional_f64s("simulation_3d_n", rows.iter().map(|r| r.simulation_3d_n).collect()),
                optional_f64s("simulation_calibrated_n", rows.iter().map(|r| r.simulation_calibrated_n).collect()),
                optional_f64s(
                    "simulation_3d_calibrated_n",
                    rows.iter().map(|r| r.simulation_3d_calibrated_n).collect(),
                ),
                optional_f64s("lasers_n", rows.iter().map(|r| r.lasers_n).collect()),
                optional_f64s("strain_gauges_n", rows.iter().map(|r| r.strain_gauges_n).collect()),
                optional_f64s("twin_truth_n", rows.iter().map(|r| r.twin_truth_n).collect()),
                optional_i64s("thesis_experiment", rows.iter().map(|r| r.thesis_experiment).collect()),
                optional_f64s("thesis_simulation_n", rows.iter().map(|r| r.thesis[0]).collect()),
                optional_f64s("thesis_lasers_n", rows.iter().map(|r| r.thesis[1]).collect()),
                optional_f64s("thesis_strain_gauges_n", rows.iter().map(|r| r.thesis[2]).collect()),
            ])?,
        );
        Ok(out)
    }
}

struct Row {
    experiment: String,
    direction: String,
    mean_speed_m_s: f64,
    simulation_n: f64,
    simulation_3d_n: Option<f64>,
    simulation_calibrated_n: Option<f64>,
    simulation_3d_calibrated_n: Option<f64>,
    measured: bool,
    lasers_n: Option<f64>,
    strain_gauges_n: Option<f64>,
    twin_truth_n: Option<f64>,
    thesis_experiment: Option<i64>,
    /// simulation, lasers, strain gauges
    thesis: [Option<f64>; 3],
}

impl Row {
    fn read(t: &Table, measured: &[Measured]) -> Result<Row, StageError> {
        table::require_rows(t, 1)?;
        let experiment = table::str_column(t, "experiment")?[0].clone();
        let m = measured.iter().find(|m| m.0 == experiment);
        Ok(Row {
            direction: table::str_column(t, "direction")?[0].clone(),
            mean_speed_m_s: table::f64_column(t, "mean_speed_m_s")?[0],
            simulation_n: table::f64_column(t, "mean_lateral_instrumented_n")?[0],
            simulation_3d_n: None,
            simulation_calibrated_n: None,
            simulation_3d_calibrated_n: None,
            measured: m.is_some(),
            lasers_n: m.and_then(|m| m.1),
            strain_gauges_n: m.and_then(|m| m.2),
            twin_truth_n: m.and_then(|m| m.3),
            thesis_experiment: table::optional_i64_column(t, "thesis_experiment")?[0],
            thesis: [
                table::optional_f64_column(t, "thesis_simulation_n")?[0],
                table::optional_f64_column(t, "thesis_lasers_n")?[0],
                table::optional_f64_column(t, "thesis_strain_gauges_n")?[0],
            ],
            experiment,
        })
    }

    fn kind(&self) -> &'static str {
        if self.measured {
            "measured"
        } else {
            "simulation only"
        }
    }
}

/// A slot's simulation summaries as (experiment, second-curve mean).
fn second_curve_means(inputs: &Inputs, slot: &str) -> Result<Vec<(String, f64)>, StageError> {
    let mut means = Vec::new();
    for t in inputs.many_or_none(slot) {
        table::require_rows(t, 1)?;
        means.push((
            table::str_column(t, "experiment")?[0].clone(),
            table::f64_column(t, "mean_lateral_instrumented_n")?[0],
        ));
    }
    Ok(means)
}

/// Table 6.2's shape (thesis 6.1.4) on one column of (direction, mean speed, value)
/// rows: backward above forward, forward falling with speed, backward rising. None
/// without rows of both directions.
pub fn table_6_2_shape(rows: &[(&str, f64, f64)]) -> Option<[bool; 3]> {
    let by = |d: &str| {
        let mut r: Vec<(f64, f64)> = rows.iter().filter(|r| r.0 == d).map(|r| (r.1, r.2)).collect();
        r.sort_by(|a, b| a.0.total_cmp(&b.0));
        r
    };
    let (fwd, bwd) = (by("forward"), by("backward"));
    if fwd.is_empty() || bwd.is_empty() {
        return None;
    }
    let above = bwd.iter().map(|r| r.1).fold(f64::MAX, f64::min) > fwd.iter().map(|r| r.1).fold(f64::MIN, f64::max);
    let falling = fwd.windows(2).all(|w| w[1].1 <= w[0].1);
    let rising = bwd.windows(2).all(|w| w[1].1 >= w[0].1);
    Some([above, falling, rising])
}

/// Whether Table 6.2's shape holds on one column, over the rows that have it.
fn shape(rows: &[Row], pick: fn(&Row) -> Option<f64>) -> Option<String> {
    let column: Vec<(&str, f64, f64)> = rows
        .iter()
        .filter_map(|r| pick(r).map(|v| (r.direction.as_str(), r.mean_speed_m_s, v)))
        .collect();
    let [above, falling, rising] = table_6_2_shape(&column)?;
    let yes = |b: bool| if b { "yes" } else { "NO" };
    Some(format!(
        "backward above forward {}, forward falling with speed {}, backward rising {}",
        yes(above),
        yes(falling),
        yes(rising)
    ))
}
