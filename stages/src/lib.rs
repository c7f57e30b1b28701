//! The domain half of wheelrail: one module per pipeline stage, the shared railway
//! models they use, and the small interface the engine drives them through.
//!
//! Stages are pure: tables and params in, tables out. They never see paths, hashes or
//! the lock; the engine owns those.

pub mod api;
pub mod arithmetic;
pub mod fingerprint;
pub mod identified;
pub mod math;
pub mod models;
pub mod parallel;
pub mod table;
pub mod track_tables;
pub mod wheel_calibration;

pub mod bench_calibration;
pub mod calibration;
pub mod fem_import;
pub mod geometry_fit;
pub mod irregularities;
pub mod report;
pub mod roughness;
pub mod sensitivity;
pub mod simulation;
pub mod simulation_3d;
#[cfg(test)]
mod simulation_models;
pub mod simulation_run;
pub mod simulation_summary;
pub mod station_sync;
pub mod survey_ingest;
pub mod track_run;
pub mod validation;

/// Every stage kind a `pipeline.yaml` may name with `uses:`.
pub fn registry() -> Vec<api::StageKind> {
    vec![
        api::StageKind::of::<survey_ingest::SurveyIngest>(),
        api::StageKind::of::<station_sync::StationSync>(),
        api::StageKind::of::<geometry_fit::GeometryFit>(),
        api::StageKind::of::<irregularities::Irregularities>(),
        api::StageKind::of::<fem_import::FemImport>(),
        api::StageKind::of::<roughness::Roughness>(),
        api::StageKind::of::<bench_calibration::BenchCalibration>(),
        api::StageKind::of::<track_run::TrackRun>(),
        api::StageKind::of::<simulation::Simulation>(),
        api::StageKind::of::<simulation_3d::Simulation3d>(),
        api::StageKind::of::<calibration::Calibration>(),
        api::StageKind::of::<simulation_summary::SimulationSummary>(),
        api::StageKind::of::<sensitivity::Sensitivity>(),
        api::StageKind::of::<validation::Validation>(),
        api::StageKind::of::<report::Report>(),
    ]
}
