//! The track as a vehicle running on it sees it (thesis 5.2.3-5.2.4): the ideal
//! geometry's frames, curvature vector and frame rotation rate, and the four rail
//! irregularity components, all as functions of the distance sigma the vehicle has
//! travelled, in the vehicle's own orientation.
//!
//! A backward run (docs/conventions.md 1) turns the vehicle round: sigma runs towards
//! decreasing track s, the vehicle's left is the track's right, so the frames are
//! turned by 180 deg about z and the rails swap sides (lateral components change sign).
//! Everything is sampled once on a uniform grid; positions and rails are interpolated
//! by cubic Catmull-Rom splines (continuous slopes), frame quantities linearly.

use crate::math;
use nalgebra::{Matrix3, Vector3};

use crate::models::jet::{Jet, M3, V3};
use crate::models::track::{rot_x, rot_y, rot_z, Track};

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    Forward,
    Backward,
}

impl Direction {
    /// +1 where track s grows with the distance run, -1 where it falls.
    pub fn sign(self) -> f64 {
        match self {
            Direction::Forward => 1.0,
            Direction::Backward => -1.0,
        }
    }

    /// As an experiment entry spells it.
    pub fn name(self) -> &'static str {
        match self {
            Direction::Forward => "forward",
            Direction::Backward => "backward",
        }
    }
}

/// Rail irregularities on a uniform track-s grid (m): Eq. 5.6's components.
#[derive(Debug, Clone)]
pub struct RailGrid {
    pub s0_m: f64,
    pub step_m: f64,
    pub y_left_m: Vec<f64>,
    pub y_right_m: Vec<f64>,
    pub z_left_m: Vec<f64>,
    pub z_right_m: Vec<f64>,
}

/// Values, first and second derivatives of the four rail components (vehicle frame).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Rails {
    pub y_left: [f64; 3],
    pub y_right: [f64; 3],
    pub z_left: [f64; 3],
    pub z_right: [f64; 3],
}

/// The track frame at sigma, in the vehicle's orientation.
#[derive(Debug, Clone, Copy)]
pub struct TrackFrame {
    pub position: Vector3<f64>,
    pub rotation: Matrix3<f64>,
    /// A^T d2R/dsigma2: (0, horizontal curvature, vertical curvature) nearly.
    pub curvature: Vector3<f64>,
    /// Axial vector of A^T dA/dsigma: twist, pitch and yaw rate per metre.
    pub rate: Vector3<f64>,
    /// d(rate)/dsigma.
    pub rate_slope: Vector3<f64>,
}

/// Catmull-Rom weights of the four neighbouring samples at one point, for the value and
/// both derivatives: computed once and applied to every sampled quantity there.
struct Weights {
    index: [usize; 4],
    w: [[f64; 4]; 3],
}

impl Weights {
    fn new(n: usize, x0: f64, dx: f64, x: f64) -> Weights {
        let u = ((x - x0) / dx).clamp(0.0, (n - 1) as f64 - 1e-12);
        let i = (u.floor() as usize).min(n.saturating_sub(2));
        let t = u - i as f64;
        let (t2, t3) = (t * t, t * t * t);
        // Hermite basis h00, h10, h01, h11 and their derivatives, then the tangents
        // m1 = (p2 - p0)/2, m2 = (p3 - p1)/2 folded in
        let fold = |h00: f64, h10: f64, h01: f64, h11: f64| [-0.5 * h10, h00 - 0.5 * h11, h01 + 0.5 * h10, 0.5 * h11];
        let value = fold(2.0 * t3 - 3.0 * t2 + 1.0, t3 - 2.0 * t2 + t, -2.0 * t3 + 3.0 * t2, t3 - t2);
        let d1 = fold(
            6.0 * t2 - 6.0 * t,
            3.0 * t2 - 4.0 * t + 1.0,
            -6.0 * t2 + 6.0 * t,
            3.0 * t2 - 2.0 * t,
        );
        let d2 = fold(12.0 * t - 6.0, 6.0 * t - 4.0, -12.0 * t + 6.0, 6.0 * t - 2.0);
        let clamp = |k: isize| (i as isize + k).clamp(0, n as isize - 1) as usize;
        Weights {
            index: [clamp(-1), clamp(0), clamp(1), clamp(2)],
            w: [value, d1.map(|c| c / dx), d2.map(|c| c / (dx * dx))],
        }
    }

