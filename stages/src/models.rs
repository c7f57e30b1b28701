//! Shared railway models: plain, tested libraries the stages (and the twin) use.

pub mod contact;
pub mod ensemble;
pub mod forces;
pub mod fourier;
pub mod jet;
pub mod lsq;
pub mod meter;
pub mod motion;
pub mod multibody3d;
pub mod ode;
pub mod rails;
pub mod rigid;
pub mod run_sample;
pub mod run_track;
pub mod signal;
pub mod suspension;
pub mod track;
pub mod vehicle;
pub mod vehicle_models;
pub mod vehicle_params;

#[cfg(test)]
mod classical;
#[cfg(test)]
mod comparison;
#[cfg(test)]
pub(crate) mod test_tracks;
