//! The SLURM executor (`run --executor slurm`): each ready stage becomes one `sbatch`
//! job that runs this same binary on the node (`exec-stage`) against the store, which
//! the cluster shares through its file system. The job writes its outputs' objects and
//! a result record; the coordinator follows the job with `squeue` and `scontrol show
//! job`, checks the record against the stage's key and every object against its hash,
//! and only then records the stage in the lock, as the local executor does. A job that
//! ends in any state but COMPLETED, or that SLURM no longer knows, is a failure and
//! never a result. Ctrl-C cancels every job submitted.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::digest::{Build, Content, Digest, StageKey};
use crate::lock::{LockedInput, LockedOutput};
use crate::pipeline::{Instance, Project};
use crate::state::Current;
use crate::store::Store;

/// What the coordinator hands a job: the stage and the key parts it was keyed with.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobSpec {
    pub stage: String,
    pub key: Digest<StageKey>,
    pub inputs: Vec<LockedInput>,
    /// The coordinator's build, arithmetic included: a node whose libm or CPU computes
    /// other bits would store its results under keys that do not describe them.
    pub build: Digest<Build>,
}

/// What a job leaves for the coordinator.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JobResult {
    pub key: Digest<StageKey>,
    pub outputs: BTreeMap<String, LockedOutput>,
    pub summary: Vec<String>,
    pub wall_time_s: f64,
    /// The job's SLURM id and its process's peak resident memory, for the trace.
    #[serde(default)]
    pub job_id: String,
    #[serde(default)]
    pub peak_rss_mb: Option<f64>,
}

