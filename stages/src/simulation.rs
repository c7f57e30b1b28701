//! Stage `simulation` (thesis 5.2, 5.4; docs/conventions.md 4, 5): the weakly coupled
//! multibody model of the scaled bogie (`models/vehicle.rs`) run over the optimised
//! track with its measured irregularities, once per experiment (`foreach:
//! experiments` gives `simulation@<id>`), as `simulation_run.rs` sets it up.

use crate::api::{InputDecl, Inputs, OutputDecl, Stage, StageError, StageOutput};
use crate::models::vehicle;
use crate::simulation_run::{self, Model, Params};

pub struct Simulation;

impl Stage for Simulation {
    const KIND: &'static str = "simulation";
    const DOC: &'static str = "multibody simulation of the scaled bogie over the track (reduced model, thesis 5.2), per experiment";
    const MODULE: &'static str = "simulation.rs";
    const INPUTS: &'static [InputDecl] = simulation_run::INPUTS;
    const OUTPUTS: &'static [OutputDecl] = simulation_run::OUTPUTS;
    type Params = Params;

    fn canonicalize(params: Params) -> Result<Params, String> {
        simulation_run::canonicalize(params)
    }

    fn run(params: &Params, inputs: &Inputs) -> Result<StageOutput, StageError> {
        let calls = simulation_run::ModelCalls {
            model: Model::Reduced,
            run: |setup: &simulation_run::RunSetup| {
                vehicle::run(
                    &setup.vehicle,
                    &setup.run,
                    setup.speed.clone(),
                    setup.gauge_m,
                    setup.duration_s,
                    &setup.integration(),
                )
            },
            resume: |setup: &simulation_run::RunSetup, state: &[f64], t0_s: f64, t_end_s: f64| {
                vehicle::resume(
                    &setup.vehicle,
                    &setup.run,
                    setup.speed.clone(),
                    setup.gauge_m,
                    state,
                    t0_s,
                    t_end_s,
                    &setup.integration(),
                )
            },
            front_lateral_state: vehicle::FRONT_LATERAL_STATE,
        };
        simulation_run::run_experiment(params, inputs, calls)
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
        let a = Simulation::run(&params(Direction::Forward), &inputs()).unwrap();
        let b = Simulation::run(&params(Direction::Forward), &inputs()).unwrap();
        for name in ["forces", "motion", "summary"] {
            assert_eq!(
                table::parquet_bytes(&a.tables[name]).unwrap(),
                table::parquet_bytes(&b.tables[name]).unwrap(),
                "{name}"
            );
        }
        let back = Simulation::run(&params(Direction::Backward), &inputs()).unwrap();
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
        // dampers that feed energy in: the frame's bounce grows without bound
        p.vehicle.spring_damping_n_s_per_m = -3000.0;
        let e = Simulation::run(&p, &inputs()).unwrap_err().to_string();
        assert!(e.contains("experiment t") && e.contains("t = ") && e.contains("s = "), "{e}");
        let mut p = params(Direction::Forward);
        p.experiment.ramp_up_m = 20.0;
        p.experiment.ramp_down_m = 20.0;
        let e = Simulation::run(&p, &inputs()).unwrap_err().to_string();
        assert!(e.contains("do not fit"), "{e}");
    }
}
