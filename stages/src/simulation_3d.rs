//! Stage `simulation_3d` (thesis 5.3, 5.4; docs/conventions.md 4, 6): the full 3D
//! multibody model of the scaled bogie (`models/multibody3d.rs`) run over the same
//! optimised track and irregularities as `simulation`, once per experiment
//! (`simulation_3d@<id>`), at the same measured speed, with the same params and the
//! same three tables (`simulation_run.rs`), so that every consumer reads either.

use crate::api::{InputDecl, Inputs, OutputDecl, Stage, StageError, StageOutput};
use crate::models::multibody3d;
use crate::simulation_run::{self, Model, Params};

pub struct Simulation3d;

impl Stage for Simulation3d {
    const KIND: &'static str = "simulation_3d";
    const DOC: &'static str = "multibody simulation of the scaled bogie over the track (full 3D model, thesis 5.3), per experiment";
    const MODULE: &'static str = "simulation_3d.rs";
    const INPUTS: &'static [InputDecl] = simulation_run::INPUTS;
    const OUTPUTS: &'static [OutputDecl] = simulation_run::OUTPUTS;
    type Params = Params;

    fn canonicalize(params: Params) -> Result<Params, String> {
        simulation_run::canonicalize(params)
    }

    fn run(params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        simulation_run::run_experiment(params, inputs, Model::Full3d, |setup| {
            multibody3d::run(
                &setup.vehicle,
                &setup.run,
                setup.speed.clone(),
                setup.gauge_m,
                setup.duration_s,
                &setup.integration(),
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::Table;
    use crate::models::run_track::Direction;
    use crate::simulation_run::tests::{inputs, params};
    use crate::table;

    #[test]
    fn same_inputs_give_the_same_bytes_and_a_run_in_either_direction() {
        let a = Simulation3d::run(&params(Direction::Forward), &inputs()).unwrap();
        let b = Simulation3d::run(&params(Direction::Forward), &inputs()).unwrap();
        for name in ["forces", "motion", "summary"] {
            assert_eq!(
                table::parquet_bytes(&a.tables[name]).unwrap(),
                table::parquet_bytes(&b.tables[name]).unwrap(),
                "{name}"
            );
        }
        let summary = Table {
            source: "summary".into(),
            frame: a.tables["summary"].clone(),
        };
        assert_eq!(table::str_column(&summary, "model").unwrap(), ["full_3d"]);
        let violation = table::f64_column(&summary, "max_constraint_violation_m").unwrap()[0];
        assert!(violation < 1e-6, "{violation} m");
        let back = Simulation3d::run(&params(Direction::Backward), &inputs()).unwrap();
        let t = Table {
            source: "f".into(),
            frame: back.tables["forces"].clone(),
        };
        let s = table::f64_column(&t, "s_front_m").unwrap();
        assert!(s[0] > s[s.len() - 1], "backward runs towards s = 0");
    }

    #[test]
    fn a_diverging_model_is_an_error_naming_the_time_and_the_place() {
        let mut p = params(Direction::Forward);
        p.vehicle.spring_damping_n_s_per_m = -3000.0;
        let e = Simulation3d::run(&p, &inputs()).unwrap_err().to_string();
        assert!(e.contains("experiment t") && e.contains("t = ") && e.contains("s = "), "{e}");
    }
}