#[derive(Debug, Clone)]
pub struct Options {
    pub partition: Option<String>,
    /// SLURM jobs (array tasks count one each) in the queue at once.
    pub max_jobs: usize,
    /// Ready stages of one pipeline stage go as one job array (`sbatch --array`).
    pub array: bool,
    /// Stages one job (or array task) runs one after another.
    pub batch: usize,
    /// Resubmissions of a stage whose job ended NODE_FAIL, PREEMPTED, TIMEOUT or
    /// BOOT_FAIL (never FAILED: that is the stage's own failure).
    pub retries: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum SlurmError {
    #[error("slurm: `{command}` failed: {message}")]
    Command { command: String, message: String },
    #[error("stage `{stage}`: SLURM job {job} ended {state}{log}")]
    Job {
        stage: String,
        job: String,
        state: String,
        log: String,
    },
    #[error("stage `{stage}`: SLURM job {job} completed but its result is not to be trusted: {message}")]
    Result { stage: String, job: String, message: String },
    #[error("interrupted: cancelled {0} SLURM job(s)")]
    Interrupted(usize),
}

/// End states after which a job is resubmitted when retries are left: the node or the
/// scheduler ended it, not the stage.
const RETRIED: [&str; 4] = ["NODE_FAIL", "PREEMPTED", "TIMEOUT", "BOOT_FAIL"];

/// A stage waiting to be submitted (arrays are formed from these).
struct Queued {
    instance: Instance,
    current: Current,
    attempts: usize,
}

struct Submitted {
    /// The job (`123`) or array task (`123_4`) that runs it; stages batched together
    /// share one.
    job: String,
    instance: Instance,
    current: Current,
    result: PathBuf,
    failure: PathBuf,
    log: PathBuf,
    attempts: usize,
}

pub struct Slurm {
    options: Options,
    exe: PathBuf,
    /// Arguments that locate the project on the node: -C, --data, --store.
    locate: Vec<String>,
    jobs_dir: PathBuf,
    queued: Vec<Queued>,
    submitted: Vec<Submitted>,
    /// Final states already asked of `scontrol`, by job or task.
    states: BTreeMap<String, String>,
    /// Submissions so far: names the task lists of arrays and batches.
    sequence: usize,
    /// What the user should hear (a retried job), for the run to print.
    notes: Vec<String>,
    interrupted: Arc<AtomicBool>,
}

fn run_command(program: &str, args: &[String]) -> Result<String, SlurmError> {
    let out = Command::new(program).args(args).output().map_err(|e| SlurmError::Command {
        command: program.to_owned(),
        message: e.to_string(),
    })?;
    if !out.status.success() {
        return Err(SlurmError::Command {
            command: format!("{program} {}", args.join(" ")),
            message: String::from_utf8_lossy(&out.stderr).trim().to_owned(),
        });
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// A word for `sh -c`, quoted.
fn quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', "'\\''"))
}

/// A stage name as a file name (`simulation@exp1` stays readable).
pub fn file_stem(stage: &str) -> String {
    stage
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '@' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// The pipeline stage an instance belongs to (`simulation` for `simulation@exp3`).
fn stage_of(instance: &str) -> &str {
    instance.split_once('@').map_or(instance, |(b, _)| b)
}

fn job_spec_path(jobs_dir: &Path, stage: &str) -> PathBuf {
    jobs_dir.join(format!("{}.job.json", file_stem(stage)))
}

/// Where a job leaves a stage's result, beside its spec.
pub fn result_path(spec: &Path) -> PathBuf {
    beside(spec, ".result.json")
}

/// Where a job leaves a stage's failure, beside its spec.
pub fn failure_path(spec: &Path) -> PathBuf {
    beside(spec, ".failed.txt")
}

/// `<stem>.job.json`'s sibling `<stem><suffix>`.
fn beside(spec: &Path, suffix: &str) -> PathBuf {
    let name = spec.file_name().and_then(|n| n.to_str()).unwrap_or("").replace(".job.json", suffix);
    spec.with_file_name(name)
}

impl Slurm {
    pub fn new(options: Options, project: &Project) -> Result<Slurm, SlurmError> {
        let (root, data_root, store_root) = (&project.root, &project.data_root, &project.store_root);
        let exe = std::env::current_exe().map_err(|e| SlurmError::Command {
            command: "current_exe".into(),
            message: e.to_string(),
        })?;
        let absolute = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf()).display().to_string();
        let locate = vec![
            "-C".into(),
            absolute(root),
            "--data".into(),
            absolute(data_root),
            "--store".into(),
            absolute(store_root),
        ];
        let jobs_dir = store_root.join("artifacts").join(".slurm");
        std::fs::create_dir_all(&jobs_dir).map_err(|e| SlurmError::Command {
            command: "mkdir".into(),
            message: format!("{}: {e}", jobs_dir.display()),
        })?;
        let interrupted = Arc::new(AtomicBool::new(false));
        // Ctrl-C sets the flag; `wait` then cancels what was submitted
        let _ = signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&interrupted));
        let _ = signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&interrupted));
        Ok(Slurm {
            options,
            exe,
            locate,
            jobs_dir,
            queued: Vec::new(),
            submitted: Vec::new(),
            states: BTreeMap::new(),
            sequence: 0,
            notes: Vec::new(),
            interrupted,
        })
    }

    /// Whether another stage may be handed over: at most `max_jobs` jobs (or array
    /// tasks) of `batch` stages each are queued or running.
    pub fn has_room(&self) -> bool {
        self.submitted.len() + self.queued.len() < self.options.max_jobs.max(1) * self.options.batch.max(1)
    }

    /// Takes a stage to run; it is submitted by `flush` (at once when neither arrays
    /// nor batches are asked for).
    pub fn submit(&mut self, instance: Instance, current: Current) -> Result<(), SlurmError> {
        self.queued.push(Queued {
            instance,
            current,
            attempts: 0,
        });
        if !self.options.array && self.options.batch <= 1 {
            self.flush()?;
        }
        Ok(())
    }

    /// Submits what `submit` took: per pipeline stage, groups of `batch` stages, as one
    /// array (`--array`) or one job per group.
    pub fn flush(&mut self) -> Result<(), SlurmError> {
        let queued = std::mem::take(&mut self.queued);
        let mut by_stage: BTreeMap<String, Vec<Queued>> = BTreeMap::new();
        for q in queued {
            by_stage.entry(stage_of(&q.instance.name).to_owned()).or_default().push(q);
        }
        for (stage, items) in by_stage {
            let batch = self.options.batch.max(1);
            let mut groups: Vec<Vec<Queued>> = Vec::new();
            for q in items {
                match groups.last_mut() {
                    Some(g) if g.len() < batch => g.push(q),
                    _ => groups.push(vec![q]),
                }
            }
            if self.options.array && groups.len() > 1 {
                self.submit_array(&stage, groups)?;
            } else {
                for g in groups {
                    self.submit_array(&stage, vec![g])?;
                }
            }
        }
        Ok(())
    }

    fn write_spec(&self, q: &Queued) -> Result<PathBuf, SlurmError> {
        let spec_path = job_spec_path(&self.jobs_dir, &q.instance.name);
        let _ = std::fs::remove_file(result_path(&spec_path));
        let _ = std::fs::remove_file(failure_path(&spec_path));
        let spec = JobSpec {
            stage: q.instance.name.clone(),
            key: q.current.key,
            inputs: q.current.inputs.clone(),
            build: crate::digest::this_build(),
        };
        let bytes = serde_json::to_vec_pretty(&spec).map_err(|e| SlurmError::Command {
            command: "job spec".into(),
            message: e.to_string(),
        })?;
        crate::store::atomic_write(&spec_path, &bytes).map_err(|e| SlurmError::Command {
            command: "job spec".into(),
            message: format!("{}: {e}", spec_path.display()),
        })?;
        Ok(spec_path)
    }

    /// One sbatch: `groups` as the tasks of an array (one group: a plain job), each task
    /// running its group's stages in order from a task list.
    fn submit_array(&mut self, stage: &str, groups: Vec<Vec<Queued>>) -> Result<(), SlurmError> {
        self.sequence += 1;
        let name = format!("{}-{}", file_stem(stage), self.sequence);
        let per_task = groups.iter().map(Vec::len).max().unwrap_or(1);
        let single = groups.len() == 1 && per_task == 1;
        let is_array = groups.len() > 1;
        // the task list: task t runs lines t*per_task .. (t+1)*per_task
        let mut list = String::new();
        let mut specs: Vec<Vec<PathBuf>> = Vec::new();
        for g in &groups {
            let mut paths = Vec::new();
            for q in g {
                let spec = self.write_spec(q)?;
                list.push_str(&format!("{}\t{}\n", q.instance.name, spec.display()));
                paths.push(spec);
            }
            // a short group is padded so that every task has `per_task` lines
            for _ in g.len()..per_task {
                list.push_str("-\t-\n");
            }
            specs.push(paths);
        }
        let list_path = self.jobs_dir.join(format!("{name}.tasks"));
        crate::store::atomic_write(&list_path, list.as_bytes()).map_err(|e| SlurmError::Command {
            command: "task list".into(),
            message: format!("{}: {e}", list_path.display()),
        })?;
        // polars sizes its pool from the host's cores; a job keeps to the CPUs SLURM
        // gave it (the bytes do not depend on the thread count)
        let mut words = vec![
            "POLARS_MAX_THREADS=\"${POLARS_MAX_THREADS:-${SLURM_CPUS_ON_NODE:-1}}\"".to_owned(),
            "exec".to_owned(),
            quote(&self.exe.display().to_string()),
        ];
        words.extend(self.locate.iter().map(|w| quote(w)));
        words.extend([
            "exec-stage".into(),
            "--tasks".into(),
            quote(&list_path.display().to_string()),
            "--task".into(),
            "\"${SLURM_ARRAY_TASK_ID:-0}\"".into(),
            "--per-task".into(),
            per_task.to_string(),
        ]);
        let log_name = if single {
            format!("{}.log", file_stem(&groups[0][0].instance.name))
        } else if groups.len() > 1 {
            format!("{name}_%a.log")
        } else {
            format!("{name}.log")
        };
        let log_pattern = self.jobs_dir.join(&log_name);
        let mut args = vec![
            "--parsable".to_owned(),
            format!(
                "--job-name=wr-{}",
                if single {
                    file_stem(&groups[0][0].instance.name)
                } else {
                    name.clone()
                }
            ),
            format!("--output={}", log_pattern.display()),
            "--ntasks=1".into(),
            // a node that fails is this run's to retry (--retries), not SLURM's to requeue
            "--no-requeue".into(),
        ];
        if is_array {
            args.push(format!("--array=0-{}", groups.len() - 1));
        }
        if let Some(p) = &self.options.partition {
            args.push(format!("--partition={p}"));
        }
        let resources = groups[0][0].instance.resources.clone();
        args.extend(resources.sbatch_args(per_task));
        args.push(format!("--wrap={}", words.join(" ")));
        let out = run_command("sbatch", &args)?;
        let job = out.trim().split(';').next().unwrap_or("").to_owned();
        for (t, (g, paths)) in groups.into_iter().zip(specs).enumerate() {
            let task = if is_array { format!("{job}_{t}") } else { job.clone() };
            let log = self.jobs_dir.join(log_name.replace("%a", &t.to_string()));
            for (q, spec) in g.into_iter().zip(paths) {
                self.submitted.push(Submitted {
                    job: task.clone(),
                    instance: q.instance,
                    current: q.current,
                    result: result_path(&spec),
                    failure: failure_path(&spec),
                    log: log.clone(),
                    attempts: q.attempts,
                });
            }
        }
        Ok(())
    }

    /// Notes for the user since the last call (a job retried).
    pub fn take_notes(&mut self) -> Vec<String> {
        std::mem::take(&mut self.notes)
    }

    /// Cancels every job still submitted.
    pub fn cancel_all(&mut self) -> usize {
        let mut ids: Vec<String> = self.submitted.iter().map(|s| s.job.clone()).collect();
        ids.sort();
        ids.dedup();
        if !ids.is_empty() {
            let _ = run_command("scancel", &ids);
        }
        let n = ids.len();
        self.submitted.clear();
        self.queued.clear();
        n
    }

    /// The state SLURM gives a job or array task that has left the queue; None when it
    /// forgot it.
    fn final_state(&mut self, job: &str) -> Option<String> {
        if let Some(s) = self.states.get(job) {
            return Some(s.clone());
        }
        let out = run_command("scontrol", &["show".into(), "job".into(), job.into()]).ok()?;
        let state = out.split_whitespace().find_map(|w| w.strip_prefix("JobState="))?.to_owned();
        self.states.insert(job.to_owned(), state.clone());
        Some(state)
    }

    /// Waits until one submitted stage's job has ended, or until `until` (None then);
    /// returns its stage and what it gave. A job the node or the scheduler ended is
    /// resubmitted while retries are left.
    #[allow(clippy::type_complexity)]
    pub fn wait_one(
        &mut self,
        store: &Store,
        until: std::time::Instant,
    ) -> Result<Option<(Instance, Current, Result<JobResult, SlurmError>)>, SlurmError> {
        loop {
            if self.interrupted.load(Ordering::SeqCst) {
                return Err(SlurmError::Interrupted(self.cancel_all()));
            }
            let mut masters: Vec<String> = self
                .submitted
                .iter()
                .map(|s| s.job.split('_').next().unwrap_or(&s.job).to_owned())
                .collect();
            masters.sort();
            masters.dedup();
            // -r: one line per array task, pending ones included
            let queue = run_command(
                "squeue",
                &[
                    "-h".into(),
                    "-r".into(),
                    "-o".into(),
                    "%i %T".into(),
                    "-j".into(),
                    masters.join(","),
                ],
            )
            .unwrap_or_default();
            let active: Vec<(&str, &str)> = queue
                .lines()
                .filter_map(|l| l.split_once(' '))
                .filter(|(_, state)| {
                    !matches!(
                        *state,
                        "COMPLETED"
                            | "FAILED"
                            | "CANCELLED"
                            | "TIMEOUT"
                            | "NODE_FAIL"
                            | "OUT_OF_MEMORY"
                            | "PREEMPTED"
                            | "BOOT_FAIL"
                            | "DEADLINE"
                    )
                })
                .collect();
            if let Some(done) = self.submitted.iter().position(|s| !active.iter().any(|(id, _)| *id == s.job)) {
                let s = self.submitted.remove(done);
                let state = self
                    .final_state(&s.job)
                    .unwrap_or_else(|| "LOST (SLURM no longer knows the job)".into());
                // a batch's stage may have finished before a sibling failed
                let finished = s.result.exists();
                if RETRIED.contains(&state.as_str()) && !finished && s.attempts < self.options.retries {
                    self.notes.push(format!(
                        "stage `{}`: SLURM job {} ended {state}; resubmitted (retry {} of {})",
                        s.instance.name,
                        s.job,
                        s.attempts + 1,
                        self.options.retries
                    ));
                    self.queued.push(Queued {
                        instance: s.instance,
                        current: s.current,
                        attempts: s.attempts + 1,
                    });
                    self.flush()?;
                    continue;
                }
                let result = if state == "COMPLETED" || finished {
                    check_result(&s, store)
                } else {
                    let failure = std::fs::read_to_string(&s.failure)
                        .map(|t| format!(": {}", t.trim()))
                        .unwrap_or_default();
                    let tail = std::fs::read_to_string(&s.log)
                        .map(|t| {
                            let lines: Vec<&str> = t.lines().collect();
                            let from = lines.len().saturating_sub(15);
                            format!("; its log ({}):\n{}", s.log.display(), lines[from..].join("\n"))
                        })
                        .unwrap_or_default();
                    Err(SlurmError::Job {
                        stage: s.instance.name.clone(),
                        job: s.job.clone(),
                        state: format!("{state}{failure}"),
                        log: tail,
                    })
                };
                return Ok(Some((s.instance, s.current, result)));
            }
            if std::time::Instant::now() >= until {
                return Ok(None);
            }
            std::thread::sleep(Duration::from_millis(250));
        }
    }
}

/// A completed job's record, trusted only when it is for this key and every object it
/// names is in the store with the bytes its name says.
fn check_result(s: &Submitted, store: &Store) -> Result<JobResult, SlurmError> {
    let bad = |message: String| SlurmError::Result {
        stage: s.instance.name.clone(),
        job: s.job.clone(),
        message,
    };
    let bytes = std::fs::read(&s.result).map_err(|e| bad(format!("no result record {}: {e}", s.result.display())))?;
    let r: JobResult = serde_json::from_slice(&bytes).map_err(|e| bad(format!("unreadable result record: {e}")))?;
    if r.key != s.current.key {
        return Err(bad(format!(
            "the record is for key {}, not {}",
            r.key.short(),
            s.current.key.short()
        )));
    }
    for (name, o) in &r.outputs {
        let path = store.object_path_with(&o.hash, o.extension());
        let ok = std::fs::read(&path).is_ok_and(|b| Digest::<Content>::of_bytes(&b) == o.hash);
        if !ok {
            return Err(bad(format!("output `{name}` is missing or corrupt in the store")));
        }
    }
    Ok(r)
}
