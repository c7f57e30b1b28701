# The thesis analysis (Urda 2019), declared. Each stage names its kind (`uses:`),
# its inputs (files under the data root as `data/...`, or other stages' outputs as
# `stage.output`) and its params; omitted params take the stage's defaults.
# `wheelrail dag` draws the graph; `wheelrail explain STAGE` shows one stage's key.
data: data

# The six runs on the track (thesis 6.1.2; docs/conventions.md 4). Stages with
# `foreach: experiments` run once per entry, as `<stage>@<id>`; adding an entry runs
# only its own instances (and what aggregates over all, `<stage>@*`). An entry with a
# `log` (its logger directory under the data root) is a measured run; one without is
# simulated only.
experiments:
  - {id: exp1, direction: forward, mean_speed_m_s: 1.7, ramp_up_m: 3.0, ramp_down_m: 3.0, log: runs/exp1}
  - {id: exp2, direction: forward, mean_speed_m_s: 2.0, ramp_up_m: 3.0, ramp_down_m: 3.0, log: runs/exp2}
  - {id: exp3, direction: forward, mean_speed_m_s: 2.5, ramp_up_m: 3.0, ramp_down_m: 3.0, log: runs/exp3}
  - {id: exp4, direction: backward, mean_speed_m_s: 1.5, ramp_up_m: 3.0, ramp_down_m: 3.0, log: runs/exp4}
  - {id: exp5, direction: backward, mean_speed_m_s: 2.0, ramp_up_m: 3.0, ramp_down_m: 3.0, log: runs/exp5}
  - {id: exp6, direction: backward, mean_speed_m_s: 2.5, ramp_up_m: 3.0, ramp_down_m: 3.0, log: runs/exp6}