    /// The value (0) or the first or second derivative of the samples `v` at the point.
    fn derivative(&self, d: usize, v: &[f64]) -> f64 {
        (0..4).map(|k| self.w[d][k] * v[self.index[k]]).sum()
    }

    /// The four neighbouring records of the run's grid.
    fn neighbours<'a>(&self, points: &'a [Sampled]) -> [&'a Sampled; 4] {
        self.index.map(|i| &points[i])
    }

    /// `derivative` of one column of the records `neighbours` gave.
    fn derivative_of(&self, d: usize, rows: &[&Sampled; 4], column: usize) -> f64 {
        (0..4).map(|k| self.w[d][k] * rows[k][column]).sum()
    }
}

/// What the models read of the grid at every evaluation, one record per point: the
/// position (`POSITION`..+3), the curvature vector (`CURVATURE`..+3), the rotation rate
/// (`RATE`..+3) and the four rails (`RAILS`..+4, as `Rails` orders them). A lookup's
/// four neighbours are then four records, not thirteen columns.
type Sampled = [f64; 13];
const POSITION: usize = 0;
const CURVATURE: usize = 3;
const RATE: usize = 6;
const RAILS: usize = 9;

/// The matrix of the cross product with v.
fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

fn axial(m: &Matrix3<f64>) -> Vector3<f64> {
    Vector3::new(
        0.5 * (m[(2, 1)] - m[(1, 2)]),
        0.5 * (m[(0, 2)] - m[(2, 0)]),
        0.5 * (m[(1, 0)] - m[(0, 1)]),
    )
}

pub struct RunTrack {
    direction: Direction,
    s_start_m: f64,
    sigma0_m: f64,
    step_m: f64,
    /// Positions, the components of the curvature vector and of the rotation rate,
    /// and the rails, per grid point: all interpolated by cubics, so that the forces
    /// they drive have no kinks at grid nodes.
    points: Vec<Sampled>,
    rotation: Vec<Matrix3<f64>>,
    /// The frame's angles per grid point, A = R_z(heading) R_y(pitch) R_x(roll) in the
    /// vehicle's orientation: for the 3D model, which differentiates the frame exactly
    /// (`pose_jet`).
    angles: [Vec<f64>; 3],
}

