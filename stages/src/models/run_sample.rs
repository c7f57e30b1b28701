//! What a vehicle model gives at each output sample, whichever model ran: every wheel's
//! contact forces, the bodies' motion in their track frames and what the two IMUs
//! read. The simulation stages turn a run of these into their tables, so that both
//! models write the same schema.

/// What one wheel's contact gives, for the outputs.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct WheelContact {
    pub normal_n: f64,
    pub flange_n: f64,
    /// Along the wheelset axle, > 0 from the rail towards the track centre (docs/conventions.md 1).
    pub lateral_n: f64,
    pub lateral_flange_n: f64,
    pub longitudinal_n: f64,
    /// Along the wheelset's vertical.
    pub vertical_n: f64,
    /// Contact coordinate on the tread (s_l, s_r of Eq. 5.15), > 0 outwards on the left.
    pub tread_position_m: f64,
    /// |creep force| on the tread, <= mu N by construction.
    pub tangential_n: f64,
    pub saturation: f64,
}

/// The bodies' motion, each in its own track frame (y lateral, z vertical from the
/// reference geometry, angles relative to the track frame).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BodyMotion {
    pub rear_y_m: f64,
    pub rear_yaw_rad: f64,
    pub front_y_m: f64,
    pub front_yaw_rad: f64,
    pub front_roll_rad: f64,
    pub frame_y_m: f64,
    pub frame_z_m: f64,
    pub frame_roll_rad: f64,
    pub frame_pitch_rad: f64,
    pub frame_yaw_rad: f64,
}

/// Everything a model computed at one output sample.
#[derive(Debug, Clone, Copy, Default)]
pub struct Snapshot {
    pub t_s: f64,
    /// Distance run by the rear wheelset.
    pub sigma_m: f64,
    pub speed_m_s: f64,
    /// [wheelset: rear, front][side: left, right] in the vehicle's own sides.
    pub wheels: [[WheelContact; 2]; 2],
    pub motion: BodyMotion,
    /// Specific force (m/s2) and angular velocity (rad/s) of the two IMUs in their
    /// body axes: the front-left bearing box and the frame's centre.
    pub imu_box: [f64; 6],
    pub imu_frame: [f64; 6],
    /// The front (instrumented) wheelset's rolling angle since the start (rad), the
    /// front encoder's shaft; NaN in a model without a spin coordinate (the reduced
    /// one rolls its wheels at V / r0).
    pub front_wheel_angle_rad: f64,
}

/// Which vehicle model runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize)]
pub enum Model {
    /// Thesis 5.2: weakly coupled vertical and lateral dynamics.
    #[serde(rename = "reduced")]
    Reduced,
    /// Thesis 5.3: the full 3D multibody model.
    #[serde(rename = "full_3d")]
    Full3d,
}

impl Model {
    pub const ALL: [Model; 2] = [Model::Reduced, Model::Full3d];

    /// As the tables and the YAML name it.
    pub fn name(self) -> &'static str {
        match self {
            Model::Reduced => "reduced",
            Model::Full3d => "full_3d",
        }
    }

    pub fn from_name(name: &str) -> Option<Model> {
        Model::ALL.into_iter().find(|m| m.name() == name)
    }
}

/// What a model returns: its output samples, the model's state at each of them (to
/// run on from, as an ensemble's later members do), the integrator's statistics and
/// the largest contact constraint violation over the samples (m).
pub struct ModelRun {
    pub samples: Vec<Snapshot>,
    pub states: Vec<Vec<f64>>,
    pub stats: crate::models::ode::Stats,
    pub max_constraint_violation_m: f64,
}

/// Why a model could not run.
#[derive(Debug)]
pub enum RunFailure {
    /// No static equilibrium to start from.
    Start(String),
    Integration(crate::models::ode::OdeError),
}

impl std::fmt::Display for RunFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RunFailure::Start(m) => write!(f, "no static start: {m}"),
            RunFailure::Integration(e) => write!(f, "{e}"),
        }
    }
}

/// How a run is integrated: the largest step, and the relative tolerance where it is
/// not the model's own default.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Integration {
    pub max_step_s: f64,
    pub relative_tolerance: Option<f64>,
    /// Output sampling.
    pub output_step_s: f64,
}
