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
        let calls = simulation_run::ModelCalls {
            model: Model::Full3d,
            run: |setup: &simulation_run::RunSetup| {
                multibody3d::run(
                    &setup.vehicle,
                    &setup.run,
                    setup.speed.clone(),
                    setup.gauge_m,
                    setup.duration_s,
                    &setup.integration(),
                )
            },
            resume: |setup: &simulation_run::RunSetup, state: &[f64], t0_s: f64, t_end_s: f64| {
                multibody3d::resume(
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
            front_lateral_state: multibody3d::FRONT_LATERAL_STATE,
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
        // (the projection's threshold bounds the summary's constraint violation whatever
        // the model does, so this guards the projection only: multibody3d's
        // `without_the_stabilisation_...` test checks that Baumgarte's terms hold the
        // knife edges without one)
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

    /// An ensemble of one member is the single run: the forces, the motion and member
    /// 0's columns of the summary are those of a larger ensemble's member 0, byte for
    /// byte; it has a mean (member 0's) and no spread.
    #[test]
    fn an_ensemble_of_one_member_gives_the_tables_of_a_single_run() {
        let run = |members: usize| {
            let mut p = params(Direction::Forward);
            p.ensemble_members = members;
            Simulation3d::run(&p, &inputs()).unwrap()
        };
        let (one, four) = (run(1), run(4));
        for name in ["forces", "motion"] {
            assert_eq!(
                table::parquet_bytes(&one.tables[name]).unwrap(),
                table::parquet_bytes(&four.tables[name]).unwrap(),
                "{name}"
            );
        }
        let t = |out: &StageOutput, name: &str| Table {
            source: name.into(),
            frame: out.tables[name].clone(),
        };
        let (s1, s4) = (t(&one, "summary"), t(&four, "summary"));
        for c in s1.frame.get_column_names() {
            let same = s1.frame.column(c).unwrap().equals_missing(s4.frame.column(c).unwrap());
            let ensemble = c.contains("ensemble") || c.ends_with("_sd_n") || c.ends_with("_se_n") && c != "mean_lateral_single_run_se_n";
            assert!(same || ensemble, "summary column {c} differs");
        }
        let member_0 = table::f64_column(&s1, "mean_lateral_instrumented_n").unwrap()[0];
        assert_eq!(
            table::optional_f64_column(&s1, "mean_lateral_ensemble_n").unwrap()[0],
            Some(member_0)
        );
        assert_eq!(table::optional_f64_column(&s1, "mean_lateral_sd_n").unwrap()[0], None);
        assert_eq!(table::i64_column(&s1, "ensemble_members").unwrap()[0], 1);
        assert_eq!(table::i64_column(&s4, "ensemble_members").unwrap()[0], 4);
        let (m1, m4) = (t(&one, "members"), t(&four, "members"));
        assert_eq!(m1.frame.height(), 1);
        assert_eq!(m4.frame.height(), 4);
        assert!(m1.frame.equals_missing(&m4.frame.head(Some(1))), "member 0's row");
        // the later members are set apart, each by its own draw, and run over the core
        let perturbation = table::f64_column(&m4, "perturbation_m").unwrap();
        assert!(
            perturbation[1..].iter().all(|p| p.abs() > 0.0 && p.abs() < 1e-8),
            "{perturbation:?}"
        );
        assert!(table::optional_f64_column(&m4, "mean_lateral_instrumented_n")
            .unwrap()
            .iter()
            .all(Option::is_some));
        let band = t(&four, "ensemble_band");
        let (low, high) = (
            table::f64_column(&band, "front_left_lateral_min_n").unwrap(),
            table::f64_column(&band, "front_left_lateral_max_n").unwrap(),
        );
        assert!(band.frame.height() > 10 && low.iter().zip(&high).all(|(l, h)| l <= h));
    }

    #[test]
    fn a_diverging_model_is_an_error_naming_the_time_and_the_place() {
        let mut p = params(Direction::Forward);
        p.vehicle.spring_damping_n_s_per_m = -3000.0;
        let e = Simulation3d::run(&p, &inputs()).unwrap_err().to_string();
        assert!(e.contains("experiment t") && e.contains("t = ") && e.contains("s = "), "{e}");
    }
}
