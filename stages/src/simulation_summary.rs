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

/// A value of Table 6.2 and its standard error.
type Estimate = (f64, Option<f64>);

/// A measured run's second-curve means with their standard errors: (experiment,
/// lasers, strain gauges, the twin's truth).
type Measured = (String, Option<Estimate>, Option<Estimate>, Option<Estimate>);

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {}

const TABLE_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "experiment" => "id of the experiments: entry",
    "direction" => "forward or backward",
    "mean_speed_m_s" => "cruise speed of the entry",
    "kind" => "measured (the entry has a log) or simulation only",
    "simulation_n" => "this pipeline's simulation by the reduced model (thesis 5.2), second-curve mean lateral force: its ensemble's average (simulation_run.rs; member 0's value for an ensemble of one)",
    "*_se_n" => "the standard error of the column of the same name without _se: for a simulation, of its ensemble's average (members' sd / sqrt(members)); for a measurement or the twin's truth, of the one run's mean from its own samples (autocorrelation-corrected); null where there is none (an ensemble of one)",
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
            let with_se = |value: &str, se: &str| -> Result<Option<Estimate>, StageError> {
                let e = table::optional_f64_column(t, se)?[0];
                Ok(table::optional_f64_column(t, value)?[0].map(|v| (v, e)))
            };
            measured.push((
                id[0].clone(),
                with_se("table_6_2_lasers_n", "table_6_2_lasers_se_n")?,
                with_se("table_6_2_gauges_n", "table_6_2_gauges_se_n")?,
                with_se("table_6_2_truth_n", "table_6_2_truth_se_n")?,
            ));
        }
        // the other models' second-curve means by experiment id
        let [full_3d, calibrated, calibrated_3d] = [
            second_curve_means(inputs, "runs_3d")?,
            second_curve_means(inputs, "runs_calibrated")?,
            second_curve_means(inputs, "runs_3d_calibrated")?,
        ];
        let of = |means: &[(String, Estimate)], id: &str| means.iter().find(|(e, _)| e == id).map(|(_, v)| *v);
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
            ("simulation", (|r: &Row| Some(r.simulation_n)) as fn(&Row) -> Option<Estimate>),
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
        let pm = |v: Option<Estimate>| match v {
            Some((v, Some(e))) => format!("{v:.2} ± {e:.2}"),
            Some((v, None)) => format!("{v:.2}"),
            None => "-".into(),
        };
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
            let truth = r
                .twin_truth_n
                .map_or(String::new(), |v| format!(", the twin's truth {} N", pm(Some(v))));
            let calibrated = match (r.simulation_calibrated_n, r.simulation_3d_calibrated_n) {
                (None, None) => String::new(),
                (a, b) => format!(", calibrated {} / {} N", pm(a), pm(b)),
            };
            out.summary.push(format!(
                "{} {} {} m/s ({}): simulation {} N (3D {} N{calibrated}), lasers {} N, strain gauges {} N{truth} ({thesis})",
                r.experiment,
                r.direction,
                r.mean_speed_m_s,
                r.kind(),
                pm(Some(r.simulation_n)),
                pm(r.simulation_3d_n),
                pm(r.lasers_n),
                pm(r.strain_gauges_n)
            ));
        }
        let value = |f: fn(&Row) -> Option<Estimate>| rows.iter().map(|r| f(r).map(|e| e.0)).collect::<Vec<_>>();
        let se = |f: fn(&Row) -> Option<Estimate>| rows.iter().map(|r| f(r).and_then(|e| e.1)).collect::<Vec<_>>();
        out.tables.insert(
            "table_6_2".into(),
            table::frame(vec![
                strs("experiment", rows.iter().map(|r| r.experiment.clone()).collect()),
                strs("direction", rows.iter().map(|r| r.direction.clone()).collect()),
                f64s("mean_speed_m_s", rows.iter().map(|r| r.mean_speed_m_s).collect()),
                strs("kind", rows.iter().map(|r| r.kind().to_owned()).collect()),
                f64s("simulation_n", rows.iter().map(|r| r.simulation_n.0).collect()),
                optional_f64s("simulation_3d_n", value(|r| r.simulation_3d_n)),
                optional_f64s("simulation_calibrated_n", value(|r| r.simulation_calibrated_n)),
                optional_f64s("simulation_3d_calibrated_n", value(|r| r.simulation_3d_calibrated_n)),
                optional_f64s("lasers_n", value(|r| r.lasers_n)),
                optional_f64s("strain_gauges_n", value(|r| r.strain_gauges_n)),
                optional_f64s("twin_truth_n", value(|r| r.twin_truth_n)),
                optional_i64s("thesis_experiment", rows.iter().map(|r| r.thesis_experiment).collect()),
                optional_f64s("thesis_simulation_n", rows.iter().map(|r| r.thesis[0]).collect()),
                optional_f64s("thesis_lasers_n", rows.iter().map(|r| r.thesis[1]).collect()),
                optional_f64s("thesis_strain_gauges_n", rows.iter().map(|r| r.thesis[2]).collect()),
                // this campaign's columns' standard errors, in the same order
                optional_f64s("simulation_se_n", rows.iter().map(|r| r.simulation_n.1).collect()),
                optional_f64s("simulation_3d_se_n", se(|r| r.simulation_3d_n)),
                optional_f64s("simulation_calibrated_se_n", se(|r| r.simulation_calibrated_n)),
                optional_f64s("simulation_3d_calibrated_se_n", se(|r| r.simulation_3d_calibrated_n)),
                optional_f64s("lasers_se_n", se(|r| r.lasers_n)),
                optional_f64s("strain_gauges_se_n", se(|r| r.strain_gauges_n)),
                optional_f64s("twin_truth_se_n", se(|r| r.twin_truth_n)),
            ])?,
        );
        Ok(out)
    }
}