impl RunTrack {
    /// Samples sigma from `sigma_from_m` to `sigma_to_m` (the bodies ahead of and
    /// behind the reference wheelset included) for a run starting at track s
    /// `s_start_m`. Without rails the track is ideal.
    pub fn new(
        track: &Track,
        rails: Option<&RailGrid>,
        direction: Direction,
        s_start_m: f64,
        sigma_from_m: f64,
        sigma_to_m: f64,
        step_m: f64,
    ) -> RunTrack {
        let sign = direction.sign();
        let turn = Matrix3::from_diagonal(&Vector3::new(sign, sign, 1.0));
        let n = ((sigma_to_m - sigma_from_m) / step_m).ceil() as usize + 1;
        let sig: Vec<f64> = (0..n).map(|i| sigma_from_m + i as f64 * step_m).collect();
        let s_of = |sigma: f64| (s_start_m + sign * sigma).clamp(track.s_start(), track.s_end());
        // every point's record filled in place: position here, curvature and rate from
        // the positions and frames below, then the rails
        let mut points: Vec<Sampled> = vec![[0.0; 13]; n];
        let mut rotation = Vec::with_capacity(n);
        let mut angles: [Vec<f64>; 3] = Default::default();
        for (record, &sg) in points.iter_mut().zip(&sig) {
            let placed = track.placement(s_of(sg));
            record[POSITION..POSITION + 3].copy_from_slice(placed.position.as_slice());
            rotation.push(placed.frame() * turn);
            // the track frame is R_z(heading) R_y(-atan(slope)) R_x(roll); turned round by
            // R_z(pi), R_y(a) R_x(b) R_z(pi) = R_z(pi) R_y(-a) R_x(-b)
            let (heading, pitch, roll) = (placed.heading_rad, -math::atan(placed.slope), placed.roll_rad);
            let (heading, pitch, roll) = match direction {
                Direction::Forward => (heading, pitch, roll),
                Direction::Backward => (heading + std::f64::consts::PI, -pitch, -roll),
            };
            angles[0].push(heading);
            angles[1].push(pitch);
            angles[2].push(roll);
        }
        for i in 0..n {
            let (a, b) = (i.saturating_sub(1), (i + 1).min(n - 1));
            let span = (b - a) as f64 * step_m;
            // second differences of the positions: exact for the sampled curve
            let p = |j: usize, k: usize| points[j][POSITION + k];
            let d2 = Vector3::from_fn(|k, _| (p(b, k) - 2.0 * p(i, k) + p(a, k)) / (0.25 * span * span));
            let c = rotation[i].transpose() * if b - a == 2 { d2 } else { Vector3::zeros() };
            let r = axial(&(rotation[i].transpose() * (rotation[b] - rotation[a]) / span));
            points[i][CURVATURE..CURVATURE + 3].copy_from_slice(c.as_slice());
            points[i][RATE..RATE + 3].copy_from_slice(r.as_slice());
        }
        for (record, &sg) in points.iter_mut().zip(&sig) {
            let s = s_start_m + sign * sg;
            let v = rails.map_or([0.0; 4], |r| {
                let inside = s >= r.s0_m && s <= r.s0_m + (r.y_left_m.len().max(1) - 1) as f64 * r.step_m;
                if !inside {
                    return [0.0; 4];
                }
                let w = Weights::new(r.y_left_m.len(), r.s0_m, r.step_m, s);
                let at = |c: &[f64]| w.derivative(0, c);
                let (yl, yr, zl, zr) = (at(&r.y_left_m), at(&r.y_right_m), at(&r.z_left_m), at(&r.z_right_m));
                match direction {
                    Direction::Forward => [yl, yr, zl, zr],
                    // turned round: the vehicle's left rail is the track's right one, and
                    // lateral offsets point the other way
                    Direction::Backward => [-yr, -yl, zr, zl],
                }
            });
            record[RAILS..RAILS + 4].copy_from_slice(&v);
        }
        RunTrack {
            direction,
            s_start_m,
            sigma0_m: sigma_from_m,
            step_m,
            points,
            rotation,
            angles,
        }
    }

    /// Lets the rail irregularities begin ahead of where the run starts: none up to
    /// `from_sigma_m` (the bogie's footprint at the start), then rising by a raised
    /// cosine to their full size over `length_m`. The start is then the bogie on the
    /// ideal track, whose balance always exists (centred, no creep on a tangent, at rest
    /// or rolling), where the irregularities under it may leave more yaw moment than
    /// the creep and the friction hold (docs/conventions.md, section 6: the start).
    pub fn fade_in_rails(&mut self, from_sigma_m: f64, length_m: f64) {
        for (i, record) in self.points.iter_mut().enumerate() {
            let sigma = self.sigma0_m + i as f64 * self.step_m;
            let weight = if sigma <= from_sigma_m {
                0.0
            } else if length_m > 0.0 && sigma < from_sigma_m + length_m {
                0.5 * (1.0 - math::cos(std::f64::consts::PI * (sigma - from_sigma_m) / length_m))
            } else {
                1.0
            };
            for v in &mut record[RAILS..RAILS + 4] {
                *v *= weight;
            }
        }
    }

    pub fn direction(&self) -> Direction {
        self.direction
    }

    /// Track arc length at sigma.
    pub fn s_track(&self, sigma_m: f64) -> f64 {
        match self.direction {
            Direction::Forward => self.s_start_m + sigma_m,
            Direction::Backward => self.s_start_m - sigma_m,
        }
    }

