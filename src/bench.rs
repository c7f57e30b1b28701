//! `wheelrail bench`: the engine's speed and memory, measured (never asserted in
//! tests). Spawns the binary itself so that start-up is part of the figures:
//! - hashing throughput over the campaign's data files;
//! - a cold run into a scratch store (wall time, peak resident memory, each stage's
//!   own time from the lock);
//! - an up-to-date `run` end to end as a process;
//! - the report redrawn from warm artifacts (a run where only it is stale);
//! - the twin writing a whole campaign (survey, wheelset, six runs) as a process;
//! - both vehicle simulations (the reduced and the full 3D model) in this process on
//!   one thread, over the whole track at 2.5 m/s, against real time, with its steps, and how the cost moves with the
//!   output rate and with the irregularities switched off.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use crate::digest::{Content, Digest};
use crate::pipeline::Pipeline;

fn files(dir: &std::path::Path, out: &mut Vec<PathBuf>) {
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                files(&p, out);
            } else {
                out.push(p);
            }
        }
    }
}

fn stats_ms(mut v: Vec<f64>) -> String {
    v.sort_by(f64::total_cmp);
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    format!(
        "median {:.1} ms, mean {:.1} ms, min {:.1} ms, max {:.1} ms ({} runs)",
        v[v.len() / 2],
        mean,
        v[0],
        v[v.len() - 1],
        v.len()
    )
}

/// Peak resident memory of this process (Linux), in MB.
pub fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Times `iterations` up-to-date runs, in ms. Files younger than the stat cache's racy
/// window are rehashed on every run (see store.rs); a user's up-to-date run meets
/// artifacts older than that, so the runs wait it out first.
fn up_to_date_runs_ms(run: impl Fn() -> Command, iterations: usize) -> anyhow::Result<Vec<f64>> {
    std::thread::sleep(crate::store::RACY_WINDOW + std::time::Duration::from_millis(500));
    let mut times = Vec::new();
    for _ in 0..iterations {
        let t = Instant::now();
        let o = run().output()?;
        times.push(t.elapsed().as_secs_f64() * 1e3);
        anyhow::ensure!(o.status.success(), "up-to-date run failed: {}", String::from_utf8_lossy(&o.stderr));
    }
    Ok(times)
}

/// `wheelrail -C ROOT --data DATA --store STORE run -q`, as a process.
fn run_process(exe: &Path, root: &Path, data: &Path, store: &Path) -> Command {
    let mut c = Command::new(exe);
    c.arg("-C")
        .arg(root)
        .arg("--data")
        .arg(data)
        .arg("--store")
        .arg(store)
        .args(["run", "-q"]);
    c
}

