//! The primary suspension of the scaled bogie (thesis 5.4, Tables 5.5 and 5.6 as
//! corrected in docs/conventions.md 4): eight coil springs with dampers, two per
//! bearing box, and four traction rods, each between a point of a wheelset's bearing
//! box and a point of the frame. Both vehicle models (the reduced one of 5.2 and the
//! 3D one of 5.3) build the same elements from the same `VehicleParams` and apply the
//! same force law; they differ only in how they move the bodies.

use nalgebra::{Matrix3, Vector3};

use crate::models::vehicle_params::VehicleParams;

/// One suspension element between wheelset `wheelset` (0 rear, 1 front) and the frame.
#[derive(Debug, Clone)]
pub struct Element {
    pub wheelset: usize,
    /// Attachment on the bearing box, from the wheelset centre (its non-spinning axes).
    pub on_wheelset: Vector3<f64>,
    /// Attachment on the frame, from the frame's centre of gravity.
    pub on_frame: Vector3<f64>,
    pub kind: ElementKind,
}

#[derive(Debug, Clone, Copy)]
pub enum ElementKind {
    /// Reference vector frame point - wheelset point at the reference geometry, in
    /// frame axes; the free length is along z.
    Spring {
        reference: Vector3<f64>,
    },
    Rod {
        free_length: f64,
    },
}

/// Offsets of the bodies along the track from the rear wheelset: rear wheelset, front
/// wheelset, frame (Table 5.3).
pub fn body_offsets(p: &VehicleParams) -> [f64; 3] {
    [0.0, p.wheelbase_m, p.frame_cg_x_m]
}

/// The elements at the reference geometry: wheelset centres at the nominal radius above
/// the rails, the frame's centre of gravity `frame_cg_z_m` above them.
pub fn elements(p: &VehicleParams) -> Vec<Element> {
    let x = body_offsets(p);
    let centre = |b: usize| -> Vector3<f64> {
        if b < 2 {
            Vector3::new(x[b], 0.0, p.nominal_radius_m)
        } else {
            Vector3::new(x[2], 0.0, p.nominal_radius_m + p.frame_cg_z_m)
        }
    };
    let mut elements = Vec::new();
    for w in 0..2 {
        for sx in [-1.0, 1.0] {
            for sy in [-1.0, 1.0] {
                let [ux, uy, uz] = p.spring_wheelset_point_m;
                let on_wheelset = Vector3::new(sx * ux, sy * uy, uz);
                let [fx, fy, fz] = p.spring_frame_point_m;
                // frame points sit above the wheelset's, relative to the frame's CG
                let on_frame = Vector3::new(x[w] - x[2] + sx * fx, sy * fy, fz);
                let reference = (centre(2) + on_frame) - (centre(w) + on_wheelset);
                elements.push(Element {
                    wheelset: w,
                    on_wheelset,
                    on_frame,
                    kind: ElementKind::Spring { reference },
                });
            }
        }
        for sy in [-1.0, 1.0] {
            let [ux, uy, uz] = p.rod_wheelset_point_m;
            let on_wheelset = Vector3::new(ux, sy * uy, uz);
            let [fx, fy, fz] = p.rod_frame_point_m;
            let mirror = if w == 0 { 1.0 } else { -1.0 };
            let on_frame = Vector3::new(mirror * fx, sy * fy, fz);
            let free_length = ((centre(2) + on_frame) - (centre(w) + on_wheelset)).norm();
            elements.push(Element {
                wheelset: w,
                on_wheelset,
                on_frame,
                kind: ElementKind::Rod { free_length },
            });
        }
    }
    elements
}

impl Element {
    /// The force on the wheelset's end (global axes; the frame's end takes its
    /// opposite), from `d` = frame point - wheelset point and its rate, both global, and
    /// the frame's axes. A spring is stiff `k` along the frame's z (with its damper)
    /// and `spring_shear_ratio` k across, about its reference geometry; a rod acts along
    /// its line, free at its reference length.
    pub fn force(&self, p: &VehicleParams, d: &Vector3<f64>, d_rate: &Vector3<f64>, frame_axes: &Matrix3<f64>) -> Vector3<f64> {
        match self.kind {
            ElementKind::Spring { .. } => {
                let local = frame_axes.transpose() * d;
                let local_rate = frame_axes.transpose() * d_rate;
                frame_axes * self.force_in_frame_axes(p, &local, &local_rate)
            }
            ElementKind::Rod { .. } => self.force_in_frame_axes(p, d, d_rate),
        }
    }

    /// `force` with `d` and its rate, and the force returned, in the frame's axes: what
    /// a model that works in those axes calls directly (a rod's law is the same in any
    /// axes).
    pub fn force_in_frame_axes(&self, p: &VehicleParams, d: &Vector3<f64>, d_rate: &Vector3<f64>) -> Vector3<f64> {
        match self.kind {
            ElementKind::Spring { reference } => {
                let ks = p.spring_stiffness_n_per_m * p.spring_shear_ratio;
                Vector3::new(
                    ks * (d.x - reference.x),
                    ks * (d.y - reference.y),
                    p.spring_stiffness_n_per_m * (d.z - p.spring_free_length_m) + p.spring_damping_n_s_per_m * d_rate.z,
                )
            }
            ElementKind::Rod { free_length } => {
                let len = d.norm();
                d * (p.rod_stiffness_n_per_m * (len - free_length) / len)
            }
        }
    }
}