    fn locate(&self, sigma: f64) -> (usize, f64) {
        let n = self.rotation.len();
        let u = ((sigma - self.sigma0_m) / self.step_m).clamp(0.0, (n - 1) as f64 - 1e-12);
        let i = (u.floor() as usize).min(n - 2);
        (i, u - i as f64)
    }

    /// The track frame and the rails at sigma, sharing one interpolation.
    pub fn at(&self, sigma_m: f64) -> (TrackFrame, Rails) {
        let w = Weights::new(self.rotation.len(), self.sigma0_m, self.step_m, sigma_m);
        let rows = w.neighbours(&self.points);
        (self.frame_with(sigma_m, &w, &rows), Self::rails_with(&w, &rows))
    }

    fn rails_with(w: &Weights, rows: &[&Sampled; 4]) -> Rails {
        let r = |k: usize| std::array::from_fn(|d| w.derivative_of(d, rows, RAILS + k));
        Rails {
            y_left: r(0),
            y_right: r(1),
            z_left: r(2),
            z_right: r(3),
        }
    }

    pub fn frame(&self, sigma_m: f64) -> TrackFrame {
        let w = Weights::new(self.rotation.len(), self.sigma0_m, self.step_m, sigma_m);
        self.frame_with(sigma_m, &w, &w.neighbours(&self.points))
    }

    fn frame_with(&self, sigma_m: f64, w: &Weights, rows: &[&Sampled; 4]) -> TrackFrame {
        let (i, f) = self.locate(sigma_m);
        // only the rows the frame uses: this runs several times per right-hand side
        let of = |d: usize, column: usize| w.derivative_of(d, rows, column);
        TrackFrame {
            position: Vector3::from_fn(|k, _| of(0, POSITION + k)),
            rotation: self.rotation[i] * (1.0 - f) + self.rotation[i + 1] * f,
            curvature: Vector3::from_fn(|k, _| of(0, CURVATURE + k)),
            rate: Vector3::from_fn(|k, _| of(0, RATE + k)),
            rate_slope: Vector3::from_fn(|k, _| of(1, RATE + k)),
        }
    }

    /// The track frame's origin and rotation at a distance given as a jet (the 3D
    /// model's body coordinates): the sampled positions and angles interpolated by the
    /// same cubics, so that their derivatives are the interpolants' own, exactly.
    pub fn pose_jet(&self, sigma: Jet) -> (V3, M3) {
        let w = Weights::new(self.rotation.len(), self.sigma0_m, self.step_m, sigma.v);
        let rows = w.neighbours(&self.points);
        let at = |column: usize| {
            let of = |d: usize| w.derivative_of(d, &rows, column);
            sigma.chain(of(0), of(1), of(2))
        };
        let position = V3([at(POSITION), at(POSITION + 1), at(POSITION + 2)]);
        // A = R_z(heading) R_y(pitch) R_x(roll) and its first two derivatives in s, in
        // plain matrices (each angle's rotation R has R' = R K a', R'' = R K^2 a'^2 +
        // R K a'' for its axis' K), then each entry carried by the distance's jet
        let factor = |axis: usize, v: &[f64]| {
            let (a, a1, a2) = (w.derivative(0, v), w.derivative(1, v), w.derivative(2, v));
            let (r, k) = match axis {
                0 => (rot_x(a), skew(&Vector3::x())),
                1 => (rot_y(a), skew(&Vector3::y())),
                _ => (rot_z(a), skew(&Vector3::z())),
            };
            let rk = r * k;
            (r, rk * a1, rk * k * (a1 * a1) + rk * a2)
        };
        let (z, z1, z2) = factor(2, &self.angles[0]);
        let (y, y1, y2) = factor(1, &self.angles[1]);
        let (x, x1, x2) = factor(0, &self.angles[2]);
        let value = z * y * x;
        let first = z1 * y * x + z * y1 * x + z * y * x1;
        let second = z2 * y * x + z * y2 * x + z * y * x2 + (z1 * y1 * x + z1 * y * x1 + z * y1 * x1) * 2.0;
        let mut rotation = M3::default();
        for i in 0..3 {
            for j in 0..3 {
                rotation.0[i][j] = sigma.chain(value[(i, j)], first[(i, j)], second[(i, j)]);
            }
        }
        (position, rotation)
    }