stages:
  # Thesis 2.4.1.1: still plateaus of the three total-station streams.
  survey_ingest:
    uses: survey_ingest
    inputs:
      streams:
        - data/survey/station1.csv
        - data/survey/station2.csv
        - data/survey/station3.csv
    params:
      min_samples: 20
      settle_trim_s: 0.5
      end_trim_s: 0.2

  # Thesis 2.4.1.3: F3 -> F2 -> F1 from the sync points on the calibrated bars.
  station_sync:
    uses: station_sync
    inputs:
      points: survey_ingest.points
      sync:
        - data/survey/sync_P.csv
        - data/survey/sync_Q.csv
    params:
      max_residual_mm: 2.0
      duplicate_distance_mm: 20.0

  # Thesis 2.5: the ideal track fitted to the centre line (Eq. 2.9), horizontal then
  # vertical, from the thesis's initial estimates; cant from the inclinometer.
  geometry_fit:
    uses: geometry_fit
    inputs:
      centre_line: station_sync.centre_line
      meter: data/survey/gauge_cant_meter.csv
      calliper: data/survey/gauge_calliper.csv
    params:
      # Table 2.4 (rows s_m, curvature_1_m, cant_mm). Each value is the one at its row,
      # linear between rows (docs/conventions.md, section 2): the first curve's circle
      # keeps its 1.3 mm to 50 m, where the thesis prints the 0 of its exit transition;
      # the second curve's cant, as the inclinometer measured it (2.4.2), stands from
      # the circle's first row, holds to the tangent at 74 m and runs out by 77 m.
      # The cants are only a start: the fit takes every cant row's value, and the s of
      # the row that ends the run-out, from the inclinometer.
      initial_horizontal:
        - {s_m: 0.0, curvature_1_m: 0.0, cant_mm: 0.0}
        - {s_m: 21.0, curvature_1_m: 0.0, cant_mm: 0.0}
        - {s_m: 24.0, curvature_1_m: -0.0385, cant_mm: 1.3}
        - {s_m: 50.0, curvature_1_m: -0.0385, cant_mm: 1.3}
        - {s_m: 53.0, curvature_1_m: 0.0, cant_mm: 0.0}
        - {s_m: 59.0, curvature_1_m: 0.167, cant_mm: 5.18}
        - {s_m: 62.0, curvature_1_m: 0.167, cant_mm: 5.18}
        - {s_m: 74.0, curvature_1_m: 0.0, cant_mm: 5.18}
        - {s_m: 77.0, curvature_1_m: 0.0, cant_mm: 0.0}
        - {s_m: 89.0, curvature_1_m: 0.0, cant_mm: 0.0}
      # Table 2.6 (rows s_m, radius_m, slope_rad), with the slight early grade at
      # s 21-36 that Table 2.7 found: the fit does not insert sections itself.
      initial_vertical:
        - {s_m: 0.0, radius_m: 0.0, slope_rad: 0.0}
        - {s_m: 21.0, radius_m: 10.0, slope_rad: 0.0005}
        - {s_m: 36.0, radius_m: 0.0, slope_rad: 0.0}
        - {s_m: 77.0, radius_m: 200.0, slope_rad: 0.00375}
        - {s_m: 81.0, radius_m: -200.0, slope_rad: 0.0}
        - {s_m: 84.0, radius_m: -200.0, slope_rad: -0.005}
        - {s_m: 87.0, radius_m: 200.0, slope_rad: 0.0}
        - {s_m: 89.0, radius_m: 0.0, slope_rad: 0.0}

  # Thesis 2.6: irregularities against the optimised track, the rail components of
  # Eq. 5.6 on a uniform grid for the simulation, and a track-quality summary.
  irregularities:
    uses: irregularities
    inputs:
      centre_line: station_sync.centre_line
      horizontal: geometry_fit.horizontal
      vertical: geometry_fit.vertical
      placement: geometry_fit.placement
      meter: data/survey/gauge_cant_meter.csv
      calliper: data/survey/gauge_calliper.csv
    params:
      nominal_gauge_mm: measured_mean
      grid_step_m: 0.01

  # Thesis 3.2.3-3.2.4, 4.2: the wheel's FEM export as Fourier coefficients (Eq. 3.5),
  # the deflection shape v(r) along the laser line and K_FEM.
  fem_import:
    uses: fem_import
    inputs:
      strain: data/wheel/fem/strain_influence.csv
      deflection: data/wheel/fem/web_deflection.csv
      stiffness: data/wheel/fem/lateral_stiffness.csv
    params:
      harmonics: 8

  # Thesis 4.4: the web roughness each lateral laser sees, from 100 unloaded turns,
  # checked on a second spin.
  roughness:
    uses: roughness
    inputs:
      identification: data/wheel/bench/spin_identification.csv
      validation: data/wheel/bench/spin_validation.csv
    params:
      harmonics: 24

  # Thesis 3.3, 4.3, 4.4: offsets and gains, the FEM against the bench, vertical-load
  # and contact-point sensitivity, both lateral-force methods on held-out sweeps, and
  # the suspension springs from the weight test.
  bench_calibration:
    uses: bench_calibration
    inputs:
      balance: data/wheel/bench/balance.csv
      gain_sweeps: data/wheel/bench/gain_sweeps.csv
      vertical_sweeps: data/wheel/bench/vertical_sweeps.csv
      contact_point_sweeps: data/wheel/bench/contact_point_sweeps.csv
      validation_sweeps: data/wheel/bench/validation_sweeps.csv
      weight_test: data/wheel/track/weight_test.csv
      coefficients: fem_import.coefficients
      shape: fem_import.shape
      points: fem_import.points
      roughness: roughness.pattern
    params:
      design_contact_point: P2
      laser_positions_m: [-0.05, 0.0, 0.05]

  # Thesis 6.1: each measured run from its logger: odometry from the encoders and the
  # beacons, the instrumented wheel's forces by the strain gauges, the lasers and the
  # suspension with this campaign's calibration, the IMUs, a summary per section.
  track_run:
    uses: track_run
    foreach: experiments
    requires: log
    inputs:
      encoders: data/{log}/encoders.parquet
      beacons: data/{log}/beacons.parquet
      bridges: data/{log}/bridges.parquet
      lasers: data/{log}/lasers.parquet
      imu_box: data/{log}/imu_box.parquet
      imu_frame: data/{log}/imu_frame.parquet
      magnets: data/runs/beacons.csv
      horizontal: geometry_fit.horizontal
      vertical: geometry_fit.vertical
      coefficients: fem_import.coefficients
      points: fem_import.points
      bridge_calibration: bench_calibration.bridges
      laser_calibration: bench_calibration.lasers
      springs: bench_calibration.springs
      roughness: roughness.pattern
      laser_zero: roughness.zero
      weight_test: data/wheel/track/weight_test.csv
      # a twin campaign's truth, shown beside the measurement in the summary only
      truth: data/truth/runs/{id}.parquet?

  # Thesis 5.2, 5.4: the weakly coupled multibody model of the bogie over the optimised
  # track and its irregularities, once per experiment (simulation@exp1 .. @exp6), at
  # the run's measured speed where it has a log.
  simulation:
    uses: simulation
    foreach: experiments
    inputs:
      horizontal: geometry_fit.horizontal
      vertical: geometry_fit.vertical
      rails: irregularities.rails
      odometry: track_run@{id}.odometry?
    params:
      output_rate_hz: 200

  # Thesis 5.3, 5.4: the full 3D multibody model of the bogie (relative body-track
  # coordinates, knife-edge contact on equivalent profiles by Lagrange multipliers,
  # elastic flange, Polach's creep) over the same track, once per experiment
  # (simulation_3d@exp1 .. @exp6), at the same measured speed; the same tables.
  simulation_3d:
    uses: simulation_3d
    foreach: experiments
    inputs:
      horizontal: geometry_fit.horizontal
      vertical: geometry_fit.vertical
      rails: irregularities.rails
      odometry: track_run@{id}.odometry?
    params:
      output_rate_hz: 200

  # Thesis 1.1 (refs [35], [37]): each model's friction coefficient and flange
  # clearance, which the thesis gives for neither, fitted by bounded least squares to
  # the strain-gauge lateral force of every measured run along both curves (target
  # runs) and to Table 6.2's six strain-gauge values (target thesis_table_6_2). The
  # simulations compare as the gauges would read them (the bench's contact-point
  # sensitivity). Depends on every run: a new experiment reruns it.
  calibration:
    uses: calibration
    inputs:
      horizontal: geometry_fit.horizontal
      vertical: geometry_fit.vertical
      rails: irregularities.rails
      odometry: track_run@*.odometry
      forces: track_run@*.forces
      summary: track_run@*.summary
      contact_point: bench_calibration.contact_point
    params:
      models: [reduced, full_3d]
      parameters: [friction_coefficient, flange_clearance_m]
      targets: [runs, thesis_table_6_2]
      friction_coefficient_bounds: [0.1, 0.6]
      flange_clearance_bounds_m: [0.0005, 0.004]

  # Both models rerun on the measured runs at their identified params (target runs):
  # the calibrated columns of Table 6.2.
  simulation_calibrated:
    uses: simulation
    foreach: experiments
    requires: log
    inputs:
      horizontal: geometry_fit.horizontal
      vertical: geometry_fit.vertical
      rails: irregularities.rails
      odometry: track_run@{id}.odometry?
      calibration: calibration.identified
    params:
      output_rate_hz: 200
      calibration_target: runs

  simulation_3d_calibrated:
    uses: simulation_3d
    foreach: experiments
    requires: log
    inputs:
      horizontal: geometry_fit.horizontal
      vertical: geometry_fit.vertical
      rails: irregularities.rails
      odometry: track_run@{id}.odometry?
      calibration: calibration.identified
    params:
      output_rate_hz: 200
      calibration_target: runs

  # Thesis 6, Table 6.2 whole: both models, uncalibrated and calibrated, the lasers and
  # the strain gauges per experiment, beside the thesis's three columns.
  simulation_summary:
    uses: simulation_summary
    inputs:
      runs: simulation@*.summary
      runs_3d: simulation_3d@*.summary
      runs_calibrated: simulation_calibrated@*.summary
      runs_3d_calibrated: simulation_3d_calibrated@*.summary
      measured: track_run@*.summary

  # How the second-curve force moves with each param the experiments vary: the speed
  # here; with a `matrix:` sweep (README, "Sweeps") the friction coefficient, flange
  # clearance and rail head radius the thesis leaves open.
  sensitivity:
    uses: sensitivity
    inputs:
      runs:
        - simulation@*.summary
        - simulation_3d@*.summary

  # How well each stage recovered a twin campaign's truth (the checks of `wheelrail
  # validate`, as an artifact the report shows). Every truth file is optional: on a
  # campaign without truth the table is empty.
  validation:
    uses: validation
    inputs:
      artifacts:
        - survey_ingest.points
        - survey_ingest.samples
        - station_sync.transforms
        - station_sync.centre_line
        - geometry_fit.horizontal
        - geometry_fit.vertical
        - irregularities.rails
        - fem_import.coefficients
        - bench_calibration.bridges
        - bench_calibration.estimates
        - bench_calibration.springs
        - roughness.check
        - roughness.pattern
        - track_run@*.odometry
        - track_run@*.forces
        - track_run@*.sections
        - track_run@*.summary
        - calibration.identified
        # the 3D ensembles' scatter, against the runs' single-run errors
        - simulation_3d@*.summary
        - simulation_3d_calibrated@*.summary
      truth:
        - data/truth/station_transforms.parquet?
        - data/truth/survey_stops.parquet?
        - data/truth/survey_samples.parquet?
        - data/truth/track_horizontal.csv?
        - data/truth/track_vertical.csv?
        - data/truth/irregularities.parquet?
        - data/truth/wheel_influence.parquet?
        - data/truth/wheel_bridges.parquet?
        - data/truth/bench_loads.parquet?
        - data/truth/wheel_springs.parquet?
        - data/truth/wheel_roughness.parquet?
        # one per experiment (bound where the twin wrote its run)
        - data/truth/runs/{id}.parquet?
        # the vehicle as built (the calibration's truth)
        - data/truth/runs/vehicle.parquet?

  # The analysis as one HTML page (artifacts/report/page.html): the thesis's figures of
  # chapters 2, 3, 4 and 6 redrawn from this campaign, Table 6.2 whole, the validation,
  # and under every figure the artifacts it read with their hashes and the keys of the
  # stages that made them. Each figure is also an SVG file (report/figure_*.svg).
  report:
    uses: report
    # the simulations drawn run by run are those of the measured experiments (a sweep's
    # entries are in Table 6.2 and the sensitivity)
    requires: log
    inputs:
      centre_line: station_sync.centre_line
      horizontal: geometry_fit.horizontal
      vertical: geometry_fit.vertical
      placement: geometry_fit.placement
      residuals: geometry_fit.residuals
      fit_stats: geometry_fit.fit_stats
      at_points: irregularities.at_points
      rails: irregularities.rails
      quality: irregularities.quality
      peaks: irregularities.peaks
      meter: data/survey/gauge_cant_meter.csv
      fem_vs_bench: bench_calibration.fem_vs_bench
      vertical_load: bench_calibration.vertical_load
      contact_point: bench_calibration.contact_point
      laser_deflection: bench_calibration.laser_deflection
      spring_points: bench_calibration.spring_points
      springs: bench_calibration.springs
      bench_summary: bench_calibration.summary
      roughness_trace: roughness.validation_trace
      roughness_check: roughness.check
      run_odometry: track_run@*.odometry
      run_imu: track_run@*.imu
      run_forces: track_run@*.forces
      run_summary: track_run@*.summary
      run_sections: track_run@*.sections
      sim_forces:
        - simulation@{id}.forces
      sim_motion:
        - simulation@{id}.motion
      sim_summary: simulation@*.summary
      sim_3d_forces:
        - simulation_3d@{id}.forces
      sim_3d_motion:
        - simulation_3d@{id}.motion
      sim_band: simulation@*.ensemble_band
      sim_3d_band: simulation_3d@*.ensemble_band
      table_6_2: simulation_summary.table_6_2
      checks: validation.checks
      calibration_identified: calibration.identified
      calibration_fit: calibration.fit
      calibration_fit_runs: calibration.fit_runs
      sim_calibrated_forces:
        - simulation_calibrated@{id}.forces
      sim_3d_calibrated_forces:
        - simulation_3d_calibrated@{id}.forces
