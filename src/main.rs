//! wheelrail: reruns the analysis of a thesis on wheel-rail contact forces measured on
//! a 1:10 scaled vehicle, as a declarative pipeline of content-addressed stages.
//!
//! Exit codes: 0 success; 1 a check failed (stale `status`, failed `audit` or
//! `validate`); 2 an error (bad input, bad spec, a failed stage, a busy store).

mod audit;
mod bench;
mod cache;
mod canon;
mod diff;
mod digest;
mod gc;
mod inspect;
mod key;
mod lock;
mod merge_lock;
mod params_memo;
mod pipeline;
mod progress;
mod registry;
mod revision;
mod run;
mod run_record;
mod slurm;
mod spec;
mod state;
mod store;
mod tabular;
mod threads;
mod trace;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use pipeline::Locations;

#[derive(Parser)]
#[command(
    name = "wheelrail",
    version,
    about = "The thesis analysis of wheel-rail contact forces on a 1:10 scaled vehicle, as a content-addressed pipeline"
)]
struct Cli {
    /// Project directory (holds pipeline.yaml).
    #[arg(short = 'C', long = "project", global = true, default_value = ".")]
    project: PathBuf,
    /// Campaign directory to read instead of the spec's `data:`; its artifacts and lock
    /// then live in DIR/.wheelrail unless --store is given.
    #[arg(long, global = true, env = "WHEELRAIL_DATA", value_name = "DIR")]
    data: Option<PathBuf>,
    /// Directory for artifacts/ and pipeline.lock.
    #[arg(long, global = true, env = "WHEELRAIL_STORE", value_name = "DIR")]
    store: Option<PathBuf>,
    /// A shared result cache, s3://bucket[/prefix] (credentials from the AWS_*
    /// variables): stale stages are looked up there first, and what runs is uploaded.
    #[arg(long, global = true, env = "WHEELRAIL_CACHE", value_name = "URL")]
    cache: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum Executor {
    Local,
    Slurm,
}

#[derive(Subcommand)]
enum Command {
    /// Run the stale stages (all, or the named ones and what they need).
    Run {
        /// Stages to bring up to date, with what they need: a name (`geometry_fit`), a
        /// run of a fanned-out stage (`simulation@exp3`) or all its runs (`simulation`).
        /// None: every stage.
        stages: Vec<String>,
        /// Stages run at once (default: the number of cores).
        #[arg(short, long)]
        jobs: Option<usize>,
        /// Wait for another run to release the store instead of exiting.
        #[arg(long)]
        wait: bool,
        /// Print only failures and the report's path, not each stage.
        #[arg(short, long)]
        quiet: bool,
        /// Where stages run: on this machine's threads, or each as a SLURM job (sbatch)
        /// against the store, which the cluster must share.
        #[arg(long, value_enum, default_value_t = Executor::Local)]
        executor: Executor,
        /// SLURM partition for the jobs (the cluster's default without it).
        #[arg(long)]
        partition: Option<String>,
        /// Jobs in the SLURM queue at once (an array's tasks count one each).
        #[arg(long, default_value_t = 16)]
        max_jobs: usize,
        /// Submit the ready runs of one pipeline stage as one SLURM job array
        /// (`sbatch --array`) instead of a job each.
        #[arg(long)]
        array: bool,
        /// Stages each job (or array task) runs, one after another: fewer, longer jobs
        /// for short stages. Every result is still checked against its key.
        #[arg(long, value_name = "N", default_value_t = 1)]
        batch: usize,
        /// Resubmit a stage whose job ended NODE_FAIL, PREEMPTED, TIMEOUT or BOOT_FAIL up
        /// to N times (a FAILED job is the stage's failure and is never retried).
        #[arg(long, value_name = "N", default_value_t = 0)]
        retries: usize,
        /// Dry run: per stage kind, how many stages would run, come from the local
        /// run-cache or the --cache, or are fresh. Nothing is written.
        #[arg(short = 'n', long)]
        dry_run: bool,
        /// Rerun this stage even if it is fresh, without taking it from a cache; what
        /// depends on it reruns only if its bytes change. Repeatable; a fanned-out
        /// stage's base name (`simulation`) forces all its runs.
        #[arg(long, value_name = "STAGE")]
        force: Vec<String>,
    },
    /// Run stages for a SLURM job or array task (used by `run --executor slurm`).
    #[command(hide = true)]
    ExecStage {
        /// The task list the submitting run wrote: a stage and its job file per line.
        #[arg(long)]
        tasks: PathBuf,
        /// This task's number (an array's SLURM_ARRAY_TASK_ID; 0 for a plain job).
        #[arg(long, default_value_t = 0)]
        task: usize,
        /// Lines of the list each task runs.
        #[arg(long, default_value_t = 1)]
        per_task: usize,
    },
    /// Build what is stale up to the report, and say where it is (or open it).
    Report {
        /// Open the page with the system's opener (xdg-open, open).
        #[arg(long)]
        open: bool,
        /// Stages run at once (default: the number of cores).
        #[arg(short, long)]
        jobs: Option<usize>,
        /// Wait for another run to release the store instead of exiting.
        #[arg(long)]
        wait: bool,
        /// Print only failures and the report's path, not each stage.
        #[arg(short, long)]
        quiet: bool,
    },
    /// Upload this store's results (every output the lock records, and each stage's
    /// key record) to the --cache.
    Push,
    /// Fetch the results the lock records from the --cache into this store.
    Pull,
    /// Which stages are stale, and which part of their key changed.
    Status,
    /// The stage graph, as text or Graphviz DOT.
    Dag {
        /// Graphviz DOT instead of text (`wheelrail dag --dot | dot -Tsvg`).
        #[arg(long)]
        dot: bool,
    },
    /// A stage's key, part by part, against the lock.
    Explain {
        /// The stage (`geometry_fit`, `simulation@exp3`).
        stage: String,
    },
    /// Rehash every artifact and check keys and lineage against the lock.
    Audit {
        /// Also rerun everything into a scratch store and compare bytes.
        #[arg(long)]
        reproduce: bool,
        /// Stages rerun at once by --reproduce (default: the number of cores).
        #[arg(short, long)]
        jobs: Option<usize>,
    },
    /// Schema, units and first rows of an artifact (`stage.output`) or a data file.
    Show {
        /// `stage.output` (`geometry_fit.horizontal`), a stage for its outputs'
        /// list, or a data file's path.
        artifact: String,
        /// Rows to print.
        #[arg(short = 'n', long, default_value_t = 10)]
        rows: usize,
    },
    /// Compare artifacts with the twin's truth (DATA/truth).
    Validate {
        /// The checks as a JSON array instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Measure hashing throughput, a cold run, peak memory and an up-to-date run.
    Bench {
        /// Up-to-date runs to time.
        #[arg(long, default_value_t = 50)]
        iterations: usize,
        /// Instead: add N simulated experiments (a friction sweep) in a scratch copy of
        /// the project, run it cold, and time its up-to-date runs.
        #[arg(long, value_name = "N")]
        sweep: Option<usize>,
        /// Instead: time only the vehicle simulations (`reduced`, `full_3d`, or both
        /// without a value), on the store's artifacts of the last run (no cold run first).
        #[arg(long, conflicts_with = "sweep", value_name = "MODEL", num_args = 0..=1, default_missing_value = "both", value_parser = ["reduced", "full_3d", "both"])]
        simulation: Option<String>,
    },
    /// List the objects and key records no kept lock references, with their bytes; delete
    /// them with --delete. Kept: the working tree's lock and those of --keep revisions.
    Gc {
        /// Also keep what the lock at this git revision references. Repeatable.
        #[arg(long, value_name = "REV")]
        keep: Vec<String>,
        /// Also keep what the lock at every git tag references.
        #[arg(long)]
        keep_tags: bool,
        /// Delete what is listed (without it, nothing is deleted). With --cache, also
        /// in the S3 prefix.
        #[arg(long)]
        delete: bool,
        /// Only what was written more than this many days ago counts as garbage: a
        /// younger object may be a colleague's on another branch. Default: 30 for the
        /// --cache, which a group shares, and 0 for this working tree's own store.
        #[arg(long, value_name = "DAYS", value_parser = non_negative_days)]
        older_than: Option<f64>,
        /// Print only the totals, not each object.
        #[arg(short, long)]
        quiet: bool,
    },
    /// What changed between two locks: params, code, outputs, and the changed cells of
    /// the summary tables (Table 6.2, the validation checks, sensitivities, calibration).
    Diff {
        /// The older side: a git revision (default HEAD).
        rev_a: Option<String>,
        /// The newer side: a git revision (default: the working tree's lock).
        rev_b: Option<String>,
        /// As JSON.
        #[arg(long, conflicts_with = "md")]
        json: bool,
        /// As Markdown tables (for a pull request).
        #[arg(long)]
        md: bool,
    },
    /// Git's merge driver for pipeline.lock: merges stage by stage and writes over OURS
    /// (README, "Branches": `git config merge.wheelrail-lock.driver ...`).
    MergeLock {
        /// The common ancestor's lock (git's %O).
        base: PathBuf,
        /// Our lock, overwritten with the merge (git's %A).
        ours: PathBuf,
        /// Their lock (git's %B).
        theirs: PathBuf,
    },
    /// Write a raw campaign and its truth with the digital twin.
    Twin {
        /// Directory to write the campaign into (survey/, wheel/, runs/, truth/); run
        /// the analysis on it with `--data DIR`.
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Seed of every random draw (the bundled campaign is seed 2019); the same seed
        /// and config give the same bytes.
        #[arg(long)]
        seed: Option<u64>,
        /// A YAML file of config fields to change from the defaults (any part of
        /// `truth/campaign.yaml`, as `runs: {friction_coefficient: 0.4}`).
        #[arg(long, value_name = "FILE")]
        config: Option<PathBuf>,
    },
}

/// `--older-than`: a number of days, 0 or more.
fn non_negative_days(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(days) if days.is_finite() && days >= 0.0 => Ok(days),
        _ => Err(format!("`{text}` is not a number of days (0 or more)")),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match dispatch(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

/// A run's failures: every one but the first on stderr, the first as the error.
fn fail_on(outcome: &run::Outcome) -> Result<()> {
    if let Some(first) = outcome.failures.first() {
        for f in &outcome.failures[1..] {
            eprintln!("error: {f}");
        }
        anyhow::bail!("{first}");
    }
    Ok(())
}

/// One stage of a SLURM job: its key parts from the job file, its result beside it.
fn exec_stage(p: &pipeline::Pipeline, lock: &lock::LockFile, stage: &str, job: &std::path::Path) -> Result<()> {
    let s = p.get(stage).ok_or_else(|| anyhow::anyhow!("no stage `{stage}` in the pipeline"))?;
    let spec: slurm::JobSpec = serde_json::from_slice(&std::fs::read(job).with_context(|| job.display().to_string())?)
        .with_context(|| format!("{}: not a job spec", job.display()))?;
    anyhow::ensure!(
        spec.stage == stage,
        "{} is the job of `{}`, not `{stage}`",
        job.display(),
        spec.stage
    );
    let here = digest::this_build();
    anyhow::ensure!(
        spec.build == here,
        "this node computes other floating-point bits than the host that submitted the job \
         (this node's build {} against the host's {}: another libm, or a CPU without the \
         instructions the host's chose), \
         so its results would not be those of the key; run the stage where the pipeline runs, \
         or on nodes like that host",
        here.short(),
        spec.build.short()
    );
    let cur = state::Current {
        key: spec.key,
        inputs: spec.inputs,
    };
    let result = run::execute_job(p, s, &cur, lock)?;
    let out = slurm::result_path(job);
    store::atomic_write(&out, &serde_json::to_vec_pretty(&result)?).with_context(|| out.display().to_string())?;
    for l in &result.summary {
        println!("{l}");
    }
    Ok(())
}

/// The report pages the lock records: (stage, path of the page's view).
fn report_pages(p: &pipeline::Pipeline, lock: &lock::LockFile) -> Vec<(String, String)> {
    let store = store::Store::new(p.project.artifacts());
    p.stages
        .iter()
        .filter(|s| s.kind.name == "report")
        .filter_map(|s| lock.stages.get(&s.name).and_then(|l| l.outputs.get("page")).map(|o| (s, o)))
        .map(|(s, o)| (s.name.clone(), p.project.display(&store.view_path(&s.name, "page", o.extension()))))
        .collect()
}

/// Hands a file to the desktop's opener; without one, says so (the path is printed).
fn open_with_system(path: &str) {
    let openers: &[&str] = if cfg!(target_os = "macos") {
        &["open"]
    } else {
        &["xdg-open", "gio"]
    };
    for opener in openers {
        let mut cmd = std::process::Command::new(opener);
        if *opener == "gio" {
            cmd.arg("open");
        }
        // the opener hands the file to a browser and returns; a failure means none
        let status = cmd
            .arg(path)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .status();
        if status.is_ok_and(|s| s.success()) {
            return;
        }
    }
    eprintln!("no system opener found ({}); open {path} in a browser", openers.join(", "));
}

fn jobs_or_default(jobs: Option<usize>) -> usize {
    jobs.unwrap_or_else(threads::cores)
}

/// The cache named by --cache, if any.
fn open_cache(url: Option<&str>) -> Result<Option<cache::Cache>> {
    url.map(cache::Cache::open).transpose().map_err(anyhow::Error::from)
}

fn dispatch(cli: Cli) -> Result<ExitCode> {
    let cli_cache = cli.cache.clone();
    let loc = Locations {
        root: cli.project.clone(),
        data: cli.data.clone(),
        store: cli.store.clone(),
    };
    match cli.command {
        Command::Twin { out, seed, config } => {
            let mut cfg = match &config {
                Some(path) => twin::load_config(path)?,
                None => twin::config::TwinConfig::default(),
            };
            if let Some(seed) = seed {
                cfg.seed = seed;
            }
            let summary = twin::generate(&cfg, &out).with_context(|| format!("writing the campaign to {}", out.display()))?;
            println!("twin: seed {} -> {}", cfg.seed, out.display());
            for l in &summary.lines {
                println!("  {l}");
            }
            println!("  {} files written", summary.files.len());
            Ok(ExitCode::SUCCESS)
        }
        Command::Run {
            stages,
            jobs,
            wait,
            quiet,
            executor,
            partition,
            max_jobs,
            array,
            batch,
            retries,
            dry_run,
            force,
        } => {
            let p = pipeline::load(&loc)?;
            let force_stages: std::collections::HashSet<String> = p.expand(&force).map_err(anyhow::Error::msg)?.into_iter().collect();
            let mut targets = stages;
            if !targets.is_empty() {
                targets.extend(force_stages.iter().cloned());
            }
            let opts = run::Options {
                targets,
                jobs: jobs_or_default(jobs),
                wait,
                force: false,
                force_stages,
                cache: open_cache(cli_cache.as_deref())?,
                slurm: (executor == Executor::Slurm).then_some(slurm::Options {
                    partition,
                    max_jobs,
                    array,
                    batch: batch.max(1),
                    retries,
                }),
            };
            if dry_run {
                print!("{}", run::plan(&p, &opts)?.text());
                return Ok(ExitCode::SUCCESS);
            }
            let outcome = run::run(&p, &opts, &progress::Progress::new(quiet))?;
            if std::env::var_os("WHEELRAIL_REPORT_PEAK_RSS").is_some() {
                if let Some(mb) = bench::peak_rss_mb() {
                    eprintln!("peak_rss_mb {mb:.1}");
                }
            }
            fail_on(&outcome)?;
            // a run of some stages only may leave the report behind: say so
            let current: Vec<&String> = outcome
                .executed
                .iter()
                .chain(&outcome.fresh)
                .chain(&outcome.cached)
                .chain(&outcome.reused)
                .collect();
            for (stage, page) in report_pages(&p, &outcome.lock) {
                if current.contains(&&stage) {
                    println!("report: {page}");
                } else {
                    println!("report: {page} (not checked by this run; `wheelrail report` brings it up to date)");
                }
            }
            // freeing a thousand experiments' pipeline and lock takes milliseconds, and
            // the process ends here
            std::mem::forget(outcome);
            std::mem::forget(p);
            Ok(ExitCode::SUCCESS)
        }
        Command::Report { open, jobs, wait, quiet } => {
            let p = pipeline::load(&loc)?;
            let targets: Vec<String> = p
                .stages
                .iter()
                .filter(|s| s.kind.name == "report")
                .map(|s| s.name.clone())
                .collect();
            if targets.is_empty() {
                anyhow::bail!("pipeline.yaml has no stage of kind `report`; add one (see the README) to build the page");
            }
            let opts = run::Options {
                targets,
                jobs: jobs_or_default(jobs),
                wait,
                force: false,
                force_stages: Default::default(),
                cache: open_cache(cli_cache.as_deref())?,
                slurm: None,
            };
            let outcome = run::run(&p, &opts, &progress::Progress::new(quiet))?;
            fail_on(&outcome)?;
            for (_, page) in report_pages(&p, &outcome.lock) {
                println!("report: {page}");
                if open {
                    open_with_system(&page);
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::ExecStage { tasks, task, per_task } => {
            let p = pipeline::load(&loc)?;
            let lock = run::read_lock(&p)?;
            let list = std::fs::read_to_string(&tasks).with_context(|| tasks.display().to_string())?;
            let mut failed = 0;
            for line in list.lines().skip(task * per_task).take(per_task) {
                let Some((stage, job)) = line.split_once('\t') else {
                    anyhow::bail!("{}: `{line}` is not `stage<TAB>job file`", tasks.display());
                };
                if stage == "-" {
                    continue;
                }
                let job = PathBuf::from(job);
                // a stage that fails leaves its reason beside its job file; the others run
                if let Err(e) = exec_stage(&p, &lock, stage, &job) {
                    eprintln!("error: {stage}: {e:#}");
                    let _ = store::atomic_write(&slurm::failure_path(&job), format!("{e:#}").as_bytes());
                    failed += 1;
                }
            }
            if failed > 0 {
                anyhow::bail!("{failed} of this job's stages failed");
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Push => {
            let p = pipeline::load(&loc)?;
            let lock = run::read_lock(&p)?;
            let c = open_cache(cli_cache.as_deref())?.ok_or_else(|| anyhow::anyhow!("push needs --cache s3://bucket[/prefix]"))?;
            let store = store::Store::new(p.project.artifacts());
            let (mut objects, mut records) = (0, 0);
            for (name, l) in &lock.stages {
                let record = cache::KeyRecord {
                    stage: name.clone(),
                    kind: l.kind.clone(),
                    outputs: l.outputs.clone(),
                    summary: Vec::new(),
                    build: Some(l.build),
                };
                objects += c.publish(&l.key, &record, &store).with_context(|| format!("pushing {name}"))?;
                records += 1;
            }
            println!("pushed {objects} objects and {records} key records to {}", c.url());
            Ok(ExitCode::SUCCESS)
        }
        Command::Pull => {
            let p = pipeline::load(&loc)?;
            let lock = run::read_lock(&p)?;
            let c = open_cache(cli_cache.as_deref())?.ok_or_else(|| anyhow::anyhow!("pull needs --cache s3://bucket[/prefix]"))?;
            if lock.stages.is_empty() {
                anyhow::bail!(
                    "{} records no results: the lock names what to pull (it is committed; take the one of the machine that pushed)",
                    p.project.display(&p.project.lock_path())
                );
            }
            let store = store::Store::new(p.project.artifacts());
            let _guard = store.lock(false)?;
            let mut stats = store::StatCache::load(store.root());
            let (mut fetched, mut present, mut missing) = (0, 0, Vec::new());
            for (name, l) in &lock.stages {
                for (out, o) in &l.outputs {
                    if matches!(state::output_state(&store, &mut stats, o), state::OutputState::Intact) {
                        present += 1;
                    } else if c.fetch(o, &store)? {
                        fetched += 1;
                    } else {
                        missing.push(format!("{name}.{out}"));
                        continue;
                    }
                    store.set_view(name, out, &o.hash, o.extension(), &mut stats)?;
                }
            }
            stats.save();
            println!("pulled {fetched} objects from {} ({present} already here)", c.url());
            if !missing.is_empty() {
                anyhow::bail!("the cache lacks {} of the lock's outputs: {}", missing.len(), missing.join(", "));
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Gc {
            keep,
            keep_tags,
            delete,
            older_than,
            quiet,
        } => {
            let p = pipeline::load(&loc)?;
            let cache = open_cache(cli_cache.as_deref())?;
            let opts = gc::Options {
                keep,
                keep_tags,
                delete,
                older_than_days: older_than,
            };
            print!("{}", gc::gc(&p, &opts, cache.as_ref(), !quiet)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Diff { rev_a, rev_b, json, md } => {
            let p = pipeline::load(&loc)?;
            let cache = open_cache(cli_cache.as_deref())?;
            let a = diff::Side::Rev(rev_a.unwrap_or_else(|| "HEAD".into()));
            let b = rev_b.map_or(diff::Side::WorkingTree, diff::Side::Rev);
            let d = diff::diff(&p, a, b, cache.as_ref()).map_err(anyhow::Error::msg)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&d)?);
            } else if md {
                print!("{}", d.markdown());
            } else {
                print!("{}", d.text());
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::MergeLock { base, ours, theirs } => {
            let m = merge_lock::merge_files(&base, &ours, &theirs)?;
            for s in &m.both_changed {
                eprintln!("merge-lock: `{s}` changed on both sides: ours kept; `wheelrail run` recomputes it");
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Bench {
            iterations,
            sweep,
            simulation,
        } => {
            let p = pipeline::load(&loc)?;
            match (sweep, simulation.as_deref()) {
                (_, Some(model)) => print!("{}", bench::bench_simulations(&p.project.artifacts(), model)?),
                (Some(n), None) => print!("{}", bench::bench_sweep(&p, n.max(1), iterations.max(1))?),
                (None, None) => print!("{}", bench::bench(&p, iterations.max(1))?),
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Status => {
            let p = pipeline::load(&loc)?;
            let lock = run::read_lock(&p)?;
            let (text, fresh) = inspect::status(&p, &lock)?;
            print!("{text}");
            Ok(if fresh { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
        Command::Dag { dot } => {
            let p = pipeline::load(&loc)?;
            print!("{}", inspect::dag(&p, dot));
            Ok(ExitCode::SUCCESS)
        }
        Command::Explain { stage } => {
            let p = pipeline::load(&loc)?;
            let lock = run::read_lock(&p)?;
            print!("{}", inspect::explain(&p, &lock, &stage).map_err(anyhow::Error::msg)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Audit { reproduce, jobs } => {
            let p = pipeline::load(&loc)?;
            let lock = run::read_lock(&p)?;
            let report = audit::audit(&p, &lock);
            print!("{}", report.text);
            let mut problems = report.problems;
            if reproduce {
                let r = audit::reproduce(&loc, &lock, jobs_or_default(jobs)).map_err(anyhow::Error::msg)?;
                print!("{}", r.text);
                problems += r.problems;
            }
            Ok(if problems == 0 { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
        Command::Show { artifact, rows } => {
            let p = pipeline::load(&loc)?;
            let lock = run::read_lock(&p)?;
            print!("{}", inspect::show(&p, &lock, &artifact, rows).map_err(anyhow::Error::msg)?);
            Ok(ExitCode::SUCCESS)
        }
        Command::Validate { json } => {
            let p = pipeline::load(&loc)?;
            let lock = run::read_lock(&p)?;
            let store = store::Store::new(p.project.artifacts());
            let lookup = |kind: &str, output: &str| -> Option<stages::api::Table> {
                // `kind@id` names one instance of a fanned-out stage
                let (base, instance) = match kind.split_once('@') {
                    Some((b, i)) => (b, Some(format!("@{i}"))),
                    None => (kind, None),
                };
                let s = p
                    .stages
                    .iter()
                    .find(|s| s.kind.name == base && instance.as_ref().is_none_or(|i| s.name.ends_with(i.as_str())))?;
                let o = lock.stages.get(&s.name)?.outputs.get(output)?;
                let label = format!("{}.{output}", s.name);
                let frame = run::read_object(&store, &o.hash, &label).ok()?;
                Some(stages::api::Table { source: label, frame })
            };
            let truth = p.project.data_root.join("truth");
            let checks = stages::validation::validate(&lookup, &stages::validation::Truth::Dir(&truth))?;
            let failed = checks.iter().filter(|c| !c.pass).count();
            if json {
                println!("{}", serde_json::to_string_pretty(&checks)?);
            } else {
                println!("{:<72} {:>12} {:>12} {:<6} result", "quantity", "value", "tolerance", "unit");
                for c in &checks {
                    let bound = match c.bound {
                        stages::validation::Bound::AtMost => "<=",
                        stages::validation::Bound::AtLeast => ">=",
                    };
                    println!(
                        "{:<72} {:>12.4} {:>2}{:>10} {:<6} {}",
                        c.quantity,
                        c.value,
                        bound,
                        c.tolerance,
                        c.unit,
                        if c.pass { "pass" } else { "FAIL" }
                    );
                }
                println!("{} checks, {} failed (truth: {})", checks.len(), failed, p.project.display(&truth));
            }
            if checks.is_empty() {
                anyhow::bail!("nothing to validate: no truth in {} or no artifacts (run first)", truth.display());
            }
            Ok(if failed == 0 { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
    }
}