pub fn bench(p: &Pipeline, iterations: usize) -> anyhow::Result<String> {
    let mut out = String::new();
    let exe = std::env::current_exe()?;
    let root = p.project.root.clone();

    let mut data = Vec::new();
    files(&p.project.data_root, &mut data);
    let bytes: Vec<Vec<u8>> = data.iter().filter_map(|f| std::fs::read(f).ok()).collect();
    let total: usize = bytes.iter().map(Vec::len).sum();
    let started = Instant::now();
    let rounds = 20;
    for _ in 0..rounds {
        for b in &bytes {
            std::hint::black_box(Digest::<Content>::of_bytes(b));
        }
    }
    let secs = started.elapsed().as_secs_f64();
    out.push_str(&format!(
        "input hashing: {:.0} MB/s ({} files, {:.1} MB, {rounds} rounds)\n",
        (total * rounds) as f64 / secs / 1e6,
        bytes.len(),
        total as f64 / 1e6
    ));

    let scratch = std::env::temp_dir().join(format!("wheelrail-bench-{}", std::process::id()));
    // `wheelrail run -q` on the campaign, into the scratch store
    let run = || run_process(&exe, &root, &p.project.data_root, &scratch);
    let mut cold = Vec::new();
    let mut peak = 0.0f64;
    let mut per_stage: std::collections::BTreeMap<String, Vec<f64>> = std::collections::BTreeMap::new();
    for _ in 0..3 {
        let _ = std::fs::remove_dir_all(&scratch);
        let t = Instant::now();
        let o = run().env("WHEELRAIL_REPORT_PEAK_RSS", "1").output()?;
        cold.push(t.elapsed().as_secs_f64() * 1e3);
        anyhow::ensure!(o.status.success(), "cold run failed: {}", String::from_utf8_lossy(&o.stderr));
        if let Some(mb) = String::from_utf8_lossy(&o.stderr)
            .lines()
            .find_map(|l| l.strip_prefix("peak_rss_mb "))
            .and_then(|v| v.parse::<f64>().ok())
        {
            peak = peak.max(mb);
        }
        // each stage's own time, as the cold run's record keeps it
        let record = crate::run_record::RunRecord::load(crate::run_record::RunRecord::path_in(&scratch.join("artifacts")));
        for (name, stage) in &record.stages {
            per_stage.entry(name.clone()).or_default().push(stage.wall_time_s * 1e3);
        }
    }
    out.push_str(&format!("cold run (all stages, as a process): {}\n", stats_ms(cold)));
    out.push_str(&format!("peak resident memory of a cold run: {peak:.0} MB\n"));
    for (name, times) in per_stage {
        out.push_str(&format!("  stage {name}: {}\n", stats_ms(times)));
    }

    let warm = up_to_date_runs_ms(run, iterations)?;
    out.push_str(&format!(
        "up-to-date run (as a process, artifacts older than the stat cache's racy window): {}\n",
        stats_ms(warm)
    ));
    // the report alone from warm artifacts: its page removed from the store, so that
    // the run redraws it and finds everything else fresh
    let reports: Vec<String> = p
        .stages
        .iter()
        .filter(|s| s.kind.name == "report")
        .map(|s| s.name.clone())
        .collect();
    if let Some(report) = reports.first() {
        let mut times = Vec::new();
        for _ in 0..5 {
            let lock = crate::lock::read(&scratch.join("pipeline.lock"))?;
            let page = lock
                .stages
                .get(report)
                .and_then(|l| l.outputs.get("page"))
                .ok_or_else(|| anyhow::anyhow!("the cold run recorded no report page"))?;
            let store = crate::store::Store::new(scratch.join("artifacts"));
            std::fs::remove_file(store.object_path_with(&page.hash, page.extension()))?;
            let t = Instant::now();
            let o = run().output()?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
            anyhow::ensure!(o.status.success(), "report run failed: {}", String::from_utf8_lossy(&o.stderr));
        }
        out.push_str(&format!(
            "report from warm artifacts (a run that redraws it alone, as a process): {}\n",
            stats_ms(times)
        ));
    }
    // the twin writing a whole campaign, its six runs included, as a process
    let twin_out = scratch.join("twin");
    let mut twin = Vec::new();
    for _ in 0..3 {
        let _ = std::fs::remove_dir_all(&twin_out);
        let t = Instant::now();
        let o = Command::new(&exe)
            .arg("twin")
            .arg("--out")
            .arg(&twin_out)
            .args(["--seed", "2019"])
            .output()?;
        twin.push(t.elapsed().as_secs_f64() * 1e3);
        anyhow::ensure!(o.status.success(), "twin failed: {}", String::from_utf8_lossy(&o.stderr));
    }
    out.push_str(&format!(
        "twin, a whole campaign with its six runs (as a process): {}\n",
        stats_ms(twin)
    ));
    out.push_str(&bench_simulations(&scratch.join("artifacts"), "both")?);
    let _ = std::fs::remove_dir_all(&scratch);
    Ok(out)
}

/// The vehicle simulations (`model`: reduced, full_3d or both) on the fitted track and
/// rails of a store's artifacts (`bench --simulation` on the project's own, after a run).
pub fn bench_simulations(artifacts: &Path, model: &str) -> anyhow::Result<String> {
    let mut out = String::new();
    for (name, kind) in [("reduced", "simulation"), ("full_3d", "simulation_3d")] {
        if model == name || model == "both" {
            out.push_str(&simulation(artifacts, kind)?);
        }
    }
    Ok(out)
}

/// A simulation stage (`simulation`, the reduced model, or `simulation_3d`) run directly
/// on the cold run's artifacts (one thread), through the registry like any stage.
fn simulation(artifacts: &std::path::Path, kind_name: &str) -> anyhow::Result<String> {
    use stages::api::{Inputs, Table};
    let kind = crate::registry::find(kind_name).ok_or_else(|| anyhow::anyhow!("no {kind_name} stage kind"))?;
    let mut inputs = Inputs::default();
    for (slot, view) in [
        ("horizontal", "geometry_fit/horizontal"),
        ("vertical", "geometry_fit/vertical"),
        ("rails", "irregularities/rails"),
    ] {
        let path = artifacts.join(format!("{view}.parquet"));
        let bytes = std::fs::read(&path).map_err(|e| anyhow::anyhow!("{}: {e} (run the pipeline first)", path.display()))?;
        let frame = stages::table::read_parquet(bytes)?;
        inputs.slots.insert(
            slot.into(),
            vec![Table {
                source: view.into(),
                frame,
            }],
        );
    }
    let mut out = format!("{kind_name}, forward at 2.5 m/s over the whole track, one thread (median and best of 5):\n");
    for (label, rate, irregular) in [
        ("output 200 Hz (default)", 200, true),
        ("output 50 Hz", 50, true),
        ("output 1000 Hz", 1000, true),
        ("irregularities off, 200 Hz", 200, false),
    ] {
        let params: serde_yaml_ng::Value = serde_yaml_ng::from_str(&format!(
            "{{experiment: {{id: bench, direction: forward, mean_speed_m_s: 2.5, ramp_up_m: 3.0, ramp_down_m: 3.0}}, \
             output_rate_hz: {rate}, with_irregularities: {irregular}}}"
        ))?;
        let mut times = Vec::new();
        let mut summary = None;
        for _ in 0..5 {
            let t = Instant::now();
            let result = (kind.run)(&params, &inputs).map_err(|e| anyhow::anyhow!("{e}"))?;
            times.push(t.elapsed().as_secs_f64());
            summary = result.tables.get("summary").cloned();
        }
        times.sort_by(f64::total_cmp);
        let (wall, best) = (times[2], times[0]);
        let summary = summary.ok_or_else(|| anyhow::anyhow!("no summary"))?;
        let get = |c: &str| -> f64 {
            summary
                .column(c)
                .ok()
                .and_then(|col| col.cast(&polars_core::prelude::DataType::Float64).ok())
                .and_then(|col| col.f64().ok().and_then(|v| v.get(0)))
                .unwrap_or(f64::NAN)
        };
        let simulated = get("simulated_s");
        out.push_str(&format!(
            "  {label}: {:.0} ms (best {:.0} ms) for {simulated:.1} s of motion = {:.0} x real time (best {:.0} x); {:.0} steps ({:.0} rejected), {:.0} evaluations, {:.0} Jacobians\n",
            wall * 1e3,
            best * 1e3,
            simulated / wall,
            simulated / best,
            get("steps"),
            get("rejected_steps"),
            get("rhs_evaluations"),
            get("jacobians"),
        ));
    }
    Ok(out)
}