struct Row {
    experiment: String,
    direction: String,
    mean_speed_m_s: f64,
    simulation_n: Estimate,
    simulation_3d_n: Option<Estimate>,
    simulation_calibrated_n: Option<Estimate>,
    simulation_3d_calibrated_n: Option<Estimate>,
    measured: bool,
    lasers_n: Option<Estimate>,
    strain_gauges_n: Option<Estimate>,
    twin_truth_n: Option<Estimate>,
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
            simulation_n: ensemble_estimate(t)?,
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

/// A simulation summary's second-curve mean as Table 6.2 takes it: the ensemble's
/// average with its standard error (member 0's own value where the run had one
/// member, without an error).
fn ensemble_estimate(t: &Table) -> Result<Estimate, StageError> {
    let member_0 = table::f64_column(t, "mean_lateral_instrumented_n")?[0];
    let mean = table::optional_f64_column(t, "mean_lateral_ensemble_n")?[0];
    let se = table::optional_f64_column(t, "mean_lateral_se_n")?[0];
    Ok((mean.unwrap_or(member_0), se))
}

/// A slot's simulation summaries as (experiment, second-curve mean).
fn second_curve_means(inputs: &Inputs, slot: &str) -> Result<Vec<(String, Estimate)>, StageError> {
    let mut means = Vec::new();
    for t in inputs.many_or_none(slot) {
        table::require_rows(t, 1)?;
        means.push((table::str_column(t, "experiment")?[0].clone(), ensemble_estimate(t)?));
    }
    Ok(means)
}

/// How one relation of Table 6.2's shape stands against the values' uncertainties:
/// each comparison it makes is resolved where the two values differ by more than
/// 1.96 times their combined standard error (a value without one counts as exact).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Every comparison the right way round, each resolved.
    Holds,
    /// Every comparison the right way round, some within the uncertainty.
    HoldsWithinUncertainty,
    /// Some comparison the wrong way round, but within the uncertainty.
    ReversedWithinUncertainty,
    /// Some comparison the wrong way round beyond the uncertainty.
    Fails,
}

