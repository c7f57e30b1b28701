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

use crate::digest::{Content, Digest, StageKey};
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
    pub max_jobs: usize,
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

struct Submitted {
    job: String,
    instance: Instance,
    current: Current,
    result: PathBuf,
    log: PathBuf,
}

pub struct Slurm {
    options: Options,
    exe: PathBuf,
    /// Arguments that locate the project on the node: -C, --data, --store.
    locate: Vec<String>,
    jobs_dir: PathBuf,
    submitted: Vec<Submitted>,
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
fn file_stem(stage: &str) -> String {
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
            submitted: Vec::new(),
            interrupted,
        })
    }

    pub fn has_room(&self) -> bool {
        self.submitted.len() < self.options.max_jobs.max(1)
    }

    /// Submits one stage as one job.
    pub fn submit(&mut self, instance: Instance, current: Current) -> Result<(), SlurmError> {
        let stem = file_stem(&instance.name);
        let spec_path = self.jobs_dir.join(format!("{stem}.job.json"));
        let result = self.jobs_dir.join(format!("{stem}.result.json"));
        let log = self.jobs_dir.join(format!("{stem}.log"));
        let _ = std::fs::remove_file(&result);
        let spec = JobSpec {
            stage: instance.name.clone(),
            key: current.key,
            inputs: current.inputs.clone(),
        };
        let bytes = serde_json::to_vec_pretty(&spec).map_err(|e| SlurmError::Command {
            command: "job spec".into(),
            message: e.to_string(),
        })?;
        crate::store::atomic_write(&spec_path, &bytes).map_err(|e| SlurmError::Command {
            command: "job spec".into(),
            message: format!("{}: {e}", spec_path.display()),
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
            quote(&instance.name),
            "--job".into(),
            quote(&spec_path.display().to_string()),
        ]);
        let mut args = vec![
            "--parsable".to_owned(),
            format!("--job-name=wr-{stem}"),
            format!("--output={}", log.display()),
            "--ntasks=1".into(),
        ];
        if let Some(p) = &self.options.partition {
            args.push(format!("--partition={p}"));
        }
        args.push(format!("--wrap={}", words.join(" ")));
        let out = run_command("sbatch", &args)?;
        let job = out.trim().split(';').next().unwrap_or("").to_owned();
        self.submitted.push(Submitted {
            job,
            instance,
            current,
            result,
            log,
        });
        Ok(())
    }

    /// Cancels every job still submitted.
    pub fn cancel_all(&mut self) -> usize {
        let ids: Vec<String> = self.submitted.iter().map(|s| s.job.clone()).collect();
        if !ids.is_empty() {
            let _ = run_command("scancel", &ids);
        }
        let n = ids.len();
        self.submitted.clear();
        n
    }

    /// The state SLURM gives a job that has left the queue; None when it forgot it.
    fn final_state(job: &str) -> Option<String> {
        let out = run_command("scontrol", &["show".into(), "job".into(), job.into()]).ok()?;
        out.split_whitespace().find_map(|w| w.strip_prefix("JobState=")).map(str::to_owned)
    }

    /// Waits until one submitted job has ended, or until `until` (None then); returns
    /// its stage and what it gave.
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
            let ids: Vec<String> = self.submitted.iter().map(|s| s.job.clone()).collect();
            let queue = run_command("squeue", &["-h".into(), "-o".into(), "%i %T".into(), "-j".into(), ids.join(",")]).unwrap_or_default();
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
                let state = Self::final_state(&s.job).unwrap_or_else(|| "LOST (SLURM no longer knows the job)".into());
                let result = if state == "COMPLETED" {
                    check_result(&s, store)
                } else {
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
                        state,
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