/// The project's pipeline with a sweep of `entries` more experiments (simulated only):
/// one `matrix:` list of friction coefficients, inserted after the last experiment.
fn with_sweep(text: &str, entries: usize) -> anyhow::Result<String> {
    let lines: Vec<&str> = text.lines().collect();
    let start = lines
        .iter()
        .position(|l| l.trim_end() == "experiments:")
        .ok_or_else(|| anyhow::anyhow!("pipeline.yaml has no `experiments:` list to add a sweep to"))?;
    let last = (start + 1..lines.len())
        .take_while(|&i| lines[i].is_empty() || lines[i].starts_with(' ') || lines[i].starts_with('#'))
        .filter(|&i| lines[i].starts_with("  - "))
        .last()
        .ok_or_else(|| anyhow::anyhow!("pipeline.yaml: `experiments:` has no one-line entries to add a sweep after"))?;
    let values: Vec<String> = (0..entries)
        .map(|i| format!("{:.6}", 0.2 + 0.2 * i as f64 / (entries.max(2) - 1) as f64))
        .collect();
    let entry = format!(
        "  - {{matrix: {{direction: [forward], mean_speed_m_s: [2.0], vehicle.friction_coefficient: [{}]}}, id: bench}}",
        values.join(", ")
    );
    let mut out: Vec<&str> = lines[..=last].to_vec();
    out.push(&entry);
    out.extend(&lines[last + 1..]);
    Ok(out.join("\n") + "\n")
}

/// `bench --sweep N`: the engine with N more experiments. A scratch project holds the
/// pipeline with the sweep added (the campaign is this one's); one cold run fills its
/// store, then up-to-date runs are timed as processes.
pub fn bench_sweep(p: &Pipeline, entries: usize, iterations: usize) -> anyhow::Result<String> {
    let exe = std::env::current_exe()?;
    let scratch = std::env::temp_dir().join(format!("wheelrail-bench-sweep-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&scratch);
    std::fs::create_dir_all(&scratch)?;
    let spec = std::fs::read_to_string(p.project.root.join("pipeline.yaml"))?;
    std::fs::write(scratch.join("pipeline.yaml"), with_sweep(&spec, entries)?)?;
    let store = scratch.join("store");
    let run = || run_process(&exe, &scratch, &p.project.data_root, &store);
    let t = Instant::now();
    let o = run().env("WHEELRAIL_REPORT_PEAK_RSS", "1").output()?;
    let cold_s = t.elapsed().as_secs_f64();
    anyhow::ensure!(
        o.status.success(),
        "cold run of the sweep failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let peak = String::from_utf8_lossy(&o.stderr)
        .lines()
        .find_map(|l| l.strip_prefix("peak_rss_mb ").map(str::to_owned))
        .unwrap_or_else(|| "?".into());
    let lock_path = store.join("pipeline.lock");
    let stages = crate::lock::read(&lock_path)?.stages.len();
    let lock_mb = std::fs::metadata(&lock_path)?.len() as f64 / 1e6;
    let mut out = format!(
        "sweep of {entries} experiments beyond the project's ({stages} stages, lock {lock_mb:.1} MB):\n  cold run (as a process): {cold_s:.1} s, peak resident memory {peak} MB\n"
    );
    let mut warm = up_to_date_runs_ms(run, iterations + 1)?;
    // the first hashes the lock, which the cold run wrote last (too new for the stat
    // cache's racy rule); the objects it knows from the cold run (store.rs, `put`)
    let first = warm.remove(0);
    out.push_str(&format!(
        "  first up-to-date run (hashes the lock the cold run wrote last): {first:.0} ms\n  up-to-date run (as a process): {}\n",
        stats_ms(warm)
    ));
    let _ = std::fs::remove_dir_all(&scratch);
    Ok(out)
}