impl Verdict {
    /// Whether the data are consistent with the relation.
    pub fn consistent(self) -> bool {
        self != Verdict::Fails
    }

    pub fn text(self) -> &'static str {
        match self {
            Verdict::Holds => "yes",
            Verdict::HoldsWithinUncertainty => "yes (not every step beyond the uncertainty)",
            Verdict::ReversedWithinUncertainty => "not resolved (a step the wrong way, within the uncertainty)",
            Verdict::Fails => "NO",
        }
    }

    /// The verdict of comparisons, each (higher - lower as expected, combined standard
    /// error).
    fn of(comparisons: &[(f64, f64)]) -> Verdict {
        let resolved = |d: f64, se: f64| d.abs() > RESOLVED_SIGMAS * se;
        if comparisons.iter().any(|&(d, se)| d < 0.0 && resolved(d, se)) {
            Verdict::Fails
        } else if comparisons.iter().any(|&(d, _)| d < 0.0) {
            Verdict::ReversedWithinUncertainty
        } else if comparisons.iter().all(|&(d, se)| resolved(d, se)) {
            Verdict::Holds
        } else {
            Verdict::HoldsWithinUncertainty
        }
    }
}

/// A difference counts as resolved beyond this many combined standard errors (95 %).
pub const RESOLVED_SIGMAS: f64 = 1.96;

/// The combined standard error of a difference of two independent values.
pub fn combined_se(a: Option<f64>, b: Option<f64>) -> f64 {
    (a.unwrap_or(0.0).powi(2) + b.unwrap_or(0.0).powi(2)).sqrt()
}

/// Table 6.2's shape (thesis 6.1.4) on one column of (direction, mean speed, value,
/// standard error) rows: backward above forward, forward falling with speed, backward
/// rising, each judged against the uncertainties. None without rows of both directions.
pub fn table_6_2_shape(rows: &[(&str, f64, f64, Option<f64>)]) -> Option<[Verdict; 3]> {
    let by = |d: &str| {
        let mut r: Vec<(f64, f64, Option<f64>)> = rows.iter().filter(|r| r.0 == d).map(|r| (r.1, r.2, r.3)).collect();
        r.sort_by(|a, b| a.0.total_cmp(&b.0));
        r
    };
    let (fwd, bwd) = (by("forward"), by("backward"));
    if fwd.is_empty() || bwd.is_empty() {
        return None;
    }
    // backward above forward: the lowest backward value against the highest forward one
    let low_bwd = bwd.iter().min_by(|a, b| a.1.total_cmp(&b.1))?;
    let high_fwd = fwd.iter().max_by(|a, b| a.1.total_cmp(&b.1))?;
    let above = Verdict::of(&[(low_bwd.1 - high_fwd.1, combined_se(low_bwd.2, high_fwd.2))]);
    let steps = |r: &[(f64, f64, Option<f64>)], rising: bool| -> Vec<(f64, f64)> {
        r.windows(2)
            .map(|w| {
                let d = w[1].1 - w[0].1;
                (if rising { d } else { -d }, combined_se(w[0].2, w[1].2))
            })
            .collect()
    };
    let falling = Verdict::of(&steps(&fwd, false));
    let rising = Verdict::of(&steps(&bwd, true));
    Some([above, falling, rising])
}

/// Whether Table 6.2's shape holds on one column, over the rows that have it.
fn shape(rows: &[Row], pick: fn(&Row) -> Option<Estimate>) -> Option<String> {
    let column: Vec<(&str, f64, f64, Option<f64>)> = rows
        .iter()
        .filter_map(|r| pick(r).map(|v| (r.direction.as_str(), r.mean_speed_m_s, v.0, v.1)))
        .collect();
    let [above, falling, rising] = table_6_2_shape(&column)?;
    Some(format!(
        "backward above forward {}, forward falling with speed {}, backward rising {}",
        above.text(),
        falling.text(),
        rising.text()
    ))
}
