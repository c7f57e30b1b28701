//! Stage `simulation_summary` (thesis 6, Table 6.2; docs/conventions.md 4, 5): the runs' summaries in
//! one table beside the thesis's simulation column, and whether the table's shape
//! holds: backward above forward, forward falling with speed, backward rising.

use serde::{Deserialize, Serialize};

use crate::api::{InputDecl, Inputs, OutputDecl, Stage, StageError, StageOutput};
use crate::table::{self, f64s, optional_f64s, optional_i64s, strs};

pub struct SimulationSummary;

/// (experiment, direction, mean speed, mean lateral force, thesis experiment, its value)
type Row = (String, String, f64, f64, Option<i64>, Option<f64>);

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Params {}

const TABLE_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "experiment" => "id of the experiments: entry",
    "direction" => "forward or backward",
    "mean_speed_m_s" => "cruise speed of the run",
    "mean_lateral_instrumented_n" => "this pipeline's simulation, second curve",
    "thesis_experiment" => "the thesis's run with this direction and speed (6.1.2); null where none matches",
    "thesis_simulation_n" => "its Table 6.2 simulation value; null where no run matches",
    "difference_n" => "this simulation minus the thesis's; null where no run matches",
];

impl Stage for SimulationSummary {
    const KIND: &'static str = "simulation_summary";
    const DOC: &'static str = "every run's second-curve lateral force beside Table 6.2";
    const MODULE: &'static str = "simulation_summary.rs";
    const SHARED: &'static [&'static str] = &["api.rs", "table.rs"];
    const INPUTS: &'static [InputDecl] = &[InputDecl {
        slot: "runs",
        many: true,
        doc: "simulation@*.summary",
    }];
    const OUTPUTS: &'static [OutputDecl] = &[OutputDecl {
        name: "table_6_2",
        doc: "one row per run",
        columns: TABLE_COLUMNS,
    }];
    type Params = Params;

    fn run(_params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        let mut rows: Vec<Row> = Vec::new();
        for t in inputs.many("runs")? {
            table::require_rows(t, 1)?;
            let id = table::str_column(t, "experiment")?;
            let dir = table::str_column(t, "direction")?;
            let v = table::f64_column(t, "mean_speed_m_s")?;
            let lat = table::f64_column(t, "mean_lateral_instrumented_n")?;
            let tv = table::optional_i64_column(t, "thesis_experiment")?;
            let tn = table::optional_f64_column(t, "thesis_simulation_n")?;
            for i in 0..id.len() {
                rows.push((id[i].clone(), dir[i].clone(), v[i], lat[i], tv[i], tn[i]));
            }
        }
        let mut out = StageOutput::default();
        let by = |d: &str| {
            let mut r: Vec<&Row> = rows.iter().filter(|r| r.1 == d).collect();
            r.sort_by(|a, b| a.2.total_cmp(&b.2));
            r
        };
        let (fwd, bwd) = (by("forward"), by("backward"));
        let monotone = |r: &[&Row], rising: bool| r.windows(2).all(|w| if rising { w[1].3 >= w[0].3 } else { w[1].3 <= w[0].3 });
        if !fwd.is_empty() && !bwd.is_empty() {
            let (fmax, bmin) = (
                fwd.iter().map(|r| r.3).fold(f64::MIN, f64::max),
                bwd.iter().map(|r| r.3).fold(f64::MAX, f64::min),
            );
            out.summary.push(format!(
                "Table 6.2's shape: backward above forward {}, forward falling with speed {}, backward rising {}",
                if bmin > fmax { "yes" } else { "NO" },
                if monotone(&fwd, false) { "yes" } else { "NO" },
                if monotone(&bwd, true) { "yes" } else { "NO" },
            ));
        }
        for r in &rows {
            let thesis = match (r.4, r.5) {
                (Some(e), Some(n)) => format!("thesis experiment {e}: {n:.2} N, {:+.2} N", r.3 - n),
                _ => "no run of the thesis at this direction and speed".into(),
            };
            out.summary.push(format!("{} {} {} m/s: {:.2} N ({thesis})", r.0, r.1, r.2, r.3));
        }
        out.tables.insert(
            "table_6_2".into(),
            table::frame(vec![
                strs("experiment", rows.iter().map(|r| r.0.clone()).collect()),
                strs("direction", rows.iter().map(|r| r.1.clone()).collect()),
                f64s("mean_speed_m_s", rows.iter().map(|r| r.2).collect()),
                f64s("mean_lateral_instrumented_n", rows.iter().map(|r| r.3).collect()),
                optional_i64s("thesis_experiment", rows.iter().map(|r| r.4).collect()),
                optional_f64s("thesis_simulation_n", rows.iter().map(|r| r.5).collect()),
                optional_f64s("difference_n", rows.iter().map(|r| r.5.map(|n| r.3 - n)).collect()),
            ])?,
        );
        Ok(out)
    }
}
