//! Stage `sensitivity`: how the second-curve force of Table 6.2 moves with each param
//! a sweep varies (the speed, and the friction coefficient, flange clearance and rail
//! head radius the thesis leaves open), for each model that ran (the reduced one and
//! the full 3D one). Per model, direction and value of each param that takes more than
//! one value across the experiments: how many experiments have it, and the mean,
//! lowest and highest second-curve mean lateral force among them (the other swept
//! params vary inside a row).

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::api::{InputDecl, Inputs, OutputDecl, Stage, StageError, StageOutput};
use crate::table::{self, f64_column, f64s, i64s, str_column, strs};

pub struct Sensitivity;

#[derive(Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Params {}

/// The summary columns a sweep may vary, in the order they are tabulated.
pub const SWEPT: [&str; 4] = [
    "mean_speed_m_s",
    "friction_coefficient",
    "flange_clearance_mm",
    "rail_head_radius_mm",
];

const BY_PARAM_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "model" => "the model that ran: reduced (thesis 5.2) or full_3d (thesis 5.3)",
    "param" => "the swept param (a column of simulation@*.summary)",
    "direction" => "forward or backward",
    "value" => "the param's value; its unit is the param's own (m/s, mm, or none)",
    "experiments" => "experiments of this direction with this value",
    "mean_lateral_n" => "mean over them of the second-curve mean lateral force on the instrumented wheel",
    "min_lateral_n" => "the lowest of them",
    "max_lateral_n" => "the highest of them",
];

const RUN_COLUMNS: &[crate::api::ColumnDecl] = crate::columns![
    "experiment" => "id of the experiments: entry",
    "model" => "the model that ran",
    "direction" => "forward or backward",
    "mean_speed_m_s" => "cruise speed of the entry",
    "friction_coefficient" => "wheel-rail friction coefficient",
    "flange_clearance_mm" => "flange clearance, wheelset centred",
    "rail_head_radius_mm" => "rail head transverse radius",
    "mean_lateral_n" => "second-curve mean lateral force on the instrumented wheel (simulation)",
];

/// One row of `by_param`.
struct ParamRow {
    model: String,
    param: &'static str,
    direction: &'static str,
    value: f64,
    experiments: usize,
    mean_n: f64,
    min_n: f64,
    max_n: f64,
}

impl Stage for Sensitivity {
    const KIND: &'static str = "sensitivity";
    const DOC: &'static str = "the second-curve force of Table 6.2 against each swept param";
    const MODULE: &'static str = "sensitivity.rs";
    const INPUTS: &'static [InputDecl] = &[InputDecl {
        slot: "runs",
        many: true,
        optional: false,
        doc: "simulation@*.summary and simulation_3d@*.summary",
    }];
    const SUMMARY_OUTPUTS: &'static [&'static str] = &["by_param", "runs"];
    /// It summarises what succeeded: a failed run leaves its rows out.
    const PARTIAL: bool = true;
    const OUTPUTS: &'static [OutputDecl] = &[
        OutputDecl {
            name: "by_param",
            doc: "per swept param, direction and value: the second-curve force over the experiments that have it",
            columns: BY_PARAM_COLUMNS,
        },
        OutputDecl {
            name: "runs",
            doc: "every experiment with its swept params and its second-curve force",
            columns: RUN_COLUMNS,
        },
    ];
    type Params = Params;

    fn run(_params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        let mut ids = Vec::new();
        let mut models: Vec<String> = Vec::new();
        let mut directions = Vec::new();
        let mut values: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
        let mut lateral = Vec::new();
        for t in inputs.many_or_none("runs") {
            table::require_rows(t, 1)?;
            ids.push(str_column(t, "experiment")?[0].clone());
            models.push(str_column(t, "model")?[0].clone());
            directions.push(str_column(t, "direction")?[0].clone());
            for p in SWEPT {
                values.entry(p).or_default().push(f64_column(t, p)?[0]);
            }
            lateral.push(f64_column(t, "mean_lateral_instrumented_n")?[0]);
        }
        let mut rows: Vec<ParamRow> = Vec::new();
        let mut summary = Vec::new();
        let mut model_names: Vec<String> = models.clone();
        // the reduced model first, as the thesis names them
        model_names.sort_by_key(|m| (m != "reduced", m.clone()));
        model_names.dedup();
        for model in &model_names {
            for p in SWEPT {
                let v = &values[p];
                let mut distinct: Vec<f64> = (0..ids.len()).filter(|&i| models[i] == *model).map(|i| v[i]).collect();
                distinct.sort_by(f64::total_cmp);
                distinct.dedup();
                if distinct.len() < 2 {
                    continue;
                }
                for direction in ["forward", "backward"] {
                    let mut line = Vec::new();
                    for &value in &distinct {
                        let of: Vec<f64> = (0..ids.len())
                            .filter(|&i| models[i] == *model && directions[i] == direction && v[i] == value)
                            .map(|i| lateral[i])
                            .collect();
                        if of.is_empty() {
                            continue;
                        }
                        let mean = of.iter().sum::<f64>() / of.len() as f64;
                        let (lo, hi) = of
                            .iter()
                            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(*x), b.max(*x)));
                        line.push(format!("{value} -> {mean:.2} N"));
                        rows.push(ParamRow {
                            model: model.clone(),
                            param: p,
                            direction,
                            value,
                            experiments: of.len(),
                            mean_n: mean,
                            min_n: lo,
                            max_n: hi,
                        });
                    }
                    if !line.is_empty() {
                        summary.push(format!("{model} model, {p}, {direction}: {}", line.join(", ")));
                    }
                }
            }
        }
        if summary.is_empty() {
            summary.push(format!("{} experiments; no param takes more than one value", ids.len()));
        }
        let by_param = table::frame(vec![
            strs("model", rows.iter().map(|r| r.model.clone()).collect()),
            strs("param", rows.iter().map(|r| r.param.to_owned()).collect()),
            strs("direction", rows.iter().map(|r| r.direction.to_owned()).collect()),
            f64s("value", rows.iter().map(|r| r.value).collect()),
            i64s("experiments", rows.iter().map(|r| r.experiments as i64).collect()),
            f64s("mean_lateral_n", rows.iter().map(|r| r.mean_n).collect()),
            f64s("min_lateral_n", rows.iter().map(|r| r.min_n).collect()),
            f64s("max_lateral_n", rows.iter().map(|r| r.max_n).collect()),
        ])?;
        let runs = table::frame(vec![
            strs("experiment", ids),
            strs("model", models),
            strs("direction", directions),
            f64s("mean_speed_m_s", values["mean_speed_m_s"].clone()),
            f64s("friction_coefficient", values["friction_coefficient"].clone()),
            f64s("flange_clearance_mm", values["flange_clearance_mm"].clone()),
            f64s("rail_head_radius_mm", values["rail_head_radius_mm"].clone()),
            f64s("mean_lateral_n", lateral),
        ])?;
        Ok(StageOutput {
            tables: [("by_param".to_owned(), by_param), ("runs".to_owned(), runs)].into(),
            summary,
            ..Default::default()
        })
    }
}