    /// The four rail components (y left, y right, z left, z right) at a jet distance.
    pub fn rails_jet(&self, sigma: Jet) -> [Jet; 4] {
        let w = Weights::new(self.rotation.len(), self.sigma0_m, self.step_m, sigma.v);
        let rows = w.neighbours(&self.points);
        std::array::from_fn(|k| {
            let of = |d: usize| w.derivative_of(d, &rows, RAILS + k);
            sigma.chain(of(0), of(1), of(2))
        })
    }

    pub fn rails(&self, sigma_m: f64) -> Rails {
        let w = Weights::new(self.rotation.len(), self.sigma0_m, self.step_m, sigma_m);
        Self::rails_with(&w, &w.neighbours(&self.points))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::track::{thesis_optimised_horizontal, thesis_optimised_vertical};

    #[test]
    fn the_vehicle_sees_curvature_and_cant_of_its_own_sign_in_both_directions() {
        let track = Track::new(&thesis_optimised_horizontal(), &thesis_optimised_vertical(), 0.1279).unwrap();
        let fwd = RunTrack::new(&track, None, Direction::Forward, 0.0, -0.5, 88.0, 0.005);
        // the 6 m curve turns left going forward (kappa > 0), right going backward
        let k_fwd = fwd.frame(66.0).curvature.y;
        assert!((k_fwd - track.curvature(66.0)).abs() < 2e-3 * k_fwd.abs(), "{k_fwd}");
        assert!((fwd.frame(66.0).rate.z - track.curvature(66.0)).abs() < 1e-3 * k_fwd.abs());
        let bwd = RunTrack::new(&track, None, Direction::Backward, 87.0, -0.5, 88.0, 0.005);
        let k_bwd = bwd.frame(87.0 - 66.0).curvature.y;
        assert!((k_bwd + k_fwd).abs() < 2e-3 * k_fwd.abs(), "{k_bwd}");
        // the outer rail is raised either way: the frame's z axis leans into the curve
        let lean = |t: &RunTrack, s: f64| (t.frame(s).rotation * Vector3::z()).dot(&(t.frame(s).rotation * Vector3::y()));
        assert!(lean(&fwd, 66.0).abs() < 1e-12);
        let up_y_fwd = (fwd.frame(66.0).rotation.transpose() * Vector3::z()).y;
        let up_y_bwd = (bwd.frame(21.0).rotation.transpose() * Vector3::z()).y;
        // global up seen in the track frame tilts towards the curve's outside...
        assert!(up_y_fwd < 0.0 && up_y_bwd > 0.0, "{up_y_fwd} {up_y_bwd}");
        assert_eq!(bwd.s_track(21.0), 66.0);
    }

    #[test]
    fn backward_rails_swap_sides_and_change_lateral_sign() {
        let track = Track::new(&thesis_optimised_horizontal(), &thesis_optimised_vertical(), 0.1279).unwrap();
        let n = 9000;
        let grid = RailGrid {
            s0_m: 0.0,
            step_m: 0.01,
            y_left_m: (0..n).map(|i| 1e-3 * math::sin(i as f64 * 0.01)).collect(),
            y_right_m: vec![2e-4; n],
            z_left_m: vec![-1e-4; n],
            z_right_m: vec![3e-4; n],
        };
        let bwd = RunTrack::new(&track, Some(&grid), Direction::Backward, 87.0, 0.0, 10.0, 0.005);
        let r = bwd.rails(2.0);
        assert!((r.y_left[0] + 2e-4).abs() < 1e-12 && (r.z_left[0] - 3e-4).abs() < 1e-12 && (r.z_right[0] + 1e-4).abs() < 1e-12);
        assert!((r.y_right[0] + 1e-3 * math::sin(85f64)).abs() < 1e-8, "{}", r.y_right[0]);
    }
}
