# The thesis analysis (Urda 2019), declared. Each stage names its kind (`uses:`),
# its inputs (files under the data root as `data/...`, or other stages' outputs as
# `stage.output`) and its params; omitted params take the stage's defaults.
# `wheelrail dag` draws the graph; `wheelrail explain STAGE` shows one stage's key.
data: data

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
