//! End-to-end tests of the `wheelrail` binary, each in a fresh scratch copy of the
//! project (pipeline.yaml and the bundled campaign). Named after what they guard.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, SystemTime};

use serde_yaml_ng::Value;

const BIN: &str = env!("CARGO_BIN_EXE_wheelrail");
const ROOT: &str = env!("CARGO_MANIFEST_DIR");

struct Scratch {
    dir: PathBuf,
}

/// A directory's files as they are, links as links (a store's view is a relative link
/// to its object, so a copied store's views name the copy's objects). Dot files stay
/// behind: a store's (the stat cache, the trace, the run record, the params memo, the
/// logs) belong to the runs that wrote them.
fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let name = e.file_name();
        if name.to_string_lossy().starts_with('.') {
            continue;
        }
        let kind = e.file_type().unwrap();
        if kind.is_symlink() {
            std::os::unix::fs::symlink(std::fs::read_link(e.path()).unwrap(), to.join(&name)).unwrap();
        } else if kind.is_dir() {
            copy_dir(&e.path(), &to.join(&name));
        } else {
            std::fs::copy(e.path(), to.join(&name)).unwrap();
        }
    }
}

/// The project directory of a store that the tests' small pipeline with these runs
/// has run into: made once a test process, by the first test that asks (the others
/// wait), for the tests whose cold run only sets the stage. Those tests copy it
/// (`Scratch::with_store_of`) instead of each paying for a cold run.
fn ran_store(runs: &[&str]) -> PathBuf {
    static STORES: std::sync::Mutex<std::collections::BTreeMap<String, PathBuf>> = std::sync::Mutex::new(std::collections::BTreeMap::new());
    let mut stores = STORES.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    let name = format!("store-of-{}", runs.join("-"));
    if let Some(dir) = stores.get(&name) {
        return dir.clone();
    }
    // the stores earlier test processes left (a process's statics are never dropped)
    let ours = format!("wheelrail-test-{}-", std::process::id());
    for e in std::fs::read_dir(std::env::temp_dir()).unwrap().flatten() {
        let file = e.file_name().to_string_lossy().into_owned();
        if file.starts_with("wheelrail-test-") && file.contains("-store-of-") && !file.starts_with(&ours) {
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
    let p = Scratch::with_runs(&name, runs);
    p.ok(&["run", "-q"]);
    let dir = p.dir.clone();
    std::mem::forget(p);
    stores.insert(name, dir.clone());
    dir
}

/// The calibration's params in the bundled pipeline.yaml.
const DEFAULT_CALIBRATION: &str = "      models: [reduced, full_3d]\n      parameters: [friction_coefficient, flange_clearance_m]\n      targets: [runs, thesis_table_6_2]\n";
/// The tests' small calibration: both models on the runs, one iteration (the start's
/// residuals, one Jacobian, a step). Every stage and table is there; a cold run takes
/// a fifth of the default one's time.
const SMALL_CALIBRATION: &str =
    "      models: [reduced, full_3d]\n      parameters: [friction_coefficient, flange_clearance_m]\n      targets: [runs]\n      max_iterations: 1\n      optimum_members: 0\n";

/// The bundled campaign's six measured runs, the experiments of pipeline.yaml.
const BUNDLED_RUNS: [&str; 6] = ["exp1", "exp2", "exp3", "exp4", "exp5", "exp6"];
/// The experiments of the tests' small pipeline: one run, the slowest forward one (the
/// cheapest to simulate). A cold run of it takes about a quarter of the CPU time of
/// the six runs' (22 s against 92 s on 2 cores, both with the small calibration).
const SMALL_RUNS: [&str; 1] = ["exp1"];

/// The experiment id of an entry line of pipeline.yaml (`  - {id: exp1, ...}`).
fn entry_id(line: &str) -> Option<&str> {
    line.strip_prefix("  - {id: ")?.split(',').next()
}

/// The last experiment entry of a pipeline.yaml, where the tests add theirs.
fn last_entry(spec: &str) -> String {
    spec.lines()
        .rev()
        .find(|l| entry_id(l).is_some())
        .expect("an experiment entry")
        .to_owned()
}

/// Every stage of the bundled pipeline with these experiments, sorted.
fn stages_of(runs: &[&str]) -> Vec<String> {
    let mut stages: Vec<String> = [
        "bench_calibration",
        "calibration",
        "fem_import",
        "geometry_fit",
        "irregularities",
        "report",
        "roughness",
        "sensitivity",
        "simulation_summary",
        "station_sync",
        "survey_ingest",
        "validation",
    ]
    .map(String::from)
    .into();
    for run in runs {
        for kind in [
            "simulation",
            "simulation_3d",
            "simulation_3d_calibrated",
            "simulation_calibrated",
            "track_run",
        ] {
            stages.push(format!("{kind}@{run}"));
        }
    }
    stages.sort();
    stages
}

/// The tests' small pipeline.yaml with these of the bundled experiments.
fn small_spec(runs: &[&str]) -> String {
    let spec = std::fs::read_to_string(Path::new(ROOT).join("pipeline.yaml")).unwrap();
    assert!(
        spec.contains(DEFAULT_CALIBRATION),
        "the bundled pipeline's calibration params moved"
    );
    let kept: Vec<&str> = spec.lines().filter(|l| entry_id(l).is_none_or(|id| runs.contains(&id))).collect();
    assert_eq!(
        kept.iter().filter(|l| entry_id(l).is_some()).count(),
        runs.len(),
        "an experiment of {runs:?} is not in the bundled pipeline"
    );
    (kept.join("\n") + "\n").replace(DEFAULT_CALIBRATION, SMALL_CALIBRATION)
}

impl Scratch {
    /// A scratch project on the bundled campaign with the tests' small pipeline: the
    /// bundled one with one run (`SMALL_RUNS`) and a small calibration
    /// (`SMALL_CALIBRATION`), so that the engine's tests do not each pay for the six
    /// runs and the full calibration.
    fn new(name: &str) -> Scratch {
        Scratch::with_runs(name, &SMALL_RUNS)
    }

    /// The tests' small pipeline with these of the bundled experiments (the campaign's
    /// data is copied whole): for the tests that need more than one run.
    fn with_runs(name: &str, runs: &[&str]) -> Scratch {
        let p = Scratch::with_default_pipeline(name);
        p.write("pipeline.yaml", &small_spec(runs));
        p
    }

    /// The tests' small pipeline with these runs and a store it has run into.
    fn warm(name: &str, runs: &[&str]) -> Scratch {
        let p = Scratch::with_runs(name, runs);
        p.with_store_of(runs);
        p
    }

    /// Takes a copy of the store of the tests' small pipeline with these runs
    /// (`ran_store`): its artifacts and its lock, as a cold run here would write them.
    fn with_store_of(&self, runs: &[&str]) {
        let from = ran_store(runs);
        copy_dir(&from.join("artifacts"), &self.path("artifacts"));
        std::fs::copy(from.join("pipeline.lock"), self.path("pipeline.lock")).unwrap();
    }

    /// A scratch project with the bundled pipeline.yaml as it is: for the few tests of
    /// the default analysis's results.
    fn with_default_pipeline(name: &str) -> Scratch {
        let dir = std::env::temp_dir().join(format!("wheelrail-test-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(Path::new(ROOT).join("pipeline.yaml"), dir.join("pipeline.yaml")).unwrap();
        copy_dir(&Path::new(ROOT).join("data"), &dir.join("data"));
        Scratch { dir }
    }

    fn cmd(&self, args: &[&str]) -> Command {
        let mut c = Command::new(BIN);
        c.arg("-C")
            .arg(&self.dir)
            .args(args)
            .env_remove("WHEELRAIL_DATA")
            .env_remove("WHEELRAIL_STORE");
        c
    }

    fn run(&self, args: &[&str]) -> Output {
        self.cmd(args).output().unwrap()
    }

    fn ok(&self, args: &[&str]) -> String {
        let out = self.run(args);
        assert!(
            out.status.success(),
            "wheelrail {args:?} failed:\n{}\n{}",
            text(&out.stdout),
            text(&out.stderr)
        );
        text(&out.stdout)
    }

    fn path(&self, rel: &str) -> PathBuf {
        self.dir.join(rel)
    }

    fn read(&self, rel: &str) -> String {
        std::fs::read_to_string(self.path(rel)).unwrap()
    }

    fn write(&self, rel: &str, text: &str) {
        std::fs::write(self.path(rel), text).unwrap();
    }

    fn lock(&self) -> Value {
        serde_yaml_ng::from_str(&self.read("pipeline.lock")).unwrap()
    }

    /// Output hashes recorded in the lock, as "stage.output hash" lines.
    fn output_hashes(&self) -> Vec<String> {
        let lock = self.lock();
        let mut out = Vec::new();
        for (stage, entry) in lock["stages"].as_mapping().unwrap() {
            for (name, o) in entry["outputs"].as_mapping().unwrap() {
                out.push(format!(
                    "{}.{} {}",
                    stage.as_str().unwrap(),
                    name.as_str().unwrap(),
                    o["hash"].as_str().unwrap()
                ));
            }
        }
        out.sort();
        out
    }

    fn key_of(&self, stage: &str) -> String {
        self.lock()["stages"][stage]["key"].as_str().unwrap().to_owned()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn ran(stdout: &str) -> Vec<String> {
    stdout
        .lines()
        .filter_map(|l| l.strip_prefix("done     "))
        .map(|l| l.split_whitespace().next().unwrap().to_owned())
        .collect()
}

/// The bundled pipeline's outputs: tables (the irregularities' noise, the calibration's
/// four, three per calibrated run, the ensemble's two per simulation), plus the
/// report's page and one SVG per figure.
const ALL_OUTPUTS: usize = 108 + 1 + 4 + 12 * 3 + 24 * 2 + 1 + REPORT_FIGURES;
/// The report's figures on the bundled campaign: track, wheelset, six per run, one
/// forward and one backward run before and after calibration.
const REPORT_FIGURES: usize = 10 + 8 + 6 * 6 + 2;

fn sorted(mut v: Vec<String>) -> Vec<String> {
    v.sort();
    v
}

#[test]
fn cold_run_writes_every_artifact_and_the_lock_and_a_second_run_runs_nothing() {
    let p = Scratch::with_default_pipeline("cold");
    let out = p.ok(&["run"]);
    let all_stages = stages_of(&BUNDLED_RUNS);
    assert_eq!(sorted(ran(&out)), all_stages);
    // the committed pipeline.lock is what a cold run of the bundled pipeline writes
    let committed = std::fs::read_to_string(Path::new(ROOT).join("pipeline.lock")).unwrap();
    assert!(
        p.read("pipeline.lock") == committed,
        "the committed pipeline.lock is not what a cold run writes"
    );
    for view in [
        "survey_ingest/points",
        "survey_ingest/samples",
        "station_sync/transforms",
        "station_sync/residuals",
        "station_sync/centre_line",
        "geometry_fit/horizontal",
        "geometry_fit/vertical",
        "geometry_fit/placement",
        "geometry_fit/residuals",
        "geometry_fit/fit_stats",
        "irregularities/at_points",
        "irregularities/rails",
        "irregularities/noise",
        "irregularities/quality",
        "irregularities/peaks",
        "fem_import/coefficients",
        "fem_import/fit",
        "fem_import/shape",
        "fem_import/points",
        "roughness/pattern",
        "roughness/zero",
        "roughness/check",
        "roughness/validation_trace",
        "bench_calibration/bridges",
        "bench_calibration/lasers",
        "bench_calibration/fem_vs_bench",
        "bench_calibration/vertical_load",
        "bench_calibration/contact_point",
        "bench_calibration/laser_deflection",
        "bench_calibration/estimates",
        "bench_calibration/springs",
        "bench_calibration/spring_points",
        "bench_calibration/summary",
        "simulation@exp1/forces",
        "simulation@exp4/motion",
        "simulation@exp6/summary",
        "simulation_summary/table_6_2",
        "track_run@exp1/odometry",
        "track_run@exp2/forces",
        "track_run@exp3/imu",
        "track_run@exp4/sections",
        "track_run@exp5/beacons",
        "track_run@exp6/summary",
    ] {
        let path = p.path(&format!("artifacts/{view}.parquet"));
        assert!(std::fs::metadata(&path).unwrap().len() > 0, "{view}");
        // every column carries its doc and unit where any Parquet reader sees them
        let bytes = std::fs::read(&path).unwrap();
        let kv: std::collections::BTreeMap<String, String> = stages::table::parquet_key_value_metadata(bytes.clone())
            .unwrap()
            .into_iter()
            .collect();
        assert!(kv.contains_key("ARROW:schema") && kv.contains_key("wheelrail:table"), "{view}");
        for column in stages::table::read_parquet(bytes).unwrap().get_column_names() {
            let doc = kv.get(&format!("wheelrail:doc:{column}"));
            assert!(doc.is_some_and(|d| !d.is_empty()), "{view}: column {column} has no doc");
            assert!(
                kv.contains_key(&format!("wheelrail:unit:{column}")),
                "{view}: column {column} has no unit"
            );
        }
        assert_eq!(kv.get("wheelrail:unit:s_m").map_or("m", |u| u.as_str()), "m", "{view}");
    }
    assert_eq!(p.output_hashes().len(), ALL_OUTPUTS);
    let out = p.ok(&["run"]);
    assert!(ran(&out).is_empty(), "{out}");
    assert!(out.contains(&format!("0 run, {} fresh", all_stages.len())), "{out}");
    assert!(out.contains("report: artifacts/report/page.html"), "{out}");
    assert!(p.run(&["status"]).status.success());
    // the same run's report (one default run for both: it is the suite's costliest)
    the_report_is_one_page_with_every_figure_traced_to_its_artifacts_and_table_6_2_as_the_summary(&p);
}

#[test]
fn changing_one_param_of_station_sync_reruns_station_sync_only_and_status_names_it() {
    let p = Scratch::warm("param", &SMALL_RUNS);
    let cold_lock = std::fs::read(p.path("pipeline.lock")).unwrap();
    let ingest_key = p.key_of("survey_ingest");
    p.write(
        "pipeline.yaml",
        &p.read("pipeline.yaml")
            .replace("duplicate_distance_mm: 20.0", "duplicate_distance_mm: 15.0"),
    );
    let status = p.run(&["status"]);
    assert_eq!(status.status.code(), Some(1));
    let s = text(&status.stdout);
    assert!(s.contains("fresh    survey_ingest"), "{s}");
    assert!(
        s.contains("stale    station_sync: params changed: duplicate_distance_mm 20.0 -> 15.0"),
        "{s}"
    );
    let e = p.ok(&["explain", "station_sync"]);
    assert!(e.contains("* params") && e.contains("duplicate_distance_mm 20.0 -> 15.0"), "{e}");
    let out = p.ok(&["run"]);
    // the same stops are found, so the same bytes: early cutoff leaves the fit fresh;
    // only the report, which shows the key of every stage it read, redraws
    assert_eq!(ran(&out), ["station_sync", "report"]);
    assert!(out.contains("fresh    geometry_fit"), "{out}");
    assert_eq!(p.key_of("survey_ingest"), ingest_key);
    // back to the param as committed: the lock, read through its parsed copy (params
    // kept as JSON text) and written whole again, is the cold run's byte for byte
    p.write(
        "pipeline.yaml",
        &p.read("pipeline.yaml")
            .replace("duplicate_distance_mm: 15.0", "duplicate_distance_mm: 20.0"),
    );
    p.ok(&["run", "-q"]);
    assert!(
        std::fs::read(p.path("pipeline.lock")).unwrap() == cold_lock,
        "the lock differs from the cold run's"
    );
}

#[test]
fn touching_a_data_file_reruns_nothing_and_changing_its_bytes_reruns_its_dependants() {
    let p = Scratch::warm("touch", &SMALL_RUNS);
    let file = std::fs::File::options().write(true).open(p.path("data/survey/sync_P.csv")).unwrap();
    file.set_modified(SystemTime::now() - Duration::from_secs(3600)).unwrap();
    drop(file);
    assert!(ran(&p.ok(&["run"])).is_empty());

    let csv = p.read("data/survey/sync_P.csv");
    // move one sync reading by 0.1 mm: same shape, other bytes
    let changed = csv.replacen("P1,Pbar1,1,", "P1,Pbar1,1,0.0001+", 0);
    let mut lines: Vec<String> = changed.lines().map(str::to_owned).collect();
    let fields: Vec<&str> = lines[1].split(',').collect();
    let x: f64 = fields[3].parse::<f64>().unwrap() + 0.0001;
    lines[1] = format!("{},{},{},{x:.5},{},{}", fields[0], fields[1], fields[2], fields[4], fields[5]);
    p.write("data/survey/sync_P.csv", &(lines.join("\n") + "\n"));
    let s = text(&p.run(&["status"]).stdout);
    assert!(
        s.contains("stale    station_sync: input `sync` changed: data/survey/sync_P.csv"),
        "{s}"
    );
    let e = p.ok(&["explain", "station_sync"]);
    assert!(e.lines().any(|l| l.starts_with("*") && l.contains("data/survey/sync_P.csv")), "{e}");
    // the track and everything that runs on it: the run's sections, the
    // simulations, the calibration and their summaries
    let mut downstream: Vec<String> = [
        "geometry_fit",
        "irregularities",
        "station_sync",
        "calibration",
        "simulation_summary",
        "validation",
        "sensitivity",
        "report",
    ]
    .map(String::from)
    .into();
    downstream.extend(stages_of(&SMALL_RUNS).into_iter().filter(|s| {
        [
            "simulation@",
            "simulation_3d@",
            "simulation_calibrated@",
            "simulation_3d_calibrated@",
            "track_run@",
        ]
        .iter()
        .any(|p| s.starts_with(p))
    }));
    downstream.sort();
    assert_eq!(sorted(ran(&p.ok(&["run"]))), downstream);

    // a stream change that moves the track's last stops reruns everything, in order
    let station = p.read("data/survey/station3.csv");
    let lines: Vec<&str> = station.lines().collect();
    p.write("data/survey/station3.csv", &(lines[..lines.len() - 200].join("\n") + "\n"));
    let mut with_survey = downstream.clone();
    with_survey.push("survey_ingest".into());
    with_survey.sort();
    let order = ran(&p.ok(&["run"]));
    assert_eq!(sorted(order.clone()), with_survey);
    // each stage after the ones it reads (the track runs and the irregularities both
    // wait for the geometry only, so either may finish first)
    let at = |name: &str| order.iter().position(|s| s == name).unwrap();
    assert_eq!(&order[..3], ["survey_ingest", "station_sync", "geometry_fit"]);
    for s in order.iter().filter(|s| s.starts_with("simulation@")) {
        assert!(
            at(s) > at("irregularities") && at(s) > at(&s.replace("simulation", "track_run")),
            "{order:?}"
        );
    }
    // the summary after every simulation, the report after everything it draws
    assert!(order
        .iter()
        .filter(|s| s.starts_with("simulation@"))
        .all(|s| at(s) < at("simulation_summary")));
    assert_eq!(order.last().map(String::as_str), Some("report"), "{order:?}");
    assert!(
        at("report") > at("simulation_summary") && at("report") > at("validation"),
        "{order:?}"
    );
    // a change to a stop that the overlap cut drops ends at station_sync: early cutoff
    let station = p.read("data/survey/station2.csv");
    let lines: Vec<&str> = station.lines().collect();
    p.write("data/survey/station2.csv", &(lines[..lines.len() - 1].join("\n") + "\n"));
    // (the validation reads the survey's points; the report shows station_sync's new key)
    assert_eq!(ran(&p.ok(&["run"])), ["survey_ingest", "station_sync", "validation", "report"]);
}

#[test]
fn a_flipped_byte_fails_audit_naming_the_artifact_and_the_next_run_restores_it() {
    let p = Scratch::warm("flip", &SMALL_RUNS);
    assert!(p.ok(&["audit"]).contains("audit passed"));
    let view = p.path("artifacts/station_sync/centre_line.parquet");
    let mut bytes = std::fs::read(&view).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(&view, &bytes).unwrap();
    let audit = p.run(&["audit"]);
    assert_eq!(audit.status.code(), Some(1));
    let a = text(&audit.stdout);
    assert!(a.contains("FAIL  station_sync.centre_line") && a.contains("corrupt"), "{a}");
    let out = p.ok(&["run"]);
    assert_eq!(ran(&out), ["station_sync"], "{out}");
    assert!(p.ok(&["audit"]).contains("audit passed"));
}

#[test]
fn sigkill_at_random_moments_never_leaves_a_torn_artifact() {
    let p = Scratch::new("kill");
    // kill times spread over the length of a cold run, measured here
    // a pipeline of the survey stages only: short runs, so that trials are many and cheap
    let spec = p.read("pipeline.yaml");
    p.write(
        "pipeline.yaml",
        &spec[..spec.find("\n  # Thesis 2.5").expect("geometry stages in the pipeline")],
    );
    let target = ["run", "-q"];
    let started = std::time::Instant::now();
    p.ok(&target);
    let cold_ms = started.elapsed().as_millis() as u64 + 1;
    let mut x: u64 = 0x2545F4914F6CDD1D;
    let mut interrupted = 0;
    for trial in 0..24 {
        let _ = std::fs::remove_dir_all(p.path("artifacts"));
        let _ = std::fs::remove_file(p.path("pipeline.lock"));
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let delay = Duration::from_millis(x % (cold_ms * 6 / 5));
        let mut child = p.cmd(&target).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
        std::thread::sleep(delay);
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        let complete = p.path("pipeline.lock").exists() && {
            // whatever the lock holds must parse: it is written whole or not at all
            p.lock()["stages"].as_mapping().is_some_and(|m| m.len() == 2)
        };
        if !complete {
            interrupted += 1;
        }
        p.ok(&target);
        let audit = p.ok(&["audit"]);
        assert!(audit.contains("audit passed"), "trial {trial} ({delay:?}):\n{audit}");
        let leftovers: Vec<_> = walk(&p.path("artifacts"))
            .into_iter()
            .filter(|f| f.to_string_lossy().ends_with(".tmp"))
            .collect();
        assert!(leftovers.is_empty(), "trial {trial}: {leftovers:?}");
    }
    assert!(interrupted >= 8, "only {interrupted} of 24 kills landed before the run finished");
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let path = e.path();
            if path.is_dir() {
                out.extend(walk(&path));
            } else {
                out.push(path);
            }
        }
    }
    out
}

#[test]
fn a_second_concurrent_run_exits_at_once_with_a_clear_message_or_waits_if_asked() {
    let p = Scratch::new("concurrent");
    std::fs::create_dir_all(p.path("artifacts")).unwrap();
    let held = std::fs::File::options()
        .create(true)
        .truncate(false)
        .write(true)
        .open(p.path("artifacts/.lock"))
        .unwrap();
    held.lock().unwrap();
    let started = std::time::Instant::now();
    let out = p.run(&["run"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        text(&out.stderr).contains("another wheelrail run holds the store lock"),
        "{}",
        text(&out.stderr)
    );
    assert!(started.elapsed() < Duration::from_secs(5));
    assert!(!p.path("pipeline.lock").exists());

    let waiting = p.cmd(&["run", "--wait", "-q"]).spawn().unwrap();
    std::thread::sleep(Duration::from_millis(300));
    drop(held);
    let out = waiting.wait_with_output().unwrap();
    assert!(out.status.success());
    assert!(p.run(&["status"]).status.success(), "the waiting run left a stage stale");
}

#[test]
fn cold_runs_in_two_directories_and_with_one_or_two_threads_give_the_same_bytes() {
    let a = Scratch::new("det-a");
    let b = Scratch::new("det-b");
    // one core for the first (the stages' own parallel work, the ensembles' members
    // among it, sizes itself by the cores the process may use)
    let mut one_core = Command::new("taskset");
    one_core
        .arg("-c")
        .arg("0")
        .arg(BIN)
        .arg("-C")
        .arg(&a.dir)
        .args(["run", "--jobs", "1"]);
    let out = one_core
        .env_remove("WHEELRAIL_DATA")
        .env_remove("WHEELRAIL_STORE")
        .env("POLARS_MAX_THREADS", "1")
        .output()
        .expect("taskset (util-linux) runs the first run on one core");
    assert!(out.status.success(), "{}", text(&out.stderr));
    let out = b.cmd(&["run", "--jobs", "2"]).env("POLARS_MAX_THREADS", "2").output().unwrap();
    assert!(out.status.success());
    assert_eq!(a.output_hashes(), b.output_hashes());
    // the report's page too: no date, no random id, nothing of the run in it
    let page = |s: &Scratch| std::fs::read(s.path("artifacts/report/page.html")).unwrap();
    assert!(page(&a) == page(&b), "the report differs between two cold runs");
    // the locks are byte for byte the same: no timing or other run-dependent line in
    // them (timings live in the run record)
    assert_eq!(a.read("pipeline.lock"), b.read("pipeline.lock"));
    assert!(!a.read("pipeline.lock").contains("wall_time"));
    let record: serde_json::Value = serde_json::from_str(&a.read("artifacts/.run-record.json")).unwrap();
    assert_eq!(record.as_object().unwrap().len(), stages_of(&SMALL_RUNS).len(), "{record}");
    assert!(record["geometry_fit"]["wall_time_s"].as_f64().unwrap() > 0.0);
}

/// The full 3D model's ensemble spread is the chaos's, not the perturbation's: set
/// apart by 1e-12, 1e-9 or 1e-6 m (six decades), its members' sd of the second-curve
/// mean is the same within the sampling error of six members (a perturbation too
/// small to grow would leave the members together).
#[test]
fn the_3d_ensemble_s_spread_does_not_depend_on_the_perturbation_s_size() {
    let p = Scratch::with_runs("ensemble-size", &["exp4"]);
    let spec = p.read("pipeline.yaml");
    let stage = "  simulation_3d:\n    uses: simulation_3d\n    foreach: experiments\n    inputs:\n      horizontal: geometry_fit.horizontal\n      vertical: geometry_fit.vertical\n      rails: irregularities.rails\n      odometry: track_run@{id}.odometry?\n    params:\n      output_rate_hz: 200\n";
    assert!(spec.contains(stage), "the bundled pipeline's simulation_3d moved");
    let mut spreads = Vec::new();
    for size in ["1e-12", "1e-9", "1e-6"] {
        p.write(
            "pipeline.yaml",
            &spec.replace(stage, &format!("{stage}      ensemble_perturbation_m: {size}\n")),
        );
        p.ok(&["run", "-q", "simulation_3d@exp4"]);
        let summary = stages::table::read_parquet(std::fs::read(p.path("artifacts/simulation_3d@exp4/summary.parquet")).unwrap()).unwrap();
        let sd = summary.column("mean_lateral_sd_n").unwrap().f64().unwrap().get(0).unwrap();
        let members = stages::table::read_parquet(std::fs::read(p.path("artifacts/simulation_3d@exp4/members.parquet")).unwrap()).unwrap();
        let largest = members
            .column("perturbation_m")
            .unwrap()
            .f64()
            .unwrap()
            .into_no_null_iter()
            .fold(0.0f64, |m, v| m.max(v.abs()));
        let size: f64 = size.parse().unwrap();
        assert!(largest > 0.1 * size && largest < 5.0 * size, "{largest} for {size}");
        spreads.push(sd);
    }
    eprintln!("3D ensemble sd of exp4's second-curve mean at 1e-12, 1e-9, 1e-6 m: {spreads:?} N");
    let (low, high) = (
        spreads.iter().copied().fold(f64::INFINITY, f64::min),
        spreads.iter().copied().fold(0.0f64, f64::max),
    );
    assert!(low > 0.05, "{spreads:?}");
    assert!(high / low < 3.0, "{spreads:?}");
}

/// Issue 38's coverage experiment (`cargo test --release -- --ignored coverage`, about
/// 25 min on 2 cores): twin seeds 1-8, each run whole; per seed and model the runs
/// target's friction and clearance with their 95 % intervals against the twin's truth,
/// printed as a table. Holds the issue's targets for the full 3D model: each interval
/// covers on 7 of 8 seeds, half-widths at most 0.03 and 0.5 mm.
#[test]
#[ignore = "the coverage experiment: eight whole campaigns"]
fn coverage_of_the_calibration_s_intervals_on_twin_seeds_1_to_8() {
    let p = Scratch::with_runs("coverage", &BUNDLED_RUNS);
    p.write(
        "pipeline.yaml",
        &p.read("pipeline.yaml").replace(SMALL_CALIBRATION, DEFAULT_CALIBRATION),
    );
    let mut covered = [0usize; 2];
    let mut widest = [0.0f64; 2];
    eprintln!("seed model friction +- half (covers 0.33) clearance_mm +- half (covers 2.10)");
    for seed in 1..=8 {
        let dir = format!("seed{seed}");
        p.ok(&["twin", "--out", &dir, "--seed", &seed.to_string()]);
        p.ok(&["--data", &dir, "run", "-q"]);
        let read = |rel: &str| stages::table::read_parquet(std::fs::read(p.path(&format!("{dir}/{rel}"))).unwrap()).unwrap();
        let truth = read("truth/runs/vehicle.parquet");
        let names = truth.column("quantity").unwrap().str().unwrap().clone();
        let quantity: Vec<String> = (0..truth.height()).map(|i| names.get(i).unwrap_or_default().to_owned()).collect();
        let value: Vec<f64> = truth.column("value").unwrap().f64().unwrap().into_no_null_iter().collect();
        let truth_of = |q: &str| value[quantity.iter().position(|x| x == q).unwrap()];
        let identified = read(".wheelrail/artifacts/calibration/identified.parquet");
        let col = |c: &str| identified.column(c).unwrap().clone();
        let (model, target, parameter) = (col("model"), col("target"), col("parameter"));
        for m in ["full_3d", "reduced"] {
            let mut line = format!("{seed} {m}");
            for (k, (param, truth, scale)) in [
                ("friction_coefficient", truth_of("friction_coefficient"), 1.0),
                ("flange_clearance_m", truth_of("flange_clearance_mm"), 1e3),
            ]
            .into_iter()
            .enumerate()
            {
                let row = (0..identified.height())
                    .find(|&i| {
                        model.str().unwrap().get(i) == Some(m)
                            && target.str().unwrap().get(i) == Some("runs")
                            && parameter.str().unwrap().get(i) == Some(param)
                    })
                    .unwrap();
                let get = |c: &str| col(c).f64().unwrap().get(row).map(|v| v * scale);
                let (v, low, high) = (get("value").unwrap(), get("ci_low"), get("ci_high"));
                let covers = matches!((low, high), (Some(l), Some(h)) if l <= truth && truth <= h);
                let half = match (low, high) {
                    (Some(l), Some(h)) => 0.5 * (h - l),
                    _ => f64::NAN,
                };
                line.push_str(&format!(" {v:.3} +- {half:.3} ({})", if covers { "yes" } else { "no" }));
                if m == "full_3d" {
                    covered[k] += usize::from(covers);
                    widest[k] = widest[k].max(half);
                }
            }
            eprintln!("{line}");
        }
    }
    eprintln!(
        "full 3D: friction covers {}/8 (widest half-width {:.3}), clearance {}/8 ({:.3} mm)",
        covered[0], widest[0], covered[1], widest[1]
    );
    assert!(covered[0] >= 7 && covered[1] >= 7, "coverage {covered:?} of 8");
    assert!(widest[0] <= 0.03 && widest[1] <= 0.5, "half-widths {widest:?}");
}

#[test]
fn audit_reproduce_rederives_every_artifact_bit_for_bit() {
    let p = Scratch::warm("reproduce", &SMALL_RUNS);
    let out = p.ok(&["audit", "--reproduce"]);
    assert!(out.contains("reproduce passed"), "{out}");
    assert!(out.contains("same  station_sync.centre_line"), "{out}");
}

/// Applies a bad edit, runs, and checks: exit 2, the message names what it must, and
/// the earlier lock and artifacts are intact.
fn bad_input(name: &str, edit: impl FnOnce(&Scratch), expect: &[&str]) {
    bad_input_for("station_sync", name, edit, expect)
}

/// The same, for the stages up to `target`.
fn bad_input_for(target: &str, name: &str, edit: impl FnOnce(&Scratch), expect: &[&str]) {
    let p = Scratch::new(&format!("bad-{name}"));
    p.ok(&["run", "-q", target]);
    let lock_before = p.read("pipeline.lock");
    let hashes = p.output_hashes();
    edit(&p);
    let out = p.run(&["run", target]);
    let err = text(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(2),
        "{name}: exit code; stderr:\n{err}\nstdout:\n{}",
        text(&out.stdout)
    );
    for e in expect {
        assert!(err.contains(e), "{name}: message lacks {e:?}:\n{err}");
    }
    assert_eq!(p.read("pipeline.lock"), lock_before, "{name}: lock changed");
    for h in hashes {
        let (view, _) = h.split_once(' ').unwrap();
        let (stage, output) = view.split_once('.').unwrap();
        assert!(
            p.path(&format!("artifacts/{stage}/{output}.parquet")).exists(),
            "{name}: {view} gone"
        );
    }
}

fn edit_csv(p: &Scratch, rel: &str, f: impl FnOnce(&mut Vec<String>)) {
    let mut lines: Vec<String> = p.read(rel).lines().map(str::to_owned).collect();
    f(&mut lines);
    p.write(rel, &(lines.join("\n") + "\n"));
}

fn set_field(line: &str, index: usize, value: &str) -> String {
    let mut f: Vec<&str> = line.split(',').collect();
    f[index] = value;
    f.join(",")
}

#[test]
fn bad_inputs_give_clear_errors_exit_2_and_leave_the_lock_and_artifacts_intact() {
    bad_input(
        "missing-file",
        |p| std::fs::remove_file(p.path("data/survey/sync_Q.csv")).unwrap(),
        &["data/survey/sync_Q.csv", "no such file", "station_sync", "sync"],
    );
    bad_input(
        "missing-column",
        |p| edit_csv(p, "data/survey/station2.csv", |l| l[0] = "t_s,x_m,y_m,height_m".into()),
        &["data/survey/station2.csv", "missing column `z_m`"],
    );
    bad_input(
        "wrong-type",
        |p| edit_csv(p, "data/survey/station1.csv", |l| l[41] = set_field(&l[41], 1, "abc")),
        &["data/survey/station1.csv", "column `x_m`", "expected a number", "row 40"],
    );
    bad_input(
        "nan",
        |p| edit_csv(p, "data/survey/station3.csv", |l| l[101] = set_field(&l[101], 2, "NaN")),
        &["data/survey/station3.csv", "column `y_m`", "row 100", "not finite"],
    );
    bad_input(
        "empty-file",
        |p| p.write("data/survey/station3.csv", ""),
        &["data/survey/station3.csv", "empty file"],
    );
    bad_input(
        "non-monotone-time",
        |p| edit_csv(p, "data/survey/station1.csv", |l| l.swap(51, 52)),
        &["data/survey/station1.csv", "column `t_s`", "row 51", "not increasing"],
    );
    bad_input(
        "millimetres",
        |p| {
            edit_csv(p, "data/survey/station2.csv", |l| {
                for line in l.iter_mut().skip(1) {
                    let f: Vec<&str> = line.split(',').collect();
                    let x: f64 = f[1].parse().unwrap();
                    *line = format!("{},{:.2},{},{}", f[0], x * 1000.0, f[2], f[3]);
                }
            })
        },
        &["data/survey/station2.csv", "column `x_m`", "row 0", "millimetres"],
    );
    bad_input(
        "truncated-parquet",
        |p| {
            let frame = polars_core::prelude::DataFrame::new_infer_height(vec![polars_core::prelude::Column::new(
                "t_s".into(),
                vec![0.0f64, 0.05, 0.1],
            )])
            .unwrap();
            let bytes = stages::table::parquet_bytes(&frame).unwrap();
            std::fs::write(p.path("data/survey/station1.parquet"), &bytes[..bytes.len() / 2]).unwrap();
            p.write(
                "pipeline.yaml",
                &p.read("pipeline.yaml").replace("station1.csv", "station1.parquet"),
            );
        },
        &["data/survey/station1.parquet", "not a readable Parquet file"],
    );
    // the lines of the tests' pipeline, where the edits below are made
    let spec = small_spec(&SMALL_RUNS);
    let params_line = spec.lines().position(|l| l.trim_start().starts_with("max_residual_mm")).unwrap();
    let at_line = format!("line {params_line}");
    bad_input(
        "unknown-key",
        |p| {
            p.write(
                "pipeline.yaml",
                &p.read("pipeline.yaml")
                    .replace("    params:\n      max_residual", "    parms:\n      max_residual"),
            )
        },
        &["pipeline.yaml", "unknown field `parms`", &at_line],
    );
    let uses_line = format!(
        "pipeline.yaml:{}",
        spec.lines().position(|l| l.trim() == "uses: station_sync").unwrap() + 1
    );
    bad_input(
        "unknown-kind",
        |p| {
            p.write(
                "pipeline.yaml",
                &p.read("pipeline.yaml").replace("uses: station_sync", "uses: station_synch"),
            )
        },
        &[
            &uses_line,
            "stage `station_sync`",
            "key `uses`",
            "unknown stage kind `station_synch`",
        ],
    );
    bad_input(
        "cycle",
        |p| {
            p.write(
                "pipeline.yaml",
                &p.read("pipeline.yaml").replace(
                    "        - data/survey/station3.csv",
                    "        - data/survey/station3.csv\n        - station_sync.centre_line",
                ),
            )
        },
        &["pipeline.yaml", "cycle"],
    );
    bad_input(
        "duplicate-stage",
        |p| {
            p.write(
                "pipeline.yaml",
                &(p.read("pipeline.yaml") + "  survey_ingest:\n    uses: survey_ingest\n"),
            )
        },
        &["pipeline.yaml", "duplicate stage name `survey_ingest`", "line"],
    );
    bad_input(
        "unknown-param",
        |p| {
            p.write(
                "pipeline.yaml",
                &p.read("pipeline.yaml").replace("min_samples: 20", "min_sample: 20"),
            )
        },
        &[
            "pipeline.yaml:",
            "stage `survey_ingest`",
            "key `params`",
            "unknown field `min_sample`",
        ],
    );
    bad_input(
        "unknown-output",
        |p| {
            p.write(
                "pipeline.yaml",
                &p.read("pipeline.yaml").replace("survey_ingest.points", "survey_ingest.point"),
            )
        },
        &["pipeline.yaml:", "stage `station_sync`", "has no output `point`"],
    );
}

#[test]
fn bad_wheelset_records_are_refused_naming_the_file_the_column_and_the_row() {
    bad_input_for(
        "bench_calibration",
        "bridge-missing",
        |p| {
            edit_csv(p, "data/wheel/bench/gain_sweeps.csv", |l| {
                l[0] = l[0].replace("bridge_4_v", "bridge_4")
            })
        },
        &["data/wheel/bench/gain_sweeps.csv", "missing column `bridge_4_v`"],
    );
    bad_input_for(
        "bench_calibration",
        "bridge-stuck",
        |p| {
            edit_csv(p, "data/wheel/bench/validation_sweeps.csv", |l| {
                for line in l.iter_mut().skip(1) {
                    *line = set_field(line, 9, "0.12345");
                }
            })
        },
        &["data/wheel/bench/validation_sweeps.csv", "`bridge_3_v`", "stuck"],
    );
    bad_input_for(
        "roughness",
        "spin-short",
        |p| edit_csv(p, "data/wheel/bench/spin_validation.csv", |l| l.truncate(200)),
        &[
            "data/wheel/bench/spin_validation.csv",
            "covers 199 of 360 degrees",
            "shorter than one turn",
        ],
    );
    bad_input_for(
        "fem_import",
        "influence-gap",
        |p| {
            edit_csv(p, "data/wheel/fem/strain_influence.csv", |l| {
                let row = l.iter().position(|x| x.starts_with("P2,42,")).unwrap();
                l.remove(row);
            })
        },
        &[
            "data/wheel/fem/strain_influence.csv",
            "column `angle_deg`",
            "row 402",
            "jumps from 41 to 43 deg",
        ],
    );
}

/// Reads a Parquet file of the scratch campaign, lets `f` change it, writes it back.
fn edit_parquet(p: &Scratch, rel: &str, f: impl FnOnce(&mut polars_core::prelude::DataFrame)) {
    let mut frame = stages::table::read_parquet(std::fs::read(p.path(rel)).unwrap()).unwrap();
    f(&mut frame);
    std::fs::write(p.path(rel), stages::table::parquet_bytes(&frame).unwrap()).unwrap();
}

fn i64_values(frame: &polars_core::prelude::DataFrame, name: &str) -> Vec<i64> {
    let c = frame.column(name).unwrap().cast(&polars_core::prelude::DataType::Int64).unwrap();
    c.i64().unwrap().into_no_null_iter().collect()
}

fn set_i64s(frame: &mut polars_core::prelude::DataFrame, name: &str, values: Vec<i64>) {
    frame.with_column(polars_core::prelude::Column::new(name.into(), values)).unwrap();
}

const LOG_FILES: [&str; 6] = [
    "encoders.parquet",
    "beacons.parquet",
    "bridges.parquet",
    "lasers.parquet",
    "imu_box.parquet",
    "imu_frame.parquet",
];

#[test]
fn bad_run_logs_are_refused_naming_the_file_the_channel_and_the_row() {
    let target = "track_run@exp1";
    bad_input_for(
        target,
        "log-channel-missing",
        |p| {
            edit_parquet(p, "data/runs/exp1/bridges.parquet", |f| {
                drop(f.drop_in_place("bridge_3_counts").unwrap())
            })
        },
        &["data/runs/exp1/bridges.parquet", "missing column `bridge_3_counts`"],
    );
    bad_input_for(
        target,
        "log-channel-stuck",
        |p| {
            edit_parquet(p, "data/runs/exp1/lasers.parquet", |f| {
                let n = f.height();
                set_i64s(f, "lower_counts", vec![1400; n])
            })
        },
        &["data/runs/exp1/lasers.parquet", "column `lower_counts`", "stuck or unplugged"],
    );
    bad_input_for(
        target,
        "log-time-gap",
        |p| {
            edit_parquet(p, "data/runs/exp1/encoders.parquet", |f| {
                let t: Vec<i64> = i64_values(f, "t_us")
                    .into_iter()
                    .enumerate()
                    .map(|(i, t)| if i >= 1000 { t + 50_000 } else { t })
                    .collect();
                set_i64s(f, "t_us", t)
            })
        },
        &["data/runs/exp1/encoders.parquet", "column `t_us`, row 1000", "a gap of 52.0 ms"],
    );
    bad_input_for(
        target,
        "log-time-back",
        |p| {
            edit_parquet(p, "data/runs/exp1/encoders.parquet", |f| {
                let mut t = i64_values(f, "t_us");
                t[500] = t[498];
                set_i64s(f, "t_us", t)
            })
        },
        &["data/runs/exp1/encoders.parquet", "column `t_us`, row 500", "time goes back"],
    );
    bad_input_for(
        target,
        "encoder-backwards",
        |p| {
            edit_parquet(p, "data/runs/exp1/encoders.parquet", |f| {
                let c = i64_values(f, "front_count").into_iter().map(|c| -c).collect();
                set_i64s(f, "front_count", c)
            })
        },
        &[
            "data/runs/exp1/encoders.parquet",
            "column `front_count`",
            "counts against the run's direction",
        ],
    );
    bad_input_for(
        target,
        "log-shorter",
        |p| {
            for file in LOG_FILES {
                edit_parquet(p, &format!("data/runs/exp1/{file}"), |f| {
                    let keep = f.height() * 2 / 5;
                    *f = f.slice(0, keep);
                })
            }
        },
        &["data/runs/exp1/encoders.parquet", "the log is shorter than its experiment"],
    );
}

#[test]
fn a_damaged_log_fails_its_run_and_the_report_is_drawn_with_what_succeeded() {
    let p = Scratch::with_runs("keep-going", &["exp1", "exp2"]);
    // the logger's file cut in half, as a copy interrupted midway leaves it
    let bridges = p.path("data/runs/exp2/bridges.parquet");
    let bytes = std::fs::read(&bridges).unwrap();
    std::fs::write(&bridges, &bytes[..bytes.len() / 2]).unwrap();
    let out = p.run(&["run", "-q"]);
    let err = text(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "a failed stage fails the run: {err}");
    assert!(
        err.contains("track_run@exp2") && err.contains("data/runs/exp2/bridges.parquet"),
        "{err}"
    );
    // every stage that does not need exp2's run still ran and is in the lock
    let lock = p.lock();
    for stage in ["geometry_fit", "track_run@exp1", "simulation@exp1", "simulation_3d@exp1"] {
        assert!(lock["stages"][stage].is_mapping(), "{stage} ran: {err}");
    }
    // nothing failed, or drawn from a failure, is in the lock: exp2's simulations wait
    // for its measured speed rather than run at the nominal one
    for stage in [
        "track_run@exp2",
        "simulation@exp2",
        "calibration",
        "report",
        "simulation_summary",
        "validation",
    ] {
        assert!(lock["stages"][stage].is_null(), "{stage} is not in the lock");
    }
    // the report is drawn, and says what failed, why, and what it left out
    let page = std::fs::read_to_string(p.path("artifacts/report/page.html")).unwrap();
    assert!(page.contains("What this run could not show"), "the report opens with what failed");
    assert!(page.contains("<td>track_run@exp2</td>") && page.contains("bridges.parquet: not a readable Parquet file"));
    assert!(
        page.contains("<td>calibration</td><td>not run: it needs `track_run@exp2`, which failed</td>"),
        "the stages skipped for it are named too, with the failure at their root"
    );
    assert!(page.contains("id=\"table-6-2\""), "Table 6.2 is drawn from the runs that succeeded");
    assert!(
        page.contains("<section id=\"calibration\">\n<h2>The calibration</h2>\n<p class=\"lead\">Not shown: "),
        "the calibration's section says why it is empty"
    );
    // status sees the report stale, and the lock audits clean: a partial page is a view
    // the lock does not hold
    let status = text(&p.run(&["status"]).stdout);
    assert!(status.lines().any(|l| l.starts_with("stale    report: never run")), "{status}");
    let audit = text(&p.run(&["audit"]).stdout);
    let problems: Vec<&str> = audit.lines().filter(|l| l.starts_with("FAIL  ")).collect();
    assert!(problems.iter().any(|l| l.starts_with("FAIL  report: not in the lock")), "{audit}");
    assert!(
        problems.iter().all(|l| l.ends_with("not in the lock (never run)")),
        "what is in the lock holds: {audit}"
    );
}

#[test]
fn a_saturated_channel_is_left_out_and_a_missed_beacon_is_bridged_by_the_encoder() {
    let p = Scratch::new("log-tolerated");
    p.ok(&["run", "-q", "track_run@exp1"]);
    let summary = |p: &Scratch| {
        let table = p.ok(&["show", "track_run@exp1.summary"]);
        let header: Vec<String> = table.lines().rev().nth(1).unwrap().split('\t').map(str::to_owned).collect();
        let values: Vec<String> = table.lines().last().unwrap().split('\t').map(str::to_owned).collect();
        move |name: &str| values[header.iter().position(|h| h == name).unwrap()].clone()
    };
    let before = summary(&p);
    assert_eq!(before("saturated_samples"), "0");
    // the telemetry's ADC at full scale for 101 samples, and the first magnet unread
    edit_parquet(&p, "data/runs/exp1/bridges.parquet", |f| {
        let c = i64_values(f, "bridge_2_counts")
            .into_iter()
            .enumerate()
            .map(|(i, c)| if (8000..=8100).contains(&i) { 32767 } else { c })
            .collect();
        set_i64s(f, "bridge_2_counts", c)
    });
    edit_parquet(&p, "data/runs/exp1/beacons.parquet", |f| {
        let left = i64_values(f, "left");
        let first = left.iter().position(|v| *v == 1).unwrap();
        let end = first + left[first..].iter().position(|v| *v == 0).unwrap();
        let c = left
            .into_iter()
            .enumerate()
            .map(|(i, v)| if (first..end).contains(&i) { 0 } else { v })
            .collect();
        set_i64s(f, "left", c)
    });
    let out = p.ok(&["run", "track_run@exp1"]);
    let after = summary(&p);
    assert_eq!(after("saturated_samples"), "101", "{out}");
    let missed: i64 = after("magnets_missed").parse().unwrap();
    assert_eq!(missed, before("magnets_missed").parse::<i64>().unwrap() + 1, "{out}");
    assert!(out.contains("missed (bridged by the encoder)"), "{out}");
    let forces = stages::table::read_parquet(std::fs::read(p.path("artifacts/track_run@exp1/forces.parquet")).unwrap()).unwrap();
    let gauges = forces.column("lateral_gauges_n").unwrap().f64().unwrap().clone();
    assert!((8000..=8100).all(|i| gauges.get(i).is_none()), "saturated samples must be left out");
    assert!(gauges.get(7990).is_some() && gauges.get(8110).is_some());
    // the validation still passes: the odometer is as good without that magnet
    let v = p.run(&["validate"]);
    let report = text(&v.stdout);
    assert!(
        report
            .lines()
            .filter(|l| l.starts_with("exp1: odometer"))
            .all(|l| l.ends_with("pass")),
        "{report}"
    );
}

#[test]
fn a_new_experiment_runs_only_its_own_simulation_and_the_summary() {
    let p = Scratch::warm("experiments", &["exp1", "exp2"]);
    let spec = p.read("pipeline.yaml");
    let exp2 = "  - {id: exp2, direction: forward, mean_speed_m_s: 2.0, ramp_up_m: 3.0, ramp_down_m: 3.0, log: runs/exp2}\n";
    assert!(spec.contains(exp2));
    // an entry without a log is simulated only: its simulation and the summary run
    let added = spec.replace(
        exp2,
        &format!("{exp2}  - {{id: exp7, direction: forward, mean_speed_m_s: 1.2, ramp_up_m: 2.0, ramp_down_m: 2.0}}\n"),
    );
    p.write("pipeline.yaml", &added);
    // the report draws every experiment; the validation reads every 3D ensemble's
    // summary (it has no truth for exp7)
    assert_eq!(
        sorted(ran(&p.ok(&["run"]))),
        [
            "report",
            "sensitivity",
            "simulation@exp7",
            "simulation_3d@exp7",
            "simulation_summary",
            "validation"
        ]
    );
    let table = p.ok(&["show", "simulation_summary.table_6_2"]);
    assert!(table.contains("exp7"), "{table}");
    // forward at 1.2 m/s is none of the thesis's runs: no thesis value, no nearest row;
    // exp1 (forward, 1.7 m/s) is the thesis's experiment 1
    let row = |id: &str| {
        table
            .lines()
            .find(|l| l.starts_with(&format!("\"{id}\"")))
            .unwrap_or_else(|| panic!("{id} in {table}"))
            .split('\t')
            .map(str::to_owned)
            .collect::<Vec<_>>()
    };
    // experiment, direction, speed, kind, both models, both calibrated, lasers, gauges,
    // truth, thesis run and values
    assert_eq!(row("exp7")[3], "\"simulation only\"", "{table}");
    assert!(row("exp7")[5] != "null", "the 3D model runs it too: {table}");
    assert_eq!(
        row("exp7")[6..15],
        ["null", "null", "null", "null", "null", "null", "null", "null", "null"],
        "{table}"
    );
    assert_eq!(row("exp1")[3], "\"measured\"", "{table}");
    assert!(row("exp1")[6] != "null" && row("exp1")[7] != "null", "calibrated: {table}");
    assert!(row("exp1")[10] != "null", "the twin's truth beside the measurement: {table}");
    assert_eq!(row("exp1")[11..15], ["1", "24.160000", "21.840000", "21.660000"], "{table}");
    // this campaign's standard errors follow the thesis's columns: the 3D model's for
    // exp7 (a simulation only), none of a measurement
    assert!(row("exp7")[16] != "null" && row("exp7")[19] == "null", "{table}");
    // another speed for one run: that run and the summary only
    p.write(
        "pipeline.yaml",
        &added.replace(
            "id: exp2, direction: forward, mean_speed_m_s: 2.0",
            "id: exp2, direction: forward, mean_speed_m_s: 2.1",
        ),
    );
    assert_eq!(
        sorted(ran(&p.ok(&["run"]))),
        [
            "report",
            "sensitivity",
            "simulation@exp2",
            "simulation_3d@exp2",
            "simulation_3d_calibrated@exp2",
            "simulation_calibrated@exp2",
            "simulation_summary",
            "validation"
        ]
    );
    // one run by name, or all of a fanned-out stage by its base name
    assert!(p.ok(&["run", "simulation@exp1"]).contains("fresh    simulation@exp1"));
    assert!(p.ok(&["run", "simulation"]).contains("fresh    simulation@exp7"));
}

#[test]
fn a_new_experiment_with_a_log_runs_only_its_track_run_its_simulation_and_the_summary() {
    let p = Scratch::warm("experiment-log", &SMALL_RUNS);
    let spec = p.read("pipeline.yaml");
    let exp1 = "  - {id: exp1, direction: forward, mean_speed_m_s: 1.7, ramp_up_m: 3.0, ramp_down_m: 3.0, log: runs/exp1}\n";
    assert!(spec.contains(exp1));
    // another run with a log of its own (a copy of the first run's logger directory)
    copy_dir(&p.path("data/runs/exp1"), &p.path("data/runs/exp7"));
    p.write(
        "pipeline.yaml",
        &spec.replace(
            exp1,
            &format!("{exp1}  - {{id: exp7, direction: forward, mean_speed_m_s: 1.7, ramp_up_m: 3.0, ramp_down_m: 3.0, log: runs/exp7}}\n"),
        ),
    );
    // the calibration fits every measured run: a new one moves it, and with it every
    // calibrated simulation
    let out = p.ok(&["run"]);
    let expected = vec![
        "calibration",
        "report",
        "sensitivity",
        "simulation@exp7",
        "simulation_3d@exp7",
        "simulation_3d_calibrated@exp7",
        "simulation_calibrated@exp7",
        "simulation_summary",
        "track_run@exp7",
        "validation",
    ];
    let calibrated = stages_of(&SMALL_RUNS).into_iter().filter(|s| s.contains("_calibrated@"));
    let mut expected: Vec<String> = expected.into_iter().map(String::from).chain(calibrated).collect();
    expected.sort();
    assert_eq!(sorted(ran(&out)), expected, "{out}");
    // the same log gives the same measurement, and the simulation runs at its speed
    let hashes = p.output_hashes();
    let of = |view: &str| {
        hashes
            .iter()
            .find(|h| h.starts_with(&format!("{view} ")))
            .unwrap()
            .split_once(' ')
            .unwrap()
            .1
            .to_owned()
    };
    assert_eq!(of("track_run@exp7.forces"), of("track_run@exp1.forces"));
    let summary = p.ok(&["show", "simulation@exp7.summary"]);
    assert!(summary.contains("\"measured\""), "{summary}");
}

#[test]
fn fan_out_mistakes_are_refused_naming_the_line() {
    for (name, from, to, expect) in [
        (
            "foreach",
            "    foreach: experiments",
            "    foreach: runs",
            "fan-out over `runs` is not supported",
        ),
        (
            "base-ref",
            "runs: simulation@*.summary",
            "runs: simulation.summary",
            "runs once per experiment",
        ),
        (
            "no-such-run",
            "runs: simulation@*.summary",
            "runs: simulation@exp9.summary",
            "no experiment `exp9`",
        ),
        (
            "experiment-param",
            "      output_rate_hz: 200",
            "      output_rate_hz: 200\n      experiment: {id: x}",
            "do not set it",
        ),
        (
            "bad-entry",
            "id: exp1, direction: forward",
            "id: exp1, direction: sideways",
            "experiment `exp1`",
        ),
    ] {
        let p = Scratch::new(&format!("fan-{name}"));
        let spec = p.read("pipeline.yaml");
        assert!(spec.contains(from), "{name}");
        p.write("pipeline.yaml", &spec.replacen(from, to, 1));
        let out = p.run(&["run"]);
        assert_eq!(out.status.code(), Some(2), "{name}");
        let err = text(&out.stderr);
        assert!(err.contains(expect) && err.contains("pipeline.yaml"), "{name}: {err}");
    }
}

#[test]
fn a_saturated_load_cell_flags_its_plateau_and_leaves_it_out() {
    let p = Scratch::new("saturated");
    // the top step of the first held-out sweep: the lateral cell pinned at its 250 N scale
    edit_csv(&p, "data/wheel/bench/validation_sweeps.csv", |l| {
        let header: Vec<&str> = l[0].split(',').collect();
        let col = header.iter().position(|h| *h == "load_lateral_n").unwrap();
        for line in l.iter_mut().skip(1).filter(|x| x.starts_with("15,6,")).take(3) {
            *line = set_field(line, col, "250.00");
        }
    });
    let out = p.ok(&["run", "bench_calibration"]);
    assert!(
        out.contains("WARNING: 1 plateaus with a load cell at full scale were left out"),
        "{out}"
    );
    let shown = p.ok(&["show", "bench_calibration.estimates", "-n", "200"]);
    assert!(shown.contains("true"), "{shown}");
}

#[test]
fn a_meter_record_that_does_not_cover_the_track_is_refused_naming_the_file() {
    let p = Scratch::warm("meter-cover", &SMALL_RUNS);
    let lock = p.lock();
    edit_csv(&p, "data/survey/gauge_cant_meter.csv", |l| l.truncate(900));
    let out = p.run(&["run"]);
    assert_eq!(out.status.code(), Some(2));
    let err = text(&out.stderr);
    assert!(
        err.contains("data/survey/gauge_cant_meter.csv") && err.contains("the meter record covers s 0.00..44."),
        "{err}"
    );
    // the lock keeps every entry as it was, but for the stages that drew what they
    // could without the failed fit (the report and the summaries): their earlier
    // results no longer stand beside the partial ones their views now show
    // (a summary left with no input at all does not run, and keeps its entry)
    let after = p.lock();
    let partial = ["report", "simulation_summary", "sensitivity", "validation"];
    assert!(after["stages"]["report"].is_null(), "the report ran partially and left the lock");
    for (stage, entry) in lock["stages"].as_mapping().unwrap() {
        let name = stage.as_str().unwrap();
        if !(partial.contains(&name) && after["stages"][name].is_null()) {
            assert_eq!(&after["stages"][name], entry, "{name}'s entry changed");
        }
    }
}

#[test]
fn a_bad_experiment_speed_is_refused_in_the_yaml_s_own_terms() {
    let p = Scratch::new("bad-speed");
    let spec = p.read("pipeline.yaml");
    p.write(
        "pipeline.yaml",
        &spec.replace(
            "id: exp1, direction: forward, mean_speed_m_s: 1.7",
            "id: exp1, direction: forward, mean_speed_m_s: -1.7",
        ),
    );
    let out = p.run(&["run", "-q", "simulation@exp1"]);
    assert_eq!(out.status.code(), Some(2));
    let err = text(&out.stderr);
    assert!(
        err.contains("experiment `exp1`") && err.contains("`mean_speed_m_s: -1.7` must be a positive number"),
        "{err}"
    );
    assert!(!err.contains("SpeedProfile") && !err.contains("{ "), "a Rust Debug dump: {err}");

    // a matrix that leaves the speed out: found when the pipeline loads, by run, status
    // and dag alike, once, as the user wrote it, with its line; nothing runs
    let last = last_entry(&spec);
    let matrix = "  - {matrix: {direction: [forward], vehicle.friction_coefficient: [0.3, 0.35, 0.4, 0.45]}, id: mu}";
    let with_matrix = spec.replace(&last, &format!("{last}\n{matrix}"));
    let line = with_matrix.lines().position(|l| l == matrix).unwrap() + 1;
    p.write("pipeline.yaml", &with_matrix);
    for command in [&["run", "-q"][..], &["status"], &["dag"]] {
        let out = p.run(command);
        assert_eq!(out.status.code(), Some(2), "{command:?}");
        let err = text(&out.stderr);
        assert_eq!(err.lines().count(), 1, "{command:?}: reported once: {err}");
        assert!(
            err.contains(&format!("pipeline.yaml:{line}:")) && err.contains("`mean_speed_m_s` is missing"),
            "{command:?}: {err}"
        );
        assert!(!err.contains("mean_speed_m_s: 0"), "a value the user never wrote: {err}");
    }
    assert!(
        !p.path("pipeline.lock").exists() && !p.path("artifacts/objects").exists(),
        "something ran"
    );
}

#[test]
fn survey_ingest_finds_the_stops_at_25_50_and_100_mm_steps_with_the_default_params() {
    let p = Scratch::new("steps");
    for step_m in ["0.025", "0.05", "0.1"] {
        let campaign = p.path(&format!("step{step_m}"));
        let config = p.path(&format!("step{step_m}.yaml"));
        std::fs::write(
            &config,
            format!("survey:\n  step_m: {step_m}\nmeter:\n  step_m: {step_m}\n# the survey's test: no runs to drive\nruns:\n  runs: []\n"),
        )
        .unwrap();
        p.ok(&[
            "twin",
            "--out",
            campaign.to_str().unwrap(),
            "--seed",
            "5",
            "--config",
            config.to_str().unwrap(),
        ]);
        let data = campaign.to_str().unwrap();
        p.ok(&["--data", data, "run", "-q", "geometry_fit", "irregularities"]);
        let out = p.run(&["--data", data, "validate"]);
        assert!(out.status.success(), "{step_m} m steps:\n{}", text(&out.stdout));
        assert!(text(&out.stdout).contains("true stops recovered"), "{}", text(&out.stdout));
    }
}

#[test]
fn another_campaign_runs_without_editing_the_pipeline_and_keeps_its_store_apart() {
    let p = Scratch::with_runs("campaign", &["exp4"]);
    // seed 1: at the far end of its track the rails lie 2.5 mm aside of the fitted
    // line, where the backward runs' static balance needs its fallback
    let campaign = p.path("seed1");
    p.ok(&["twin", "--out", campaign.to_str().unwrap(), "--seed", "1"]);
    let out = p.cmd(&["run", "-q"]).env("WHEELRAIL_DATA", &campaign).output().unwrap();
    assert!(out.status.success(), "{}", text(&out.stderr));
    assert!(campaign.join(".wheelrail/pipeline.lock").exists());
    assert!(campaign.join(".wheelrail/artifacts/station_sync/centre_line.parquet").exists());
    assert!(!p.path("pipeline.lock").exists(), "the bundled campaign's lock must stay untouched");
    let v = p.run(&["--data", campaign.to_str().unwrap(), "validate"]);
    assert!(v.status.success(), "{}", text(&v.stdout));
}

/// The stretches of the twin campaigns that failed before issue 37, each where it
/// failed: seeds 24 and 53's calibration found no static start on the irregular rails
/// (the starting point's residuals, which one iteration evaluates); seed 25's 3D exp5
/// at its calibrated friction and clearance pitched the frame over at a trial stage;
/// seed 33's 3D exp3 and exp4 stalled on a crest the fit had made 3 mm long.
#[test]
fn the_twin_campaigns_that_failed_run_through_where_they_failed() {
    let p = Scratch::with_runs("failed-seeds", &BUNDLED_RUNS);
    let spec = p.read("pipeline.yaml");
    let start_only = spec.replace(SMALL_CALIBRATION, &SMALL_CALIBRATION.replace("[reduced, full_3d]", "[reduced]"));
    assert_ne!(start_only, spec);
    let sim_3d = "  simulation_3d:\n    uses: simulation_3d\n    foreach: experiments\n";
    let at = spec.find(sim_3d).unwrap();
    let params = at + spec[at..].find("      output_rate_hz: 200\n").unwrap();
    let calibrated_25 = format!(
        "{}      vehicle: {{friction_coefficient: 0.333, flange_clearance_m: 0.00216}}\n{}",
        &spec[..params],
        &spec[params..]
    );
    // the twin drives only the runs a case reads (each run's draws are its own, so
    // they are the bytes the whole campaign has)
    let all_runs = "";
    let exp5 = "runs:\n  runs:\n    - {id: exp5, direction: backward, setpoint_m_s: 2.0}\n";
    let exp3_4 = "runs:\n  runs:\n    - {id: exp3, direction: forward, setpoint_m_s: 2.5}\n    - {id: exp4, direction: backward, setpoint_m_s: 1.5}\n";
    let cases: [(&str, &str, &[&str], &str); 4] = [
        ("24", &start_only, &["calibration"], all_runs),
        ("53", &start_only, &["calibration"], all_runs),
        ("25", &calibrated_25, &["simulation_3d@exp5"], exp5),
        ("33", &spec, &["simulation_3d@exp3", "simulation_3d@exp4"], exp3_4),
    ];
    for (seed, pipeline, stages, twin_runs) in cases {
        let campaign = p.path(&format!("seed{seed}"));
        let config = p.path(&format!("seed{seed}.yaml"));
        p.write(&format!("seed{seed}.yaml"), twin_runs);
        p.ok(&[
            "twin",
            "--out",
            campaign.to_str().unwrap(),
            "--seed",
            seed,
            "--config",
            config.to_str().unwrap(),
        ]);
        p.write("pipeline.yaml", pipeline);
        let mut args = vec!["--data", campaign.to_str().unwrap(), "run", "-q"];
        args.extend_from_slice(stages);
        let out = p.run(&args);
        assert!(out.status.success(), "seed {seed}, {stages:?}: {}", text(&out.stderr));
    }
    // seed 33's crest at 77 m: no transition shorter than the fit's 0.2 m
    let vertical =
        stages::table::read_parquet(std::fs::read(p.path("seed33/.wheelrail/artifacts/geometry_fit/vertical.parquet")).unwrap()).unwrap();
    let lengths = vertical.column("transition_m").unwrap().f64().unwrap().clone();
    assert!(lengths.into_no_null_iter().skip(1).all(|l| l == 0.0 || l >= 0.2 - 1e-9));
}

#[test]
fn validate_passes_on_the_bundled_campaign_and_fails_when_the_pipeline_is_wrong() {
    let p = Scratch::warm("validate", &SMALL_RUNS);
    let out = p.ok(&["validate"]);
    assert!(out.contains("0 failed"), "{out}");
    let json: serde_json::Value = serde_json::from_str(&p.ok(&["validate", "--json"])).unwrap();
    assert!(json.as_array().unwrap().len() >= 15);
    // without the settling trim the plate's rocking is averaged in
    p.write(
        "pipeline.yaml",
        &p.read("pipeline.yaml").replace("settle_trim_s: 0.5", "settle_trim_s: 0.0"),
    );
    p.ok(&["run", "-q"]);
    let out = p.run(&["validate"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        text(&out.stdout)
            .lines()
            .any(|l| l.starts_with("fault samples inside kept points") && l.ends_with("FAIL")),
        "{}",
        text(&out.stdout)
    );
}

#[test]
fn the_twin_regenerates_the_bundled_campaign_byte_for_byte() {
    let out = std::env::temp_dir().join(format!("wheelrail-twin-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let o = Command::new(BIN)
        .args(["twin", "--out", out.to_str().unwrap(), "--seed", "2019"])
        .output()
        .unwrap();
    assert!(o.status.success());
    let files = walk(&out);
    assert!(files.len() >= 12);
    for f in files {
        let rel = f.strip_prefix(&out).unwrap();
        let bundled = Path::new(ROOT).join("data").join(rel);
        assert!(
            std::fs::read(&f).unwrap() == std::fs::read(&bundled).unwrap_or_default(),
            "{} differs from the bundled campaign",
            rel.display()
        );
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn dag_and_show_describe_the_pipeline_and_its_artifacts() {
    let p = Scratch::warm("dag", &SMALL_RUNS);
    let d = p.ok(&["dag"]);
    assert!(
        d.contains("station_sync (station_sync)") && d.contains("<- points     survey_ingest.points"),
        "{d}"
    );
    let dot = p.ok(&["dag", "--dot"]);
    assert!(
        dot.starts_with("digraph") && dot.contains("\"survey_ingest\" -> \"station_sync\""),
        "{dot}"
    );
    p.ok(&["run", "-q"]);
    let s = p.ok(&["show", "survey_ingest.points", "-n", "3"]);
    assert!(s.contains("scatter_mm") && s.contains(" mm ") && s.contains("first 3 rows"), "{s}");
    let s = p.ok(&["show", "data/survey/sync_P.csv"]);
    assert!(s.contains("point_id") && s.contains("24 rows"), "{s}");
}

/// The `data-first` / `data-last` of a figure's series as drawn: "x y".
fn drawn_point(doc: &scraper::Html, figure: &str, panel: &str, series: &str, which: &str) -> (f64, f64) {
    let sel = scraper::Selector::parse(&format!("figure#fig-{figure} li[data-series]")).unwrap();
    let li = doc
        .select(&sel)
        .find(|li| li.value().attr("data-series") == Some(series) && li.value().attr("data-panel") == Some(panel))
        .unwrap_or_else(|| panic!("figure {figure} has no series `{series}` in panel `{panel}`"));
    let text = li.value().attr(which).unwrap();
    let (x, y) = text.split_once(' ').unwrap();
    (x.parse().unwrap(), y.parse().unwrap())
}

/// The first and last (x, y) of an artifact's columns where both are present.
fn artifact_ends(p: &Scratch, view: &str, x: &str, y: &str) -> ((f64, f64), (f64, f64)) {
    let frame = stages::table::read_parquet(std::fs::read(p.path(&format!("artifacts/{view}.parquet"))).unwrap()).unwrap();
    let column = |n: &str| -> Vec<Option<f64>> {
        let c = frame.column(n).unwrap().cast(&polars_core::prelude::DataType::Float64).unwrap();
        let a = c.f64().unwrap();
        (0..a.len()).map(|i| a.get(i)).collect()
    };
    let points: Vec<(f64, f64)> = column(x).into_iter().zip(column(y)).filter_map(|(a, b)| Some((a?, b?))).collect();
    (points[0], *points.last().unwrap())
}

/// The cold test's second half, on its default run: the report.
fn the_report_is_one_page_with_every_figure_traced_to_its_artifacts_and_table_6_2_as_the_summary(p: &Scratch) {
    let bytes = std::fs::read(p.path("artifacts/report/page.html")).unwrap();
    assert!(bytes.len() <= 5_000_000, "the page is {} bytes", bytes.len());
    let html = String::from_utf8(bytes.clone()).unwrap();
    // a browser's parser reads it without a single error, and it needs no script and
    // no network
    let doc = scraper::Html::parse_document(&html);
    assert!(
        doc.errors.is_empty(),
        "HTML parse errors: {:?}",
        &doc.errors[..doc.errors.len().min(5)]
    );
    let any = |css: &str| doc.select(&scraper::Selector::parse(css).unwrap()).count();
    assert_eq!(any("script"), 0);
    assert_eq!(any("link[rel=stylesheet]") + any("img") + any("iframe"), 0);
    assert_eq!(any("[src^=http], [href^=http]"), 0);
    assert!(any("head > style") == 1 && any("svg") >= REPORT_FIGURES);

    // every figure of the spec, inline and as its own file, byte for byte
    let mut figures: Vec<String> = stages::report::TRACK_FIGURES
        .iter()
        .chain(stages::report::WHEELSET_FIGURES)
        .map(|f| f.to_string())
        .collect();
    for id in ["exp1", "exp2", "exp3", "exp4", "exp5", "exp6"] {
        figures.extend(stages::report::RUN_FIGURES.iter().map(|f| format!("{id}_{f}")));
    }
    // the calibration's: the first forward and the first backward run
    figures.extend(["calibration_exp1".to_owned(), "calibration_exp4".to_owned()]);
    assert_eq!(figures.len(), REPORT_FIGURES);
    for f in &figures {
        assert_eq!(any(&format!("figure#fig-{f} > svg")), 1, "figure {f} is not on the page");
        let svg = std::fs::read_to_string(p.path(&format!("artifacts/report/figure_{f}.svg"))).unwrap();
        assert!(html.contains(&svg), "figure {f}: the page's SVG is not the file's");
        // and each says what it read, with hashes
        assert!(any(&format!("figure#fig-{f} ul.prov li")) >= 1, "figure {f} has no provenance");
    }
    for table in ["table-2-5", "table-2-7", "table-quality", "table-6-2", "table-validation"] {
        assert_eq!(any(&format!("div#{table} table")), 1, "{table}");
    }
    // the Table 6.2 figures number as the thesis's: exp1's normal force is 6.20
    let caption = |f: &str| {
        doc.select(&scraper::Selector::parse(&format!("figure#fig-{f} figcaption")).unwrap())
            .next()
            .unwrap()
            .text()
            .collect::<String>()
    };
    assert!(
        caption("exp1_normal_force").starts_with("Figure 6.20."),
        "{}",
        caption("exp1_normal_force")
    );
    assert!(caption("exp6_velocity").starts_with("Figure 6.29."), "{}", caption("exp6_velocity"));
    assert!(
        caption("exp1_velocity").starts_with("As Figure 6.6."),
        "{}",
        caption("exp1_velocity")
    );

    // the data drawn: the first and the last point of each series are the artifact's
    let check = |figure: &str, panel: &str, series: &str, view: &str, x: &str, y: &str| {
        let (first, last) = artifact_ends(p, view, x, y);
        assert_eq!(
            drawn_point(&doc, figure, panel, series, "data-first"),
            first,
            "{figure} {series} first"
        );
        assert_eq!(
            drawn_point(&doc, figure, panel, series, "data-last"),
            last,
            "{figure} {series} last"
        );
    };
    check("2_32_gauge", "gauge (mm)", "", "irregularities/at_points", "s_m", "gauge_mm");
    check(
        "2_38_rails_lateral",
        "lateral (mm)",
        "left rail",
        "irregularities/rails",
        "s_m",
        "y_left_mm",
    );
    check(
        "2_29_fit_residuals",
        "vertical (mm)",
        "",
        "geometry_fit/residuals",
        "s_m",
        "vertical_mm",
    );
    check(
        "4_8_laser_deflection",
        "deflection (µm)",
        "upper minus central, bench",
        "bench_calibration/laser_deflection",
        "load_lateral_n",
        "upper_minus_central_um",
    );
    check(
        "exp1_normal_force",
        "normal force (N)",
        "suspension (vertical lasers)",
        "track_run@exp1/forces",
        "s_m",
        "normal_suspension_n",
    );
    check(
        "exp4_normal_force",
        "normal force (N)",
        "reduced model",
        "simulation@exp4/forces",
        "s_front_m",
        "front_left_normal_n",
    );
    check(
        "exp4_normal_force",
        "normal force (N)",
        "full 3D model",
        "simulation_3d@exp4/forces",
        "s_front_m",
        "front_left_normal_n",
    );
    check(
        "exp2_lateral_force_apart",
        "full 3D model (N)",
        "full 3D model",
        "simulation_3d@exp2/forces",
        "s_front_m",
        "front_left_lateral_n",
    );
    check(
        "exp3_imu_box",
        "ω_z (rad/s)",
        "measured",
        "track_run@exp3/imu",
        "s_m",
        "box_wz_rad_s",
    );
    check(
        "exp6_lateral_force_apart",
        "strain gauges (N)",
        "strain gauges",
        "track_run@exp6/forces",
        "s_m",
        "lateral_gauges_n",
    );
    check(
        "exp2_velocity",
        "speed (m/s)",
        "measured (odometer)",
        "track_run@exp2/odometry",
        "s_m",
        "speed_m_s",
    );

    // Table 6.2 on the page is the summary artifact, cell for cell
    let frame = stages::table::read_parquet(std::fs::read(p.path("artifacts/simulation_summary/table_6_2.parquet")).unwrap()).unwrap();
    let cell = |name: &str, row: usize| -> String {
        let c = frame.column(name).unwrap();
        match c.dtype() {
            polars_core::prelude::DataType::String => c.str().unwrap().get(row).unwrap().to_owned(),
            polars_core::prelude::DataType::Int64 => c.i64().unwrap().get(row).map_or("-".into(), |v| v.to_string()),
            _ => c.f64().unwrap().get(row).map_or("-".into(), |v| format!("{v:.2}")),
        }
    };
    let columns = [
        "experiment",
        "direction",
        "mean_speed_m_s",
        "kind",
        "simulation_n",
        "simulation_3d_n",
        "simulation_calibrated_n",
        "simulation_3d_calibrated_n",
        "lasers_n",
        "strain_gauges_n",
        "twin_truth_n",
        "thesis_experiment",
        "thesis_simulation_n",
        "thesis_lasers_n",
        "thesis_strain_gauges_n",
    ];
    // this campaign's values print with their standard errors, value ± error
    let with_se = |name: &str, row: usize| -> String {
        let value = cell(name, row);
        let se = frame
            .column(&name.replace("_n", "_se_n"))
            .ok()
            .and_then(|c| c.f64().unwrap().get(row));
        match se {
            Some(e) if e < 0.001 => format!("{value} ±\u{a0}<0.001"),
            Some(e) if e < 0.01 => format!("{value} ±\u{a0}{e:.3}"),
            Some(e) => format!("{value} ±\u{a0}{e:.2}"),
            None => value,
        }
    };
    let rows: Vec<Vec<String>> = doc
        .select(&scraper::Selector::parse("div#table-6-2 tbody tr").unwrap())
        .map(|tr| {
            tr.select(&scraper::Selector::parse("td").unwrap())
                .map(|td| td.text().collect::<String>())
                .collect()
        })
        .collect();
    assert_eq!(rows.len(), frame.height());
    for (r, row) in rows.iter().enumerate() {
        let expected: Vec<String> = columns
            .iter()
            .enumerate()
            .map(|(k, c)| if (4..11).contains(&k) { with_se(c, r) } else { cell(c, r) })
            .collect();
        assert_eq!(row, &expected, "Table 6.2 row {r}");
    }
    // the validation: every check of `validate`, all passing here
    assert!(html.contains("All 128 checks pass."), "validation section");
    tables_fit_the_page_in_a_browser(p, &html);
    // the calibration: both models on both targets, and a run before and after
    for needle in [
        "id=\"calibration\"",
        "id=\"table-calibration\"",
        "id=\"table-calibration-thesis\"",
        "id=\"fig-calibration_exp1\"",
        "id=\"fig-calibration_exp4\"",
    ] {
        assert!(html.contains(needle), "calibration section: {needle}");
    }

    // the page and the figures are artifacts like any other: shown with their media
    // type and size, and audited
    let show = p.ok(&["show", "report.page"]);
    assert!(
        show.contains("media type text/html") && show.contains(&format!("{} bytes", bytes.len())),
        "{show}"
    );
    let listing = p.ok(&["show", "report"]);
    assert!(
        listing.contains("figure_2_29_centre_line") && listing.contains("image/svg+xml"),
        "{listing}"
    );
    let lock = p.lock();
    assert_eq!(
        lock["stages"]["report"]["outputs"]["page"]["media_type"].as_str(),
        Some("text/html")
    );
    assert!(lock["stages"]["report"]["outputs"]["page"]["rows"].is_null());
    let figure = p.path("artifacts/report/figure_2_32_gauge.svg");
    let mut svg = std::fs::read(&figure).unwrap();
    let mid = svg.len() / 2;
    svg[mid] ^= 0x20;
    std::fs::write(&figure, &svg).unwrap();
    let audit = p.run(&["audit"]);
    assert_eq!(audit.status.code(), Some(1));
    let a = text(&audit.stdout);
    assert!(a.contains("FAIL  report.figure_2_32_gauge") && a.contains("corrupt"), "{a}");
    // the next run sees the corrupt figure and redraws it
    let out = p.ok(&["run"]);
    assert_eq!(ran(&out), ["report"], "{out}");
    assert!(p.ok(&["audit"]).contains("audit passed"));
    // `report` builds nothing more when all is fresh, and says where the page is
    let out = p.ok(&["report"]);
    assert!(out.contains("0 run") && out.contains("report: artifacts/report/page.html"), "{out}");
}

#[test]
fn a_campaign_without_runs_gets_a_report_that_says_it_has_no_measured_run() {
    let p = Scratch::new("report-no-runs");
    let spec = p.read("pipeline.yaml");
    let mut without = spec.clone();
    for n in 1..=6 {
        without = without.replace(&format!(", log: runs/exp{n}}}"), "}");
    }
    assert!(!without.contains("log: runs/"));
    p.write("pipeline.yaml", &without);
    let out = p.run(&["run", "-q"]);
    assert!(out.status.success(), "{}", text(&out.stderr));
    // nothing failed: the report is drawn, in the lock, and says why chapter 6 is empty
    let lock = p.lock();
    assert!(lock["stages"]["simulation_summary"].is_mapping());
    assert!(lock["stages"]["report"].is_mapping());
    let page = std::fs::read_to_string(p.path("artifacts/report/page.html")).unwrap();
    assert!(
        page.contains("This campaign has no measured run"),
        "the runs section says why it is empty"
    );
    assert!(page.contains("id=\"table-6-2\""), "Table 6.2 gives the simulated experiments");
}

#[test]
fn a_matrix_sweep_expands_to_readable_unique_ids_and_one_more_value_runs_only_its_entries_and_the_summaries() {
    let p = Scratch::new("sweep");
    let spec = p.read("pipeline.yaml");
    let last = last_entry(&spec) + "\n";
    let last = last.as_str();
    let sweep = |mus: &str| {
        spec.replace(
            last,
            &format!("{last}  - {{matrix: {{direction: [forward, backward], mean_speed_m_s: [1.5, 2.0, 2.5], vehicle.friction_coefficient: [{mus}]}}, id: mu}}\n"),
        )
    };
    // the issue's example: 2 x 3 x 4 = 24 entries, each id made from its values
    p.write("pipeline.yaml", &sweep("0.25, 0.3, 0.35, 0.4"));
    let dag = p.ok(&["dag"]);
    let swept: Vec<&str> = dag.lines().filter(|l| l.starts_with("simulation@mu-")).collect();
    assert_eq!(swept.len(), 24, "{dag}");
    assert!(
        dag.contains("simulation@mu-backward-mean_speed_m_s-2p5-friction_coefficient-0p35 (simulation)"),
        "{dag}"
    );
    // no track_run for entries without a log
    assert!(!dag.contains("track_run@mu-"), "{dag}");
    // the override is a param of the run: checked, folded into the vehicle, keyed
    let e = p.ok(&["explain", "simulation@mu-forward-mean_speed_m_s-1p5-friction_coefficient-0p4"]);
    assert!(e.contains("kind simulation") && e.contains("* params"), "{e}");

    // a mistyped override is refused with the entry's line, and nothing runs
    let line = spec.lines().position(|l| l == last.trim_end()).unwrap() + 2;
    p.write(
        "pipeline.yaml",
        &sweep("0.25").replace("vehicle.friction_coefficient", "vehicle.friction_coeficient"),
    );
    let out = p.run(&["run", "-q"]);
    assert_eq!(out.status.code(), Some(2));
    let err = text(&out.stderr);
    assert!(
        err.contains(&format!("pipeline.yaml:{line}:"))
            && err.contains("`vehicle.friction_coeficient` is not a param of the vehicle model"),
        "{err}"
    );
    assert!(!p.path("pipeline.lock").exists());
    // ids must be unique: two sweeps with one prefix and one value collide
    let twice = sweep("0.25").replace(
        "id: mu}\n",
        "id: mu}\n  - {matrix: {direction: [forward], mean_speed_m_s: [1.5], vehicle.friction_coefficient: [0.25]}, id: mu}\n",
    );
    p.write("pipeline.yaml", &twice);
    let err = text(&p.run(&["dag"]).stderr);
    assert!(
        err.contains("ids must be unique") && err.contains(&format!("line {}", line + 1)),
        "{err}"
    );

    // a small sweep, run; then one more friction value: its entries and the summaries only
    p.write(
        "pipeline.yaml",
        &spec.replace(
            last,
            &format!("{last}  - {{matrix: {{direction: [forward], mean_speed_m_s: [2.0], vehicle.friction_coefficient: [0.25, 0.35]}}, id: mu}}\n"),
        ),
    );
    p.ok(&["run", "-q"]);
    let summary = p.ok(&["show", "simulation@mu-forward-mean_speed_m_s-2p0-friction_coefficient-0p25.summary"]);
    let header: Vec<&str> = summary
        .lines()
        .find(|l| l.starts_with("experiment\t"))
        .unwrap()
        .split('\t')
        .collect();
    let row: Vec<&str> = summary.lines().last().unwrap().split('\t').collect();
    let at = header.iter().position(|h| *h == "friction_coefficient").unwrap();
    assert_eq!(row[at], "0.250000", "{summary}");
    let table = p.ok(&["show", "sensitivity.by_param", "-n", "40"]);
    assert!(
        table.contains("\"reduced\"\t\"friction_coefficient\"\t\"forward\"\t0.250000\t1")
            && table.contains("\"full_3d\"\t\"friction_coefficient\"\t\"forward\"\t0.250000\t1"),
        "{table}"
    );
    p.write(
        "pipeline.yaml",
        &spec.replace(
            last,
            &format!("{last}  - {{matrix: {{direction: [forward], mean_speed_m_s: [2.0], vehicle.friction_coefficient: [0.25, 0.35, 0.45]}}, id: mu}}\n"),
        ),
    );
    let out = p.ok(&["run"]);
    assert_eq!(
        sorted(ran(&out)),
        [
            "report",
            "sensitivity",
            "simulation@mu-forward-mean_speed_m_s-2p0-friction_coefficient-0p45",
            "simulation_3d@mu-forward-mean_speed_m_s-2p0-friction_coefficient-0p45",
            "simulation_summary",
            "validation"
        ],
        "{out}"
    );
    // more friction, more lateral force in the second curve
    let runs = p.ok(&["show", "sensitivity.by_param", "-n", "40"]);
    let force = |mu: &str| -> f64 {
        let row = runs
            .lines()
            .find(|l| l.starts_with(&format!("\"reduced\"\t\"friction_coefficient\"\t\"forward\"\t{mu}")))
            .unwrap_or_else(|| panic!("{mu} in {runs}"));
        row.split('\t').nth(5).unwrap().parse().unwrap()
    };
    assert!(
        force("0.250000") < force("0.350000") && force("0.350000") < force("0.450000"),
        "{runs}"
    );

    // the canonical params' digests are remembered (params_memo.rs): the memo gives the
    // keys a fresh canonicalization gives, and never hides a bad param
    let memo = p.path("artifacts/.params-memo.json");
    assert!(memo.exists(), "an invocation on an existing store writes the memo");
    let stage = "simulation@mu-forward-mean_speed_m_s-2p0-friction_coefficient-0p45";
    let with_memo = p.ok(&["explain", stage]);
    std::fs::remove_file(&memo).unwrap();
    assert_eq!(p.ok(&["explain", stage]), with_memo);
    assert!(memo.exists());
    let status = p.run(&["status"]);
    assert_eq!(status.status.code(), Some(0), "{}", text(&status.stdout));
    let spec_now = p.read("pipeline.yaml");
    p.write(
        "pipeline.yaml",
        &spec_now.replace("vehicle.friction_coefficient", "vehicle.friction_coeficient"),
    );
    let out = p.run(&["run", "-q"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(
        text(&out.stderr).contains(&format!("pipeline.yaml:{line}:")),
        "{}",
        text(&out.stderr)
    );
}

/// Whether a missing test service is a failure rather than a skip: CI sets
/// WHEELRAIL_REQUIRE_SERVICES after scripts/install-test-services.sh.
fn services_required() -> bool {
    std::env::var_os("WHEELRAIL_REQUIRE_SERVICES").is_some()
}

/// A real S3-protocol server on loopback for the cache tests: moto (from PyPI, as DVC
/// tests its S3 remote), started here and stopped on drop. None when moto is not
/// installed, unless WHEELRAIL_REQUIRE_SERVICES is set (CI), where that is a failure.
struct S3Server {
    child: std::process::Child,
    endpoint: String,
}

impl S3Server {
    fn start() -> Option<S3Server> {
        let required = services_required();
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let child = match Command::new("moto_server")
            .args(["-H", "127.0.0.1", "-p", &port.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
        {
            Ok(c) => c,
            Err(e) => {
                assert!(!required, "moto_server cannot start ({e}); run scripts/install-test-services.sh");
                eprintln!("skipped: no moto_server ({e}); scripts/install-test-services.sh installs it");
                return None;
            }
        };
        let server = S3Server {
            child,
            endpoint: format!("http://127.0.0.1:{port}"),
        };
        let t0 = std::time::Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(t0.elapsed() < Duration::from_secs(30), "moto_server did not listen on {port}");
            std::thread::sleep(Duration::from_millis(100));
        }
        Some(server)
    }

    /// Runs boto3 against the server (bucket creation, and a corrupted object).
    fn python(&self, code: &str) {
        let script = format!(
            "import boto3\nc = boto3.client('s3', endpoint_url='{}', aws_access_key_id='test', aws_secret_access_key='test', region_name='us-east-1')\n{code}\n",
            self.endpoint
        );
        let out = Command::new("python3").arg("-c").arg(&script).output().unwrap();
        assert!(out.status.success(), "{}", text(&out.stderr));
    }

    fn stop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for S3Server {
    fn drop(&mut self) {
        self.stop();
    }
}

#[test]
fn the_s3_cache_serves_hits_runs_misses_refuses_corrupt_objects_and_survives_a_lost_server() {
    let Some(mut s3) = S3Server::start() else { return };
    s3.python("c.create_bucket(Bucket='wheelrail')");
    let p = Scratch::new("s3-cache");
    let store = |name: &str| p.path(&format!("store-{name}")).display().to_string();
    let with_cache = |name: &str, args: &[&str]| -> Output {
        let store = store(name);
        let mut all = vec!["--store", store.as_str(), "--cache", "s3://wheelrail/campaign"];
        all.extend_from_slice(args);
        p.cmd(&all)
            .env("AWS_ACCESS_KEY_ID", "test")
            .env("AWS_SECRET_ACCESS_KEY", "test-secret-never-printed")
            .env("AWS_ENDPOINT_URL", &s3.endpoint)
            .env("AWS_ALLOW_HTTP", "true")
            .output()
            .unwrap()
    };
    let lock_of = |name: &str| std::fs::read_to_string(p.path(&format!("store-{name}/pipeline.lock"))).unwrap();
    let cached = |stdout: &str| stdout.lines().filter(|l| l.starts_with("cached   ")).count();

    // machine A: every stage misses, runs, and is uploaded
    let a = with_cache("a", &["run"]);
    assert!(a.status.success(), "{}", text(&a.stderr));
    let all_stages = stages_of(&SMALL_RUNS);
    assert_eq!(sorted(ran(&text(&a.stdout))), all_stages);
    // machine B, an empty store: every stage is a hit, nothing runs, the same lock
    let b = with_cache("b", &["run"]);
    assert!(b.status.success(), "{}", text(&b.stderr));
    let out = text(&b.stdout);
    assert!(ran(&out).is_empty() && cached(&out) == all_stages.len(), "{out}");
    assert_eq!(lock_of("a"), lock_of("b"));
    assert!(with_cache("b", &["audit"]).status.success());
    for o in [&a, &b] {
        assert!(!text(&o.stdout).contains("test-secret") && !text(&o.stderr).contains("test-secret"));
    }

    // an object whose bytes do not hash to its name is refused, its stage runs here,
    // and the good bytes go back; the next machine gets them
    let lock: Value = serde_yaml_ng::from_str(&lock_of("a")).unwrap();
    let hash = lock["stages"]["station_sync"]["outputs"]["centre_line"]["hash"].as_str().unwrap();
    let object = format!("campaign/objects/{}.parquet", hash.trim_start_matches("blake3:"));
    s3.python(&format!(
        "c.put_object(Bucket='wheelrail', Key='{object}', Body=b'not the centre line')"
    ));
    let c = with_cache("c", &["run"]);
    assert!(c.status.success(), "{}", text(&c.stderr));
    let err = text(&c.stderr);
    assert!(
        err.contains("does not hash to its name; refused") && err.contains("station_sync runs here"),
        "{err}"
    );
    assert_eq!(ran(&text(&c.stdout)), ["station_sync"]);
    assert_eq!(lock_of("c"), lock_of("a"));
    let d = with_cache("d", &["run"]);
    assert_eq!(cached(&text(&d.stdout)), all_stages.len(), "{}", text(&d.stderr));

    // a key record of another build (another compiler or locked crate) is a miss: the
    // stage runs here, and its record goes back with this build
    let fit_key = lock["stages"]["geometry_fit"]["key"]
        .as_str()
        .unwrap()
        .trim_start_matches("blake3:")
        .to_owned();
    s3.python(&format!(
        "import json\nk='campaign/keys/{fit_key}.json'\nr=json.loads(c.get_object(Bucket='wheelrail', Key=k)['Body'].read())\n\
         assert r['build'].startswith('blake3:')\nr['build']='blake3:'+'0'*64\nc.put_object(Bucket='wheelrail', Key=k, Body=json.dumps(r).encode())"
    ));
    let h = with_cache("h", &["run"]);
    assert!(h.status.success(), "{}", text(&h.stderr));
    assert_eq!(ran(&text(&h.stdout)), ["geometry_fit"], "{}", text(&h.stdout));
    assert_eq!(lock_of("h"), lock_of("a"));

    // a changed param: its stage misses and runs; what follows has the same inputs
    // (early cutoff), so the same keys, and is a hit
    p.write(
        "pipeline.yaml",
        &p.read("pipeline.yaml")
            .replace("duplicate_distance_mm: 20.0", "duplicate_distance_mm: 15.0"),
    );
    let e = with_cache("e", &["run"]);
    assert!(e.status.success(), "{}", text(&e.stderr));
    let out = text(&e.stdout);
    assert_eq!(sorted(ran(&out)), ["report", "station_sync"], "{out}");
    assert!(out.contains("cached   geometry_fit"), "{out}");

    // push and pull move a store's results, as dvc push and pull do
    let f = with_cache("f", &["pull"]);
    assert!(!f.status.success(), "nothing to pull without a lock");
    std::fs::create_dir_all(p.path("store-f")).unwrap();
    std::fs::copy(p.path("store-a/pipeline.lock"), p.path("store-f/pipeline.lock")).unwrap();
    p.write(
        "pipeline.yaml",
        &p.read("pipeline.yaml")
            .replace("duplicate_distance_mm: 15.0", "duplicate_distance_mm: 20.0"),
    );
    let pushed = with_cache("a", &["push"]);
    assert!(text(&pushed.stdout).contains("key records"), "{}", text(&pushed.stderr));
    let pulled = with_cache("f", &["pull"]);
    assert!(pulled.status.success(), "{}", text(&pulled.stderr));
    assert!(text(&pulled.stdout).contains("pulled"), "{}", text(&pulled.stdout));
    let fresh = text(&p.run(&["--store", &store("f"), "run"]).stdout);
    assert!(fresh.contains(&format!("0 run, {} fresh", all_stages.len())), "{fresh}");

    // gc of the cache: what store a's lock does not reference (machine e's station_sync
    // and report) is listed but kept, since it was written in the last 30 days (it may
    // be a colleague's on another branch); with --older-than 0 it is deleted, and a new
    // machine still gets every stage
    let listed = text(&with_cache("a", &["gc", "-q"]).stdout);
    assert!(
        listed.contains("s3://wheelrail/campaign: 0 objects and 0 key records")
            && listed.contains("s3://wheelrail/campaign: kept ")
            && listed.contains("written in the last 30 days"),
        "{listed}"
    );
    let kept = text(&with_cache("a", &["gc", "--delete", "-q"]).stdout);
    assert!(
        kept.contains("s3://wheelrail/campaign: 0 objects and 0 key records, 0 bytes, deleted"),
        "{kept}"
    );
    assert!(kept.contains("s3://wheelrail/campaign: kept "), "{kept}");
    let deleted = text(&with_cache("a", &["gc", "--delete", "--older-than", "0", "-q"]).stdout);
    let cache_line = deleted
        .lines()
        .find(|l| l.starts_with("s3://wheelrail/campaign:"))
        .unwrap_or_else(|| panic!("{deleted}"));
    assert!(!cache_line.contains(": 0 objects") && cache_line.ends_with("deleted"), "{deleted}");
    let after = text(&with_cache("a", &["gc", "--older-than", "0", "-q"]).stdout);
    assert!(
        after.contains("s3://wheelrail/campaign: 0 objects and 0 key records") && !after.contains("kept "),
        "{after}"
    );
    let bad = with_cache("a", &["gc", "--older-than=-1"]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(text(&bad.stderr).contains("is not a number of days"), "{}", text(&bad.stderr));
    let i = with_cache("i", &["run"]);
    assert_eq!(cached(&text(&i.stdout)), all_stages.len(), "{}", text(&i.stderr));

    // the server lost mid-run: a warning, and the analysis finishes here
    p.write(
        "pipeline.yaml",
        &p.read("pipeline.yaml").replace("settle_trim_s: 0.5", "settle_trim_s: 0.45"),
    );
    let store_g = store("g");
    let run = p
        .cmd(&["--store", &store_g, "--cache", "s3://wheelrail/campaign", "run", "-q"])
        .env("AWS_ACCESS_KEY_ID", "test")
        .env("AWS_SECRET_ACCESS_KEY", "test")
        .env("AWS_ENDPOINT_URL", &s3.endpoint)
        .env("AWS_ALLOW_HTTP", "true")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(800));
    s3.stop();
    let g = run.wait_with_output().unwrap();
    assert!(g.status.success(), "{}", text(&g.stderr));
    assert!(text(&g.stderr).contains("running without the cache"), "{}", text(&g.stderr));
    assert!(p.run(&["--store", &store_g, "status"]).status.success());
}

/// Whether a SLURM cluster answers here (scripts/slurm-local.sh starts one); with
/// WHEELRAIL_REQUIRE_SLURM set (CI, once the cluster is up), its absence is a failure.
/// The SLURM tests share the one node, and the arrays test fails it on purpose (a job
/// lost to a node failure), which would fail the jobs of another SLURM test running
/// beside it (seen: the executor test's calibration job ended NODE_FAIL when the two
/// ran at once). Each holds this for its whole run.
static ONE_SLURM_TEST_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn slurm_available() -> bool {
    let up = Command::new("sinfo")
        .args(["-h", "-o", "%T"])
        .output()
        .is_ok_and(|o| o.status.success() && String::from_utf8_lossy(&o.stdout).contains("idle"))
        // and it runs a job within a minute and a half (a node that never does would
        // hang the test rather than fail it)
        && Command::new("timeout")
            .args(["90", "sbatch", "--wait", "--quiet", "--output=/dev/null", "--wrap", "true"])
            .status()
            .is_ok_and(|s| s.success());
    if !up {
        assert!(
            std::env::var_os("WHEELRAIL_REQUIRE_SLURM").is_none(),
            "no idle SLURM node; run scripts/slurm-local.sh"
        );
        eprintln!("skipped: no SLURM cluster here (scripts/slurm-local.sh starts one)");
    }
    up
}

fn squeue_jobs(name_prefix: &str) -> Vec<String> {
    let out = Command::new("squeue").args(["-h", "-o", "%i %j"]).output().unwrap();
    text(&out.stdout)
        .lines()
        .filter(|l| l.split_whitespace().nth(1).is_some_and(|n| n.starts_with(name_prefix)))
        .map(|l| l.split_whitespace().next().unwrap().to_owned())
        .collect()
}

/// The `build` line of `explain` and the arithmetic line under it.
fn explained_build(out: &str) -> (String, String) {
    let build = out.lines().find(|l| l.contains("build   ")).unwrap_or_default();
    let arithmetic = out.lines().find(|l| l.contains("floating-point arithmetic")).unwrap_or_default();
    (
        build.split_whitespace().nth(2).unwrap_or_default().to_owned(),
        arithmetic.rsplit(' ').next().unwrap_or_default().to_owned(),
    )
}

#[test]
fn a_job_spec_from_a_host_of_other_arithmetic_is_refused_before_the_stage_runs() {
    let p = Scratch::new("job-build");
    let (build, arithmetic) = explained_build(&p.ok(&["explain", "station_sync"]));
    assert!(build.starts_with("blake3:") && arithmetic.len() == 16, "{build} {arithmetic}");
    // a spec as a submitting host of another build writes it
    std::fs::create_dir_all(p.path("jobs")).unwrap();
    p.write(
        "jobs/station_sync.job.json",
        &format!(
            r#"{{"stage": "station_sync", "key": "blake3:{}", "inputs": [], "build": "blake3:{}"}}"#,
            "0".repeat(64),
            "1".repeat(64)
        ),
    );
    p.write(
        "jobs/tasks.tsv",
        &format!("station_sync\t{}\n", p.path("jobs/station_sync.job.json").display()),
    );
    let out = p.run(&["exec-stage", "--tasks", p.path("jobs/tasks.tsv").to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
    let err = text(&out.stderr);
    assert!(
        err.contains("this node computes other floating-point bits than the host that submitted the job")
            && err.contains(&build.trim_start_matches("blake3:")[..8])
            && err.contains("11111111"),
        "{err}"
    );
    // the reason is left beside the job file for the coordinator, and nothing ran
    assert!(std::fs::read_to_string(p.path("jobs/station_sync.failed.txt")).is_ok_and(|f| f.contains("floating-point")));
    assert!(!p.path("artifacts/station_sync").exists(), "the stage ran");
}

/// qemu's user-mode CPU models of three x86-64 levels: v2 (SSE4.2, no AVX, no FMA), v3
/// (AVX2 and FMA) and v4 (AVX-512; qemu 7.2's TCG lacks it and says so on stderr, and
/// runs the model without it).
const EMULATED_CPUS: [&str; 3] = ["Nehalem", "Haswell", "Skylake-Server"];

/// Whether qemu-x86_64 runs here (Debian's qemu-user; scripts/install-test-services.sh
/// installs it). Without it the test skips, unless WHEELRAIL_REQUIRE_SERVICES is set
/// (CI), where that is a failure.
fn qemu_x86_64() -> bool {
    if !cfg!(target_arch = "x86_64") {
        eprintln!("skipped: not an x86-64 build");
        return false;
    }
    let ok = Command::new("qemu-x86_64")
        .arg("-version")
        .output()
        .is_ok_and(|o| o.status.success());
    let required = services_required();
    assert!(ok || !required, "qemu-x86_64 does not run; run scripts/install-test-services.sh");
    if !ok {
        eprintln!("skipped: no qemu-x86_64 here (apt-get install qemu-user)");
    }
    ok
}

#[test]
fn every_x86_64_level_computes_the_same_bits_so_an_emulated_nehalem_writes_the_native_lock() {
    if !qemu_x86_64() {
        return;
    }
    let p = Scratch::new("arithmetic");
    let emulated = |cpu: &str, args: &[&str]| {
        let out = Command::new("qemu-x86_64")
            .args(["-cpu", cpu, BIN, "-C"])
            .arg(&p.dir)
            .args(args)
            .env_remove("WHEELRAIL_DATA")
            .env_remove("WHEELRAIL_STORE")
            .output()
            .unwrap();
        assert!(out.status.success(), "{cpu}: wheelrail {args:?}\n{}", text(&out.stderr));
        text(&out.stdout)
    };
    // one fingerprint, so one build part of the key, on every level
    let here = explained_build(&p.ok(&["explain", "station_sync"]));
    for cpu in EMULATED_CPUS {
        assert_eq!(
            explained_build(&emulated(cpu, &["explain", "station_sync"])),
            here,
            "{cpu} is another build"
        );
    }
    // a cold run without AVX or FMA, up to the first run's simulations by both models
    // (the 3D one is chaotic: a last bit anywhere would show in its curve means)
    emulated("Nehalem", &["run", "-q", "simulation@exp1", "simulation_3d@exp1"]);
    let native = ran_store(&SMALL_RUNS);
    let native_lock: Value = serde_yaml_ng::from_str(&std::fs::read_to_string(native.join("pipeline.lock")).unwrap()).unwrap();
    let ran = p.lock()["stages"].as_mapping().unwrap().clone();
    let names: Vec<&str> = ran.keys().filter_map(|k| k.as_str()).collect();
    for stage in ["geometry_fit", "irregularities", "simulation@exp1", "simulation_3d@exp1"] {
        assert!(names.contains(&stage), "{stage} did not run: {names:?}");
    }
    for (stage, entry) in &ran {
        let stage = stage.as_str().unwrap();
        assert_eq!(
            entry, &native_lock["stages"][stage],
            "{stage}: the emulated Nehalem's lock entry differs"
        );
        // and the bytes themselves, file by file
        for e in std::fs::read_dir(p.path(&format!("artifacts/{stage}"))).unwrap().flatten() {
            let theirs = std::fs::read(native.join(format!("artifacts/{stage}")).join(e.file_name())).unwrap();
            assert!(std::fs::read(e.path()).unwrap() == theirs, "{stage}/{:?} differs", e.file_name());
        }
    }
}

#[test]
fn the_slurm_executor_gives_the_local_bytes_and_a_failed_or_cancelled_job_is_a_failure() {
    let _node = ONE_SLURM_TEST_AT_A_TIME.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if !slurm_available() {
        return;
    }
    let p = Scratch::new("slurm");
    // the whole analysis as SLURM jobs against the store: the same lock, byte for byte
    let out = p.run(&["run", "--executor", "slurm", "--max-jobs", "4"]);
    assert!(out.status.success(), "{}\n{}", text(&out.stdout), text(&out.stderr));
    assert_eq!(sorted(ran(&text(&out.stdout))), stages_of(&SMALL_RUNS));
    let local = std::fs::read_to_string(ran_store(&SMALL_RUNS).join("pipeline.lock")).unwrap();
    assert!(p.read("pipeline.lock") == local, "the SLURM run's lock differs from the local one");
    assert!(p.ok(&["audit"]).contains("audit passed"));

    // a job that fails: the stage's name, the job's state and its log
    edit_csv(&p, "data/survey/sync_P.csv", |lines| lines.truncate(3));
    let out = p.run(&["run", "--executor", "slurm", "station_sync"]);
    assert_eq!(out.status.code(), Some(2));
    let err = text(&out.stderr);
    assert!(
        err.contains("stage `station_sync`: SLURM job") && err.contains("ended FAILED") && err.contains("its log"),
        "{err}"
    );
    assert!(p.lock()["stages"]["station_sync"]["key"].as_str().is_some(), "the old entry stays");

    // a job cancelled from outside is a failure, never a result
    let child = p
        .cmd(&["run", "--executor", "slurm", "station_sync"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    let job = loop {
        if let Some(j) = squeue_jobs("wr-station_sync").first() {
            break j.clone();
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "the job never showed in squeue");
        std::thread::sleep(Duration::from_millis(50));
    };
    Command::new("scancel").arg(&job).status().unwrap();
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = text(&out.stderr);
    assert!(err.contains("ended CANCELLED") || err.contains("ended LOST"), "{err}");

    // Ctrl-C cancels what was submitted
    std::fs::copy(Path::new(ROOT).join("data/survey/sync_P.csv"), p.path("data/survey/sync_P.csv")).unwrap();
    p.write(
        "pipeline.yaml",
        &p.read("pipeline.yaml").replace("settle_trim_s: 0.5", "settle_trim_s: 0.45"),
    );
    let child = p
        .cmd(&["run", "--executor", "slurm", "-q"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while squeue_jobs("wr-").is_empty() {
        assert!(t0.elapsed() < Duration::from_secs(60), "no job showed in squeue");
        std::thread::sleep(Duration::from_millis(50));
    }
    Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(text(&out.stderr).contains("interrupted: cancelled"), "{}", text(&out.stderr));
    let t0 = std::time::Instant::now();
    while !squeue_jobs("wr-").is_empty() {
        assert!(t0.elapsed() < Duration::from_secs(30), "jobs left in the queue after Ctrl-C");
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn a_twin_campaign_made_at_friction_0_4_is_calibrated_back_to_0_4_by_the_3d_model() {
    let p = Scratch::with_default_pipeline("friction-0p4");
    let campaign = p.path("mu0p4");
    let config = p.path("mu0p4.yaml");
    std::fs::write(&config, "runs:\n  friction_coefficient: 0.4\n").unwrap();
    p.ok(&[
        "twin",
        "--out",
        campaign.to_str().unwrap(),
        "--seed",
        "11",
        "--config",
        config.to_str().unwrap(),
    ]);
    let truth = std::fs::read_to_string(campaign.join("truth/campaign.yaml")).unwrap();
    assert!(truth.contains("friction_coefficient: 0.4"), "{truth}");
    // the model that drove the runs, on the runs alone; without the realisations at the
    // optimum, which widen the intervals but leave the value (the descent's end) as it is
    let spec = p.read("pipeline.yaml");
    let narrowed = spec
        .replace("      models: [reduced, full_3d]\n", "      models: [full_3d]\n")
        .replace(
            "      targets: [runs, thesis_table_6_2]\n",
            "      targets: [runs]\n      optimum_members: 0\n",
        );
    assert_ne!(narrowed, spec, "the calibration's params moved in pipeline.yaml");
    p.write("pipeline.yaml", &narrowed);
    let data = campaign.to_str().unwrap();
    p.ok(&["--data", data, "run", "-q", "calibration"]);
    let out = p.run(&["--data", data, "validate"]);
    let report = text(&out.stdout);
    assert!(out.status.success(), "{report}");
    let line = report
        .lines()
        .find(|l| l.contains("full 3D model's friction coefficient from the runs"))
        .unwrap_or_else(|| panic!("no calibration check:\n{report}"));
    assert!(line.trim_end().ends_with("pass"), "{line}");
    let shown = p.ok(&["--data", data, "show", "calibration.identified"]);
    let mu: f64 = shown
        .lines()
        .find(|l| l.starts_with("\"full_3d\"\t\"runs\"\t\"friction_coefficient\""))
        .and_then(|l| l.split('\t').nth(3))
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no identified friction:\n{shown}"));
    assert!((mu - 0.4).abs() <= 0.02, "identified {mu} for 0.4");
}

/// Lays the page out in headless Chromium, where it is installed, and lists the tables
/// whose box is wider than the space it has: on a 1280 px screen Table 6.2 must fit
/// whole (the campaign's columns beside the thesis's), and as printed (the print
/// stylesheet applied at A4's text width) none may be cut.
fn tables_fit_the_page_in_a_browser(p: &Scratch, html: &str) {
    let Some(chromium) = ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .find(|b| Command::new(b).arg("--version").output().is_ok_and(|o| o.status.success()))
    else {
        eprintln!("skipped: no Chromium to lay the report out (the page's tables are not checked in a browser)");
        return;
    };
    // the widths of the tables that overflow their box, read back from the DOM
    let probe = "<script>document.body.setAttribute('data-cut', Array.from(document.querySelectorAll('div.scroll')).filter(function (e) { return e.scrollWidth > e.clientWidth + 1; }).map(function (e) { return e.parentElement.id; }).join(' '));</script></body>";
    let layout = |name: &str, page: String, width_px: u32| -> Vec<String> {
        let file = p.path(name);
        std::fs::write(&file, page.replace("</body>", probe)).unwrap();
        let profile = p.path(&format!("{name}.profile"));
        let out = Command::new(chromium)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--no-first-run",
                "--disable-background-networking",
            ])
            .arg(format!("--user-data-dir={}", profile.display()))
            .arg(format!("--window-size={width_px},900"))
            .arg("--dump-dom")
            .arg(format!("file://{}", file.display()))
            .output()
            .unwrap();
        let dom = text(&out.stdout);
        let cut = dom
            .split_once("data-cut=\"")
            .and_then(|(_, rest)| rest.split_once('"'))
            .unwrap_or_else(|| panic!("Chromium laid out no page: {}", text(&out.stderr)))
            .0;
        cut.split_whitespace().map(str::to_owned).collect()
    };
    let screen = layout("screen.html", html.to_owned(), 1280);
    assert!(
        !screen.contains(&"table-6-2".to_owned()),
        "Table 6.2 scrolls at 1280 px: {screen:?}"
    );
    // the print stylesheet on screen, at A4's text width (210 mm less 2 x 10 mm at 96 px/in)
    let printed = layout("print.html", html.replace("@media print {", "@media all {"), 718);
    assert!(printed.is_empty(), "tables cut in print: {printed:?}");
}

/// Git in a scratch project, with an identity of its own.
fn git(p: &Scratch, args: &[&str]) -> String {
    let out = Command::new("git")
        .arg("-C")
        .arg(&p.dir)
        .args(args)
        .env("GIT_AUTHOR_NAME", "wheelrail test")
        .env("GIT_AUTHOR_EMAIL", "test@wheelrail.invalid")
        .env("GIT_COMMITTER_NAME", "wheelrail test")
        .env("GIT_COMMITTER_EMAIL", "test@wheelrail.invalid")
        .output()
        .unwrap();
    assert!(out.status.success(), "git {args:?}: {}{}", text(&out.stdout), text(&out.stderr));
    text(&out.stdout)
}

/// A scratch project as a git repository with its first commit.
fn git_project(name: &str, runs: &[&str]) -> Scratch {
    let p = Scratch::with_runs(name, runs);
    p.write(".gitignore", "/artifacts\n");
    git(&p, &["init", "-q", "-b", "main"]);
    git(&p, &["add", "-A"]);
    git(&p, &["commit", "-q", "-m", "campaign"]);
    p
}

/// Sets (or replaces) the friction coefficient of experiment `id`'s entry.
fn set_friction(p: &Scratch, id: &str, mu: &str) {
    let spec = p.read("pipeline.yaml");
    let mut out = Vec::new();
    for line in spec.lines() {
        let entry = format!("  - {{id: {id}, ");
        if let Some(rest) = line.strip_prefix(&entry) {
            let rest = match rest.strip_prefix("vehicle: {friction_coefficient: ") {
                Some(r) => r.split_once("}, ").unwrap().1,
                None => rest,
            };
            out.push(format!("{entry}vehicle: {{friction_coefficient: {mu}}}, {rest}"));
        } else {
            out.push(line.to_owned());
        }
    }
    p.write("pipeline.yaml", &(out.join("\n") + "\n"));
}

/// The object files of a scratch store, by name.
fn objects(p: &Scratch) -> std::collections::BTreeSet<String> {
    std::fs::read_dir(p.path("artifacts/objects"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect()
}

/// Object file names a lock text references.
fn lock_objects(lock: &str) -> std::collections::BTreeSet<String> {
    let lock: Value = serde_yaml_ng::from_str(lock).unwrap();
    let mut out = std::collections::BTreeSet::new();
    for (_, entry) in lock["stages"].as_mapping().unwrap() {
        for (_, o) in entry["outputs"].as_mapping().unwrap() {
            let ext = match o["media_type"].as_str() {
                Some("text/html") => "html",
                Some("image/svg+xml") => "svg",
                _ => "parquet",
            };
            out.insert(format!("{}.{ext}", o["hash"].as_str().unwrap().trim_start_matches("blake3:")));
        }
    }
    out
}

#[test]
fn gc_lists_what_no_kept_lock_references_deletes_it_only_when_asked_keeps_a_named_revision_and_waits_for_no_run() {
    let p = git_project("gc", &["exp1", "exp2"]);
    p.with_store_of(&["exp1", "exp2"]);
    git(&p, &["add", "pipeline.lock"]);
    git(&p, &["commit", "-q", "-m", "results"]);
    git(&p, &["tag", "v1"]);
    let v1_lock = p.read("pipeline.lock");
    assert!(
        p.ok(&["gc"]).contains("0 objects and 0 key records"),
        "a fresh store has no garbage"
    );

    // a friction change: its simulations, the summaries and the report move
    set_friction(&p, "exp1", "0.35");
    p.ok(&["run", "-q"]);

    // diff: the param and the cells of Table 6.2 that moved, old and new
    let d = p.ok(&["diff"]);
    assert!(
        d.contains("changed simulation@exp1") && d.contains("param vehicle.friction_coefficient 0.3 -> 0.35"),
        "{d}"
    );
    assert!(d.contains("output table_6_2:"), "{d}");
    let json: serde_json::Value = serde_json::from_str(&p.ok(&["diff", "--json"])).unwrap();
    let summary = json["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["stage"] == "simulation_summary")
        .unwrap();
    let cells = summary["outputs"][0]["cells"].as_array().unwrap();
    let moved = cells
        .iter()
        .find(|c| c["row"].as_str().unwrap().contains("exp1") && c["column"] == "simulation_n")
        .unwrap_or_else(|| panic!("{cells:?}"));
    let (old, new): (f64, f64) = (
        moved["old"].as_str().unwrap().parse().unwrap(),
        moved["new"].as_str().unwrap().parse().unwrap(),
    );
    assert!(
        (moved["change"].as_f64().unwrap() - (new - old)).abs() < 1e-5 && new > old,
        "{moved}"
    );
    // rows of other experiments did not move
    assert!(cells.iter().all(|c| !c["row"].as_str().unwrap().contains("exp2")), "{cells:?}");
    assert!(p.ok(&["diff", "--md"]).contains("| `simulation@exp1` | changed |"));
    assert!(p.ok(&["diff", "v1", "HEAD"]).contains("no changes"));

    // gc lists exactly the objects of v1 the working lock no longer references, with
    // their bytes, and deletes nothing
    let garbage: std::collections::BTreeSet<String> = lock_objects(&v1_lock)
        .difference(&lock_objects(&p.read("pipeline.lock")))
        .cloned()
        .collect();
    assert!(!garbage.is_empty());
    let before = objects(&p);
    let listed = p.ok(&["gc"]);
    for name in &garbage {
        let bytes = std::fs::metadata(p.path(&format!("artifacts/objects/{name}"))).unwrap().len();
        assert!(listed.contains(&format!("{bytes:>12}  {name}")), "{name} not listed:\n{listed}");
    }
    assert!(listed.contains(&format!("{} objects and", garbage.len())), "{listed}");
    assert_eq!(objects(&p), before, "gc without --delete deleted something");
    // the tagged revision keeps them
    assert!(p.ok(&["gc", "--keep", "v1", "-q"]).contains(": 0 objects"));
    assert!(p.ok(&["gc", "--keep-tags", "-q"]).contains(": 0 objects"));
    let bad = p.run(&["gc", "--keep", "no-such-rev"]);
    assert_eq!(bad.status.code(), Some(2));
    assert!(
        text(&bad.stderr).contains("`no-such-rev` is not a git revision"),
        "{}",
        text(&bad.stderr)
    );

    // refused while a run holds the store
    let running = p
        .cmd(&["run", "-q", "--force", "calibration"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while !p.path("artifacts/.run-in-progress").exists() {
        assert!(t0.elapsed() < Duration::from_secs(20), "the run never started");
        std::thread::sleep(Duration::from_millis(20));
    }
    let refused = p.run(&["gc", "--delete"]);
    assert_eq!(refused.status.code(), Some(2));
    assert!(
        text(&refused.stderr).contains("gc refused: a wheelrail run holds the store lock"),
        "{}",
        text(&refused.stderr)
    );
    assert_eq!(objects(&p), before);
    let mut running = running;
    let _ = running.kill();
    let _ = running.wait();

    // --delete removes exactly those; then audit passes and a run is a no-op
    assert!(p.ok(&["gc", "--delete", "-q"]).contains("deleted"));
    let after = objects(&p);
    assert_eq!(
        before.difference(&after).cloned().collect::<std::collections::BTreeSet<_>>(),
        garbage
    );
    p.ok(&["audit"]);
    let out = p.ok(&["run"]);
    assert!(ran(&out).is_empty(), "{out}");
    // what gc took is named, not compared, by a diff that needs it
    assert!(p.ok(&["diff"]).contains("pass --cache to fetch it"));
}

#[test]
fn a_value_tried_again_comes_from_the_run_cache_and_the_trace_says_how_each_stage_came() {
    let p = Scratch::with_runs("run-cache", &["exp1", "exp2", "exp3"]);
    let target = ["run", "sensitivity"];
    let sims = |out: &str| ran(out).into_iter().filter(|s| s.starts_with("simulation")).count();
    set_friction(&p, "exp1", "0.30");
    p.ok(&target);
    set_friction(&p, "exp1", "0.35");
    // a dry run counts what would run and writes nothing
    let lock_before = p.read("pipeline.lock");
    let objects_before = objects(&p);
    let dry = p.ok(&["run", "-n", "sensitivity"]);
    assert!(
        dry.lines()
            .any(|l| l.split_whitespace().collect::<Vec<_>>() == ["simulation", "1", "0", "0", "2"]),
        "{dry}"
    );
    assert!(dry.contains("nothing written"), "{dry}");
    assert_eq!(p.read("pipeline.lock"), lock_before);
    assert_eq!(objects(&p), objects_before);
    assert_eq!(sims(&p.ok(&target)), 2);
    set_friction(&p, "exp1", "0.30");
    let dry = p.ok(&["run", "-n", "sensitivity"]);
    assert!(
        dry.lines()
            .any(|l| l.split_whitespace().collect::<Vec<_>>() == ["simulation", "0", "1", "0", "2"]),
        "{dry}"
    );
    // the third step: no simulation, both taken from the run-cache
    let third = p.ok(&target);
    assert_eq!(sims(&third), 0, "{third}");
    assert!(
        third.contains("reused   simulation@exp1@") && third.contains("reused   simulation_3d@exp1@"),
        "{third}"
    );
    // and the sensitivity too: its inputs are those of the first step again
    assert!(
        third.contains("reused   sensitivity@") && third.contains("3 from the run-cache"),
        "{third}"
    );
    assert_eq!(p.read("pipeline.lock"), lock_before);

    // --force reruns the stage; its dependants stay fresh when its bytes do not change
    let forced = p.ok(&["run", "sensitivity", "--force", "simulation@exp2"]);
    assert_eq!(ran(&forced), ["simulation@exp2"], "{forced}");
    assert!(forced.contains("fresh    sensitivity"), "{forced}");

    // a record of another build is a miss
    let key = p.key_of("simulation@exp3");
    let record_path = p.path(&format!("artifacts/keys/{}.json", key.trim_start_matches("blake3:")));
    let mut record: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&record_path).unwrap()).unwrap();
    record["build"] = serde_json::Value::String(format!("blake3:{}", "0".repeat(64)));
    std::fs::write(&record_path, serde_json::to_vec(&record).unwrap()).unwrap();
    set_friction(&p, "exp3", "0.35");
    p.ok(&target);
    set_friction(&p, "exp3", "0.30");
    let again = p.ok(&target);
    assert!(ran(&again).contains(&"simulation@exp3".to_string()), "{again}");
    assert!(!again.contains("reused   simulation@exp3@"), "{again}");

    // the trace: one line per stage per run, with how it came
    let trace = p.read("artifacts/.trace.tsv");
    let mut lines = trace.lines();
    assert_eq!(
        lines.next().unwrap().split('\t').collect::<Vec<_>>()[..4],
        ["run_id", "stage", "key", "status"]
    );
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split('\t').collect()).collect();
    assert!(rows.iter().all(|r| r.len() == 9), "{trace}");
    let runs: std::collections::BTreeSet<&str> = rows.iter().map(|r| r[0]).collect();
    assert_eq!(runs.len(), 6, "{trace}");
    let closure = rows.iter().filter(|r| r[0] == rows[0][0]).count();
    for run in &runs {
        let stages: Vec<&str> = rows.iter().filter(|r| r[0] == *run).map(|r| r[1]).collect();
        assert_eq!(stages.len(), closure, "run {run}: {stages:?}");
        assert_eq!(stages.iter().collect::<std::collections::BTreeSet<_>>().len(), closure);
    }
    let status_of = |run: &str, stage: &str| rows.iter().find(|r| r[0] == run && r[1] == stage).unwrap()[3].to_owned();
    let order: Vec<&str> = rows.iter().map(|r| r[0]).fold(Vec::new(), |mut v, r| {
        if v.last() != Some(&r) {
            v.push(r);
        }
        v
    });
    assert_eq!(status_of(order[0], "simulation@exp1"), "ran");
    assert_eq!(status_of(order[1], "simulation@exp1"), "ran");
    assert_eq!(status_of(order[2], "simulation@exp1"), "run-cache");
    assert_eq!(status_of(order[2], "geometry_fit"), "fresh");
    assert!(rows
        .iter()
        .filter(|r| r[3] == "ran")
        .all(|r| r[7].parse::<f64>().unwrap() >= 0.0 && !r[8].is_empty()));
    // a stage's own messages, in its log
    let log = p.read("artifacts/.logs/simulation@exp3.log");
    assert!(log.contains("second curve") && log.contains("done in"), "{log}");
}

#[test]
fn two_branches_that_add_experiments_merge_without_a_hand_edit_of_the_lock() {
    let p = git_project("merge-lock", &SMALL_RUNS);
    p.with_store_of(&SMALL_RUNS);
    p.write(".gitattributes", "pipeline.lock merge=wheelrail-lock\n");
    git(
        &p,
        &["config", "merge.wheelrail-lock.driver", &format!("{BIN} merge-lock %O %A %B")],
    );
    p.ok(&["run", "-q"]);
    git(&p, &["add", "-A"]);
    git(&p, &["commit", "-q", "-m", "results"]);
    let spec = p.read("pipeline.yaml");
    let last = last_entry(&spec);
    let last = last.as_str();
    let exp1 = spec.lines().find(|l| l.contains("{id: exp1,")).unwrap();

    git(&p, &["checkout", "-q", "-b", "exp7"]);
    p.write(
        "pipeline.yaml",
        &spec.replace(last, &format!("{last}\n  - {{id: exp7, direction: forward, mean_speed_m_s: 1.2}}")),
    );
    p.ok(&["run", "-q"]);
    git(&p, &["commit", "-q", "-am", "exp7"]);

    git(&p, &["checkout", "-q", "main"]);
    git(&p, &["checkout", "-q", "-b", "exp8"]);
    p.write(
        "pipeline.yaml",
        &spec.replace(exp1, &format!("  - {{id: exp8, direction: backward, mean_speed_m_s: 1.2}}\n{exp1}")),
    );
    p.ok(&["run", "-q"]);
    git(&p, &["commit", "-q", "-am", "exp8"]);

    git(&p, &["checkout", "-q", "exp7"]);
    git(&p, &["merge", "-q", "--no-edit", "exp8"]);
    assert_eq!(git(&p, &["status", "--porcelain"]), "", "the merge left changes or conflicts");
    let lock = p.lock();
    assert!(lock["stages"]["simulation@exp7"]["key"].is_string() && lock["stages"]["simulation@exp8"]["key"].is_string());
    // both branches' simulations are fresh; only what aggregates over all experiments runs
    let status = text(&p.run(&["status"]).stdout);
    assert!(
        status.contains("fresh    simulation@exp7") && status.contains("fresh    simulation@exp8"),
        "{status}"
    );
    let out = p.ok(&["run"]);
    assert!(
        ran(&out)
            .iter()
            .all(|s| !s.starts_with("simulation@") && !s.starts_with("simulation_3d@")),
        "{out}"
    );
    assert!(p.run(&["status"]).status.success(), "{}", text(&p.run(&["status"]).stdout));
}

#[test]
fn slurm_arrays_run_a_sweep_with_the_local_bytes_and_a_job_lost_to_a_node_failure_is_retried() {
    let _node = ONE_SLURM_TEST_AT_A_TIME.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if !slurm_available() {
        return;
    }
    let sweep = "  - {matrix: {direction: [forward], mean_speed_m_s: [1.5], vehicle.friction_coefficient: [0.21, 0.23, 0.25, 0.27, 0.29, 0.31]}, id: sw}\n";
    let with_sweep = |p: &Scratch| {
        let spec = p.read("pipeline.yaml");
        let last = last_entry(&spec);
        p.write("pipeline.yaml", &spec.replace(&last, &format!("{last}\n{}", sweep.trim_end())));
    };
    // the local reference
    let local = Scratch::warm("slurm-array-local", &SMALL_RUNS);
    with_sweep(&local);
    local.ok(&["run", "-q", "simulation", "simulation_3d"]);

    let p = Scratch::warm("slurm-array", &SMALL_RUNS);
    with_sweep(&p);
    let out = p.run(&[
        "run",
        "--executor",
        "slurm",
        "--array",
        "--max-jobs",
        "32",
        "simulation",
        "simulation_3d",
    ]);
    assert!(out.status.success(), "{}\n{}", text(&out.stdout), text(&out.stderr));
    let ran_here = ran(&text(&out.stdout));
    // the sweep's six entries, each by both models
    assert_eq!(ran_here.len(), 12, "{ran_here:?}");
    assert!(ran_here.iter().all(|s| s.contains("@sw-")), "{ran_here:?}");
    assert!(
        p.read("pipeline.lock") == local.read("pipeline.lock"),
        "the arrays' lock differs from the local one"
    );
    // every one of them ran as a task of one of two arrays (one per pipeline stage)
    let trace = p.read("artifacts/.trace.tsv");
    let places: std::collections::BTreeSet<String> = trace
        .lines()
        .filter(|l| l.contains("@sw-") && l.split('\t').nth(3) == Some("ran"))
        .map(|l| l.split('\t').nth(4).unwrap().to_owned())
        .collect();
    assert_eq!(places.len(), 12, "{trace}");
    let arrays: std::collections::BTreeSet<&str> = places
        .iter()
        .map(|w| w.strip_prefix("slurm:").unwrap().split_once('_').expect("an array task id").0)
        .collect();
    assert_eq!(arrays.len(), 2, "{places:?}");

    // batches: every run of the simulation forced (the sweep's six and the pipeline's
    // own), three per array task; the same bytes
    let out = p.run(&[
        "run",
        "--executor",
        "slurm",
        "--array",
        "--batch",
        "3",
        "--force",
        "simulation",
        "simulation",
    ]);
    assert!(out.status.success(), "{}\n{}", text(&out.stdout), text(&out.stderr));
    assert_eq!(ran(&text(&out.stdout)).len(), 6 + SMALL_RUNS.len());
    assert!(p.read("pipeline.lock") == local.read("pipeline.lock"));

    // a node that goes down under a running job: the job ends NODE_FAIL and is resubmitted
    let spec = p.read("pipeline.yaml");
    let last = last_entry(&spec);
    p.write(
        "pipeline.yaml",
        &spec.replace(
            &last,
            &format!("{last}\n  - {{id: slow, direction: forward, mean_speed_m_s: 0.25}}"),
        ),
    );
    let child = p
        .cmd(&["run", "--executor", "slurm", "--retries", "1", "simulation@slow"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // the node the job runs on
    let t0 = std::time::Instant::now();
    let node = loop {
        let q = text(&Command::new("squeue").args(["-h", "-o", "%j %T %N"]).output().unwrap().stdout);
        if let Some(l) = q.lines().find(|l| l.starts_with("wr-simulation@slow RUNNING ")) {
            break l.rsplit(' ').next().unwrap().to_owned();
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "the job never ran: {q}");
        std::thread::sleep(Duration::from_millis(50));
    };
    let down = [
        "update".to_owned(),
        format!("nodename={node}"),
        "state=down".into(),
        "reason=wheelrail-test".into(),
    ];
    assert!(Command::new("scontrol").args(&down).status().unwrap().success());
    std::thread::sleep(Duration::from_secs(2));
    // the node comes back by itself when its slurmd registers again (ReturnToService=2);
    // resume it where it has not yet (an error where it has: ignored)
    let _ = Command::new("scontrol")
        .args(["update".to_owned(), format!("nodename={node}"), "state=resume".into()])
        .stderr(Stdio::null())
        .status();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}\n{}", text(&out.stdout), text(&out.stderr));
    let err = text(&out.stderr);
    assert!(err.contains("ended NODE_FAIL; resubmitted (retry 1 of 1)"), "{err}");
    assert!(p.lock()["stages"]["simulation@slow"]["key"].is_string());

    // a batch whose first stage fails: that stage is a failure naming its own error, the
    // other's result is recorded
    let spec = p.read("pipeline.yaml");
    p.write(
        "pipeline.yaml",
        &spec.replace(
            &last,
            &format!(
                "{last}\n  - {{id: nofit, direction: forward, mean_speed_m_s: 1.5, ramp_up_m: 500.0}}\n  - {{id: fits, direction: backward, mean_speed_m_s: 1.5}}"
            ),
        ),
    );
    let out = p.run(&["run", "--executor", "slurm", "--batch", "2", "simulation@nofit", "simulation@fits"]);
    assert_eq!(out.status.code(), Some(2), "{}", text(&out.stdout));
    let err = text(&out.stderr);
    assert!(
        err.contains("stage `simulation@nofit`: SLURM job") && err.contains("do not fit in the run's"),
        "{err}"
    );
    assert_eq!(ran(&text(&out.stdout)), ["simulation@fits"], "{}", text(&out.stdout));
    assert!(p.lock()["stages"]["simulation@fits"]["key"].is_string());
    assert!(p.lock()["stages"]["simulation@nofit"].is_null());
}

#[test]
fn a_stage_s_slurm_resources_are_checked_like_params_naming_the_line() {
    let p = Scratch::new("resources");
    let spec = p.read("pipeline.yaml");
    let with = |resources: &str| {
        spec.replacen(
            "  simulation_summary:\n    uses: simulation_summary\n",
            &format!("  simulation_summary:\n    uses: simulation_summary\n    resources: {resources}\n"),
            1,
        )
    };
    let line = with("{}").lines().position(|l| l.starts_with("    resources:")).unwrap() + 1;
    p.write("pipeline.yaml", &with("{cpus: 2, mem: 4G, time: \"0:30:00\", account: rail}"));
    assert!(p.ok(&["dag"]).contains("simulation_summary"));
    for (bad, named) in [
        ("{mem: 4GB}", "resources.mem"),
        ("{time: an hour}", "resources.time"),
        ("{cpus: 0}", "resources.cpus"),
    ] {
        p.write("pipeline.yaml", &with(bad));
        let out = p.run(&["status"]);
        assert_eq!(out.status.code(), Some(2));
        let err = text(&out.stderr);
        assert!(
            err.contains(&format!("pipeline.yaml:{line}:")) && err.contains(named),
            "{bad}: {err}"
        );
    }
    p.write("pipeline.yaml", &with("{memory: 4G}"));
    let err = text(&p.run(&["status"]).stderr);
    assert!(err.contains("unknown field `memory`"), "{err}");
}

/// The paths the stat cache has entries for, read from its layout (store.rs): a magic
/// line, the blake3 of the rest, then per entry a u32 path length, the path, and 8 + 16
/// + 32 bytes of size, mtime and hash.
fn stat_cache_paths(bytes: &[u8]) -> std::collections::BTreeSet<String> {
    let rest = bytes
        .strip_prefix(b"wheelrail stat cache 1\n".as_slice())
        .expect("the stat cache's magic line");
    let (sum, mut body) = rest.split_at(32);
    assert_eq!(blake3::hash(body).as_bytes(), sum, "the stat cache's checksum");
    let mut paths = std::collections::BTreeSet::new();
    while !body.is_empty() {
        let len = u32::from_le_bytes(body[..4].try_into().unwrap()) as usize;
        paths.insert(String::from_utf8(body[4..4 + len].to_vec()).unwrap());
        body = &body[4 + len + 8 + 16 + 32..];
    }
    paths
}

#[test]
fn a_cold_run_leaves_the_stat_cache_and_the_params_memo_ready_and_a_write_after_it_is_still_seen() {
    let p = Scratch::new("stat-written");
    assert!(!p.path("artifacts").exists(), "a new store");
    p.ok(&["run", "-q", "geometry_fit"]);
    // the params' digests too (params_memo.rs), though there was no store to write them
    // to when the pipeline loaded: else the first up-to-date run canonicalizes again
    assert!(p.path("artifacts/.params-memo.json").exists(), "the cold run wrote no params memo");
    // every object the run wrote is in the stat cache already, with an mtime in the past
    let known = stat_cache_paths(&std::fs::read(p.path("artifacts/.stat-cache.bin")).unwrap());
    for name in objects(&p) {
        let path = p.path(&format!("artifacts/objects/{name}")).display().to_string();
        assert!(known.contains(&path), "{name} not in the stat cache");
        let age = SystemTime::now()
            .duration_since(std::fs::metadata(&path).unwrap().modified().unwrap())
            .unwrap();
        assert!(age > Duration::from_secs(5), "{name}: mtime {age:?} ago");
    }
    // and every view, its link stamped in the past too, so the next run stats the links
    let views = std::fs::read_dir(p.path("artifacts/geometry_fit")).unwrap();
    let views: Vec<_> = views.map(|e| e.unwrap().path()).filter(|v| v.is_symlink()).collect();
    assert!(views.len() >= 2, "{views:?}");
    for view in views {
        assert!(
            known.contains(&view.display().to_string()),
            "{} not in the stat cache",
            view.display()
        );
        let age = SystemTime::now()
            .duration_since(std::fs::symlink_metadata(&view).unwrap().modified().unwrap())
            .unwrap();
        assert!(age > Duration::from_secs(5), "{}: mtime {age:?} ago", view.display());
    }
    // a byte flipped at once, the size kept: the next run sees it
    let lock = p.lock();
    let hash = lock["stages"]["geometry_fit"]["outputs"]["horizontal"]["hash"].as_str().unwrap();
    let object = p.path(&format!("artifacts/objects/{}.parquet", hash.trim_start_matches("blake3:")));
    let mut bytes = std::fs::read(&object).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0xff;
    std::fs::write(&object, &bytes).unwrap();
    let out = p.ok(&["run", "geometry_fit"]);
    assert!(out.contains("corrupt in the store") && ran(&out) == ["geometry_fit"], "{out}");
}
