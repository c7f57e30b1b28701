//! The two vehicle models side by side (thesis 5.2 and 5.3): what both must give alike,
//! and where they part. Test-only, so that neither model's code fingerprint covers the
//! other.

use crate::models::multibody3d::{self, Stabilisation, Vehicle3d, STATE};
use crate::models::ode::System;
use crate::models::run_sample::Snapshot;
use crate::models::run_track::Direction;
use crate::models::test_tracks::{profile, run_track, track, GAUGE};
use crate::models::vehicle::{self, Vehicle};
use crate::models::vehicle_params::{VehicleParams, GRAVITY_M_S2};

/// Level straight track, no irregularities, at rest: both models' wheel loads are
/// the static balance (the lever rule over the wheelbase plus each wheelset's own
/// weight) within 0.5 %, and sum to the weight.
#[test]
fn at_rest_on_level_straight_track_both_models_carry_the_static_balance() {
    let t = track(&[(0.0, 0.0, 0.0), (60.0, 0.0, 0.0)]);
    let rt = run_track(&t, Direction::Forward, 1.0);
    let p = VehicleParams::default();
    let frame_w = p.frame_mass_kg * GRAVITY_M_S2;
    let front = 0.5 * (frame_w * p.frame_cg_x_m / p.wheelbase_m + p.wheelset_mass_kg[1] * GRAVITY_M_S2);
    let rear = 0.5 * (frame_w * (1.0 - p.frame_cg_x_m / p.wheelbase_m) + p.wheelset_mass_kg[0] * GRAVITY_M_S2);
    let mut full = Vehicle3d::new(p.clone(), &rt, profile(1.0, 0.5, 10.0), GAUGE);
    let x = full.equilibrium().unwrap();
    full.record = true;
    full.rhs(0.0, &x, &mut [0.0; STATE]).unwrap();
    let mut reduced = Vehicle::new(p.clone(), &rt, profile(1.0, 0.5, 10.0), GAUGE);
    let xr = reduced.equilibrium().unwrap();
    reduced.record = true;
    reduced.rhs(0.0, &xr, &mut [0.0; vehicle::STATE]).unwrap();
    for (model, s) in [("full 3D", full.last), ("reduced", reduced.last)] {
        let total: f64 = s.wheels.iter().flatten().map(|w| w.vertical_n).sum();
        assert!((total - p.weight_n()).abs() < 1e-6 * p.weight_n(), "{model}: {total}");
        for side in 0..2 {
            for (w, expected) in [(0, rear), (1, front)] {
                let load = s.wheels[w][side].vertical_n;
                assert!(
                    ((load - expected) / expected).abs() < 0.005,
                    "{model} wheelset {w} side {side}: {load} N vs {expected} N"
                );
                assert_eq!(s.wheels[w][side].flange_n, 0.0);
            }
        }
    }
    assert!(full.contact_violation_m() < 1e-9);
}

/// The 6 m curve of the thesis (R 5.9 m, cant 5.18 mm) as one circle, the bogie
/// starting on it at rest and running up to 1 m/s: the samples of the last metres.
fn steady_curving(full: bool, stabilisation: Stabilisation) -> (Vec<Snapshot>, f64) {
    let k = 1.0 / 5.9;
    let t = track(&[(0.0, k, 5.18), (34.0, k, 5.18)]);
    let rt = run_track(&t, Direction::Forward, 1.0);
    let p = VehicleParams::default();
    let speed = profile(1.0, 1.0, 31.0);
    let end = speed.duration_s() - 1.0;
    // the rear wheelset, guided by no flange, takes tens of metres to find its place
    let keep = |s: &Snapshot| (27.0..29.0).contains(&s.sigma_m);
    if full {
        let mut v = Vehicle3d::new(p, &rt, speed, GAUGE);
        v.stabilisation = stabilisation;
        let x = v.equilibrium().unwrap();
        let run = multibody3d::simulate(&mut v, &x, 0.0, end, 5e-3, &multibody3d::default_options(5e-3)).unwrap();
        (run.samples.into_iter().filter(keep).collect(), run.max_constraint_violation_m)
    } else {
        let mut v = Vehicle::new(p, &rt, speed, GAUGE);
        let x = v.equilibrium().unwrap();
        let (samples, _) = vehicle::simulate(&mut v, &x, 0.0, end, 5e-3, &vehicle::default_options(5e-3)).unwrap();
        (samples.into_iter().map(|s| s.snapshot).filter(keep).collect(), 0.0)
    }
}

fn mean(samples: &[Snapshot], f: impl Fn(&Snapshot) -> f64) -> f64 {
    samples.iter().map(&f).sum::<f64>() / samples.len() as f64
}

#[test]
fn in_steady_curving_both_models_settle_with_the_outer_front_wheel_on_its_flange() {
    let (full, violation) = steady_curving(true, Stabilisation::DEFAULT);
    let (reduced, _) = steady_curving(false, Stabilisation::DEFAULT);
    assert!(full.len() > 300 && reduced.len() > 300);
    let names = ["rear left", "rear right", "front left", "front right"];
    eprintln!("steady curving, R 5.9 m at 1 m/s: lateral (normal, flange) force per wheel, N");
    for (i, name) in names.iter().enumerate() {
        let (w, side) = (i / 2, i % 2);
        let show = |s: &[Snapshot]| {
            (
                mean(s, |x| x.wheels[w][side].lateral_n),
                mean(s, |x| x.wheels[w][side].normal_n),
                mean(s, |x| x.wheels[w][side].flange_n),
            )
        };
        let (a, b) = (show(&full), show(&reduced));
        eprintln!(
            "  {name:>11}: full 3D {:6.2} ({:6.2}, {:5.2})   reduced {:6.2} ({:6.2}, {:5.2})",
            a.0, a.1, a.2, b.0, b.1, b.2
        );
    }
    for samples in [&full, &reduced] {
        // settled: the instrumented and the flanging wheel's lateral force hold still,
        // no drift between the two halves of the stretch and a scatter below 0.5 N (the
        // 3D model's flange contact keeps a chaotic jitter, sd 0.24 N, peaks 0.53 N)
        for side in 0..2 {
            let f: Vec<f64> = samples.iter().map(|s| s.wheels[1][side].lateral_n).collect();
            let mean_of = |f: &[f64]| f.iter().sum::<f64>() / f.len() as f64;
            let m = mean_of(&f);
            let sd = (f.iter().map(|x| (x - m).powi(2)).sum::<f64>() / f.len() as f64).sqrt();
            let (first, second) = f.split_at(f.len() / 2);
            let drift = mean_of(second) - mean_of(first);
            assert!(
                sd < 0.5 && drift.abs() < 0.25,
                "front wheel {side}: sd {sd} N, drift {drift} N about {m} N"
            );
        }
        // a left-hand curve: the outer rail is the right one
        assert!(mean(samples, |s| s.wheels[1][1].flange_n) > 5.0);
        assert!(samples.iter().all(|s| s.wheels[1][0].flange_n == 0.0));
    }
    let (a, b) = (
        mean(&full, |s| s.wheels[1][1].lateral_n),
        mean(&reduced, |s| s.wheels[1][1].lateral_n),
    );
    assert!((a - b).abs() < 0.3 * b, "the flanging wheel's lateral force: {a} N and {b} N");
    // the knife edge sits on the equivalent profile (the flange's force itself is
    // tested against Eq. 5.50 in multibody3d.rs)
    assert!(violation < 1e-6, "{violation} m");
}
