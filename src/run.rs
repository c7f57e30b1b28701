//! `wheelrail run`: executes what is stale, independent stages in parallel, and
//! records each finished stage in the store and the lock at once, so a run killed at
//! any moment keeps what it finished. A failed stage never reaches the lock; its
//! dependants are skipped. A stage that reruns and gives the same bytes leaves its
//! dependants fresh (their keys hash input contents).

use std::collections::{BTreeMap, HashSet};
use std::sync::mpsc;
use std::time::{Instant, SystemTime};

use crate::cache::{Cache, CacheError, KeyRecord, Lookup};
use crate::digest::{Content, Digest};
use crate::lock::{self, LockFile, LockedOutput, LockedStage};
use crate::pipeline::{Instance, Pipeline};
use crate::progress::Progress;
use crate::run_record::RunRecord;
use crate::spec::Reference;
use crate::state::{self, Current, InputError, Produced};
use crate::store::{StatCache, Store, StoreError};
use crate::tabular::{self, TabularError};
use crate::trace::{self, Trace};
use stages::api::{InputProvenance, Inputs, Producer, Provenance, StageError, Table, Unavailable};

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Input(#[from] InputError),
    #[error("stage `{stage}` failed: {error}")]
    Read { stage: String, error: TabularError },
    #[error("stage `{stage}` failed: {error}")]
    Stage { stage: String, error: Box<StageError> },
    #[error("stage `{stage}`: could not encode output `{output}`: {message}")]
    Encode { stage: String, output: String, message: String },
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Lock(#[from] lock::LockError),
    #[error("{0}")]
    Usage(String),
    /// A stage's params that no longer take their canonical form (see `Instance::params`).
    #[error("{0}")]
    Params(String),
    #[error(transparent)]
    Slurm(#[from] crate::slurm::SlurmError),
    /// A bug: the stage's code panicked. The run goes on without it.
    #[error("stage `{stage}` panicked (a bug in wheelrail; please report it): {message}")]
    Panicked { stage: String, message: String },
}

pub struct Options {
    pub targets: Vec<String>,
    pub jobs: usize,
    pub wait: bool,
    /// Rerun every stage even when fresh (used by `audit --reproduce`); the caches are
    /// then not consulted either.
    pub force: bool,
    /// Stages to rerun even when fresh, without consulting the caches (`--force`); what
    /// depends on them reruns only if their bytes change.
    pub force_stages: HashSet<String>,
    /// The shared result cache: a stale stage's key is looked up there first, and what
    /// runs here is uploaded.
    pub cache: Option<Cache>,
    /// Run each stage as a SLURM job instead of on local threads.
    pub slurm: Option<crate::slurm::Options>,
}

pub struct Outcome {
    pub executed: Vec<String>,
    pub fresh: Vec<String>,
    /// Taken from the shared cache.
    pub cached: Vec<String>,
    /// Taken from this store's key records (the local run-cache).
    pub reused: Vec<String>,
    /// Run on what their failed upstream left (`Stage::PARTIAL`): their outputs are in
    /// the store and its views, and they are not in the lock.
    pub partial: Vec<String>,
    /// The lock as the run left it.
    pub lock: LockFile,
    pub failures: Vec<RunError>,
}

struct Executed {
    outputs: BTreeMap<String, LockedOutput>,
    summary: Vec<String>,
    wall_time_s: f64,
    /// Where it ran, when it is not this host (`slurm:<job id>`).
    place: Option<String>,
    peak_rss_mb: Option<f64>,
}

pub fn run(p: &Pipeline, opts: &Options, progress: &Progress) -> Result<Outcome, RunError> {
    let store = Store::new(p.project.artifacts());
    let _guard = store.lock(opts.wait)?;
    // temp files exist only where a run was killed: a clean end removes the marker
    let dirty = store.root().join(".run-in-progress");
    if dirty.exists() {
        store.clean_tmp(&p.project.store_root);
    }
    let _ = std::fs::write(&dirty, b"");
    // a cold run into a new store: the memo could not be saved when the pipeline loaded.
    // After the marker, so that a kill in its write leaves a temp file the next run removes
    p.params_memo.save();
    let mut stats = StatCache::load(store.root());
    let mut lock_file = lock::read_with_stats(&p.project.lock_path(), &mut stats)?;
    let mut record = RunRecord::load(RunRecord::path_in(store.root()));
    let trace = Trace::open(store.root());
    // sets, not lists: a thousand experiments make every lookup here quadratic
    let wanted = wanted(p, &opts.targets)?;
    let order: Vec<&Instance> = p.stages.iter().filter(|s| wanted.contains(&s.name)).collect();
    // every locked output's object and view, asked of the file system ahead, on several
    // threads: the stages are then walked one by one without waiting on it
    let (objects, views): (Vec<std::path::PathBuf>, Vec<std::path::PathBuf>) = order
        .iter()
        .filter_map(|s| lock_file.stages.get(&s.name).map(|l| (s, l)))
        .flat_map(|(s, l)| {
            l.outputs.iter().map(|(name, o)| {
                (
                    store.object_path_with(&o.hash, o.extension()),
                    store.view_path(&s.name, name, o.extension()),
                )
            })
        })
        .unzip();
    stats.stat_ahead(objects, views);
    // hash every data file first: a missing input fails the run before anything runs
    for s in &order {
        state::current(p, s, &Produced::new(), &lock_file, &mut stats)?;
    }

    let mut produced = Produced::new();
    let mut outcome = Outcome {
        executed: Vec::new(),
        fresh: Vec::new(),
        cached: Vec::new(),
        reused: Vec::new(),
        partial: Vec::new(),
        lock: LockFile::default(),
        failures: Vec::new(),
    };
    // a queue: the stage dispatched is nearly always the first, and a thousand
    // experiments make a list's removal from its front quadratic
    let mut pending: std::collections::VecDeque<&Instance> = order.iter().copied().collect();
    // stages with no outputs this run (failed, or skipped for an upstream failure), and
    // why; and those that ran partial, whose outputs exist but are not in the lock
    let mut failed: HashSet<String> = HashSet::new();
    let mut failure_of: BTreeMap<String, String> = BTreeMap::new();
    let mut partial: HashSet<String> = HashSet::new();
    // what each partial stage dispatched goes without
    let mut partial_without: BTreeMap<String, Vec<Unavailable>> = BTreeMap::new();
    let mut running = 0usize;
    progress.begin(order.len());
    let jobs = opts.jobs.max(1);
    // the cache, while it answers: the first failure to reach it turns it off for the run
    let mut cache: Option<&Cache> = if opts.force { None } else { opts.cache.as_ref() };
    let mut slurm = match &opts.slurm {
        Some(o) => Some(crate::slurm::Slurm::new(o.clone(), &p.project)?),
        None => None,
    };

    let mut writer = LockWriter::new(p.project.lock_path());
    // partial stages run in this thread under the SLURM executor: their results
    let mut local_done: Vec<(Instance, Current, Result<Executed, RunError>)> = Vec::new();
    // when each dispatched stage started, for its trace line
    let mut started: BTreeMap<String, SystemTime> = BTreeMap::new();
    let ran = std::thread::scope(|scope| -> Result<(), RunError> {
        let (job_tx, job_rx) = mpsc::channel::<(Instance, Current, Option<Provenance>, Vec<Unavailable>)>();
        let job_rx = std::sync::Arc::new(std::sync::Mutex::new(job_rx));
        let (done_tx, done_rx) = mpsc::channel::<(Instance, Current, Result<Executed, RunError>)>();
        for _ in 0..jobs {
            let rx = job_rx.clone();
            let tx = done_tx.clone();
            let store = &store;
            scope.spawn(move || loop {
                let job = rx.lock().map(|r| r.recv());
                let Ok(Ok((inst, cur, provenance, unavailable))) = job else { break };
                let result = execute(p, &inst, &cur, provenance, unavailable, store);
                if tx.send((inst, cur, result)).is_err() {
                    break;
                }
            });
        }
        drop(done_tx);
        loop {
            // dispatch everything whose upstream is known
            let mut k = 0;
            while k < pending.len() {
                if slurm.as_ref().is_some_and(|sl| !sl.has_room()) {
                    break;
                }
                let s = pending[k];
                let lacking: Vec<&String> = s.upstream.iter().filter(|u| failed.contains(*u) || partial.contains(*u)).collect();
                if !lacking.is_empty() && !s.kind.partial {
                    failed.insert(s.name.clone());
                    // name the failure at the root, not the skipped stage between
                    let why = match failure_of.get(lacking[0].as_str()) {
                        Some(upstream) if upstream.starts_with("not run: ") => upstream.clone(),
                        Some(_) => format!("not run: it needs `{}`, which failed", lacking[0]),
                        None => format!("not run: it needs `{}`, which ran without some of its inputs", lacking[0]),
                    };
                    failure_of.insert(s.name.clone(), why);
                    progress.skipped(&s.name);
                    trace_now(&trace, &s.name, None, trace::Status::Skipped);
                    pending.remove(k);
                    continue;
                }
                // a partial-capable stage waits until every upstream has succeeded or failed
                if !s
                    .upstream
                    .iter()
                    .all(|u| produced.contains_key(u) || failed.contains(u) || !wanted.contains(u))
                {
                    k += 1;
                    continue;
                }
                if !lacking.is_empty() {
                    pending.remove(k);
                    let (view, unavailable) = without_failed(s, &failed, &failure_of);
                    let Some(cur) = state::current_partial(p, &view, &produced, &lock_file, &mut stats)? else {
                        return Err(RunError::Usage(format!("stage `{}` needs an upstream that has never run", s.name)));
                    };
                    let names: Vec<String> = unavailable
                        .iter()
                        .map(|u| u.stage.clone())
                        .collect::<std::collections::BTreeSet<_>>()
                        .into_iter()
                        .collect();
                    trace.log(
                        &s.name,
                        &[format!(
                            "{} (partial, without {})",
                            trace.header(&s.name, &cur.key),
                            names.join(", ")
                        )],
                    );
                    partial_without.insert(s.name.clone(), unavailable.clone());
                    started.insert(s.name.clone(), SystemTime::now());
                    running += 1;
                    let provenance = s.kind.provenance.then(|| provenance_of(&view, &cur, &lock_file));
                    if slurm.is_some() {
                        // an aggregator: run here, at once, rather than as a job whose
                        // node would read its inputs from a lock that lacks them
                        let result = execute(p, &view, &cur, provenance, unavailable, &store);
                        local_done.push((view, cur, result));
                    } else {
                        job_tx.send((view, cur, provenance, unavailable)).expect("workers alive");
                    }
                    continue;
                }
                // an unwanted upstream takes its outputs from the lock
                for u in s.upstream.iter().filter(|u| !wanted.contains(*u)) {
                    if let Some(l) = lock_file.stages.get(u) {
                        produced.insert(u.clone(), state::hashes_of(&l.outputs));
                    }
                }
                let Some(cur) = state::current(p, s, &produced, &lock_file, &mut stats)? else {
                    return Err(RunError::Usage(format!("stage `{}` needs an upstream that has never run", s.name)));
                };
                let reasons = state::reasons(s, Some(&cur), lock_file.stages.get(&s.name), &store, &mut stats);
                pending.remove(k);
                let forced = opts.force || opts.force_stages.contains(&s.name);
                if reasons.is_empty() && !forced {
                    let l = &lock_file.stages[&s.name];
                    publish(&store, &mut stats, &s.name, &l.outputs)?;
                    produced.insert(s.name.clone(), state::hashes_of(&l.outputs));
                    outcome.fresh.push(s.name.clone());
                    progress.fresh(&s.name);
                    trace_now(&trace, &s.name, Some(&l.key), trace::Status::Fresh);
                    continue;
                }
                // an earlier result under this very key, in this store: taken as it is
                if let Some(record) = (!forced).then(|| run_cache_hit(&store, &mut stats, s, &cur.key)).flatten() {
                    publish(&store, &mut stats, &s.name, &record.outputs)?;
                    produced.insert(s.name.clone(), state::hashes_of(&record.outputs));
                    progress.reused(&s.name, &cur.key, &record.summary);
                    trace_now(&trace, &s.name, Some(&cur.key), trace::Status::RunCache);
                    lock_file.stages.insert(s.name.clone(), locked(s, cur, record.outputs)?);
                    writer.changed(&lock_file)?;
                    outcome.reused.push(s.name.clone());
                    continue;
                }
                if let Some(c) = cache.filter(|_| !forced) {
                    match c.lookup(&cur.key, &store) {
                        Ok(Lookup::Hit(record)) if record_serves(s, &record) => {
                            publish(&store, &mut stats, &s.name, &record.outputs)?;
                            produced.insert(s.name.clone(), state::hashes_of(&record.outputs));
                            progress.cached(&s.name, c.url(), &record.summary);
                            trace_now(&trace, &s.name, Some(&cur.key), trace::Status::Cache);
                            // the local run-cache knows it from now on
                            let _ = store.put_key_record(&cur.key, &record);
                            lock_file.stages.insert(s.name.clone(), locked(s, cur, record.outputs)?);
                            writer.changed(&lock_file)?;
                            outcome.cached.push(s.name.clone());
                            continue;
                        }
                        Ok(_) => {}
                        Err(e @ CacheError::Corrupt { .. }) => {
                            progress.warn(&format!("{e}; {} runs here and its outputs are uploaded again", s.name));
                        }
                        Err(e) => {
                            progress.warn(&format!("{e}; running without the cache"));
                            cache = None;
                        }
                    }
                }
                progress.start(&s.name, &cur.key, &reasons);
                let why = if forced && reasons.is_empty() {
                    vec!["forced".to_owned()]
                } else {
                    state::reason_phrases(&reasons)
                };
                trace.log(&s.name, &[format!("{} ({})", trace.header(&s.name, &cur.key), why.join("; "))]);
                started.insert(s.name.clone(), SystemTime::now());
                running += 1;
                match slurm.as_mut() {
                    // the job works out its provenance from the lock, which must then
                    // hold every upstream on disk
                    Some(sl) => {
                        if s.kind.provenance {
                            writer.flush(&lock_file)?;
                        }
                        sl.submit((*s).clone(), cur)?
                    }
                    None => {
                        let provenance = s.kind.provenance.then(|| provenance_of(s, &cur, &lock_file));
                        job_tx.send(((*s).clone(), cur, provenance, Vec::new())).expect("workers alive");
                    }
                }
            }
            // what the dispatch handed the SLURM executor goes out as arrays or batches
            if let Some(sl) = slurm.as_mut() {
                sl.flush()?;
            }
            if running == 0 {
                break;
            }
            // wait for a stage to end, or until the lock is due to be written
            let ended = match slurm.as_mut() {
                _ if !local_done.is_empty() => Some(local_done.remove(0)),
                None => match done_rx.recv_timeout(writer.due_in()) {
                    Ok(ended) => Some(ended),
                    Err(mpsc::RecvTimeoutError::Timeout) => None,
                    Err(mpsc::RecvTimeoutError::Disconnected) => panic!("the workers ended with stages running"),
                },
                Some(sl) => {
                    let ended = sl.wait_one(&store, Instant::now() + writer.due_in())?;
                    for note in sl.take_notes() {
                        progress.warn(&note);
                    }
                    ended.map(|(inst, cur, r)| {
                        let r = r
                            .map(|j| Executed {
                                outputs: j.outputs,
                                summary: j.summary,
                                wall_time_s: j.wall_time_s,
                                place: Some(format!("slurm:{}", j.job_id)),
                                peak_rss_mb: j.peak_rss_mb,
                            })
                            .map_err(RunError::from);
                        (inst, cur, r)
                    })
                }
            };
            let Some((inst, cur, result)) = ended else {
                writer.flush(&lock_file)?;
                continue;
            };
            running -= 1;
            let start = started.remove(&inst.name).unwrap_or_else(SystemTime::now);
            match result {
                Ok(done) if partial_without.contains_key(&inst.name) => {
                    for o in done.outputs.values() {
                        stats.record_written(&store.object_path_with(&o.hash, o.extension()), o.hash);
                    }
                    publish(&store, &mut stats, &inst.name, &done.outputs)?;
                    produced.insert(inst.name.clone(), state::hashes_of(&done.outputs));
                    let without: Vec<String> = partial_without[&inst.name]
                        .iter()
                        .map(|u| u.stage.clone())
                        .collect::<std::collections::BTreeSet<_>>()
                        .into_iter()
                        .collect();
                    progress.partial(&inst.name, done.wall_time_s, &without, &done.summary);
                    trace.line(&trace::Line {
                        stage: &inst.name,
                        key: Some(&cur.key),
                        status: trace::Status::Partial,
                        place: done.place.as_deref(),
                        start,
                        end: SystemTime::now(),
                        peak_rss_mb: done.peak_rss_mb,
                    });
                    // the lock keeps only what the pipeline declares: an entry of an
                    // earlier complete run would no longer describe the view
                    if lock_file.stages.remove(&inst.name).is_some() {
                        writer.changed(&lock_file)?;
                    }
                    partial.insert(inst.name.clone());
                    outcome.partial.push(inst.name.clone());
                }
                Ok(done) => {
                    for o in done.outputs.values() {
                        stats.record_written(&store.object_path_with(&o.hash, o.extension()), o.hash);
                    }
                    publish(&store, &mut stats, &inst.name, &done.outputs)?;
                    produced.insert(inst.name.clone(), state::hashes_of(&done.outputs));
                    progress.finish(&inst.name, done.wall_time_s, &done.outputs, &done.summary);
                    trace.line(&trace::Line {
                        stage: &inst.name,
                        key: Some(&cur.key),
                        status: trace::Status::Ran,
                        place: done.place.as_deref(),
                        start,
                        end: SystemTime::now(),
                        peak_rss_mb: done.peak_rss_mb,
                    });
                    let mut log = vec![trace.header(&inst.name, &cur.key)];
                    log.extend(done.summary.iter().cloned());
                    log.push(format!("done in {:.2} s", done.wall_time_s));
                    trace.log(&inst.name, &log);
                    let key_record = KeyRecord {
                        stage: inst.name.clone(),
                        kind: inst.kind.name.to_owned(),
                        outputs: done.outputs.clone(),
                        summary: done.summary.clone(),
                        build: Some(crate::digest::this_build()),
                    };
                    if let Err(e) = store.put_key_record(&cur.key, &key_record) {
                        progress.warn(&format!("{e}; the run-cache will not know this result"));
                    }
                    if let Some(c) = cache {
                        if let Err(e) = c.publish(&cur.key, &key_record, &store) {
                            progress.warn(&format!("{e}; not uploaded, and running without the cache"));
                            cache = None;
                        }
                    }
                    record.finished(&inst.name, cur.key, done.wall_time_s);
                    lock_file.stages.insert(inst.name.clone(), locked(&inst, cur, done.outputs)?);
                    writer.changed(&lock_file)?;
                    outcome.executed.push(inst.name.clone());
                }
                Err(e) => {
                    progress.failed(&inst.name, &e);
                    trace.line(&trace::Line {
                        stage: &inst.name,
                        key: Some(&cur.key),
                        status: trace::Status::Failed,
                        place: None,
                        start,
                        end: SystemTime::now(),
                        peak_rss_mb: crate::bench::peak_rss_mb(),
                    });
                    trace.log(&inst.name, &[trace.header(&inst.name, &cur.key), format!("FAILED: {e}")]);
                    failed.insert(inst.name.clone());
                    failure_of.insert(inst.name.clone(), e.to_string());
                    outcome.failures.push(e);
                }
            }
        }
        drop(job_tx);
        Ok(())
    });
    if ran.is_ok() {
        // stages no longer in the pipeline leave the lock
        let names: HashSet<&str> = p.stages.iter().map(|s| s.name.as_str()).collect();
        let before = lock_file.stages.len();
        lock_file.stages.retain(|n, _| names.contains(n.as_str()));
        writer.dirty |= lock_file.stages.len() != before;
    }
    // what finished is recorded, whatever stopped the run
    writer.flush(&lock_file)?;
    ran?;
    stats.save();
    let _ = std::fs::remove_file(&dirty);
    progress.end(&outcome);
    outcome.lock = lock_file;
    Ok(outcome)
}

/// What a run would do, per stage kind (`run -n`): how many stages would run, come
/// from the local run-cache or the shared cache, or are fresh. Reads only: nothing is
/// written, no lock is taken. A stage downstream of one that would run counts as
/// running (its inputs are not known yet; it may turn out fresh if they keep their
/// bytes).
pub struct Plan {
    /// kind -> [run, run-cache, cache, fresh]
    pub kinds: BTreeMap<String, [usize; 4]>,
    /// Of those that would run, how many only because an upstream stage runs.
    pub downstream: usize,
}

impl Plan {
    pub fn text(&self) -> String {
        let mut out = format!("{:<28} {:>6} {:>10} {:>6} {:>6}\n", "kind", "run", "run-cache", "cache", "fresh");
        let mut total = [0usize; 4];
        for (kind, n) in &self.kinds {
            out.push_str(&format!("{kind:<28} {:>6} {:>10} {:>6} {:>6}\n", n[0], n[1], n[2], n[3]));
            for (t, v) in total.iter_mut().zip(n) {
                *t += v;
            }
        }
        out.push_str(&format!(
            "dry run: {} would run, {} from the run-cache, {} from the cache, {} fresh; nothing written\n",
            total[0], total[1], total[2], total[3]
        ));
        if self.downstream > 0 {
            out.push_str(&format!(
                "({} of those that run wait on an upstream stage that runs: they may turn out fresh if it gives the same bytes)\n",
                self.downstream
            ));
        }
        out
    }
}

pub fn plan(p: &Pipeline, opts: &Options) -> Result<Plan, RunError> {
    let store = Store::new(p.project.artifacts());
    let mut stats = StatCache::load(store.root());
    let lock_file = lock::read(&p.project.lock_path())?;
    let wanted = wanted(p, &opts.targets)?;
    let mut produced = Produced::new();
    let mut running: HashSet<String> = HashSet::new();
    let mut plan = Plan {
        kinds: BTreeMap::new(),
        downstream: 0,
    };
    for s in p.stages.iter().filter(|s| wanted.contains(&s.name)) {
        for u in s.upstream.iter().filter(|u| !wanted.contains(*u)) {
            if let Some(l) = lock_file.stages.get(u) {
                produced.insert(u.clone(), state::hashes_of(&l.outputs));
            }
        }
        let counts = plan.kinds.entry(s.kind.name.to_owned()).or_default();
        let cur = if s.upstream.iter().any(|u| running.contains(u)) {
            None
        } else {
            state::current(p, s, &produced, &lock_file, &mut stats)?
        };
        let Some(cur) = cur else {
            counts[0] += 1;
            plan.downstream += 1;
            running.insert(s.name.clone());
            continue;
        };
        let forced = opts.force || opts.force_stages.contains(&s.name);
        let reasons = state::reasons(s, Some(&cur), lock_file.stages.get(&s.name), &store, &mut stats);
        if reasons.is_empty() && !forced {
            counts[3] += 1;
            produced.insert(s.name.clone(), state::hashes_of(&lock_file.stages[&s.name].outputs));
            continue;
        }
        if !forced {
            if let Some(r) = run_cache_hit(&store, &mut stats, s, &cur.key) {
                counts[1] += 1;
                produced.insert(s.name.clone(), state::hashes_of(&r.outputs));
                continue;
            }
            if let Some(r) = opts.cache.as_ref().and_then(|c| c.peek(&cur.key).ok().flatten()) {
                if record_serves(s, &r) {
                    counts[2] += 1;
                    produced.insert(s.name.clone(), state::hashes_of(&r.outputs));
                    continue;
                }
            }
        }
        counts[0] += 1;
        running.insert(s.name.clone());
    }
    Ok(plan)
}

/// The stages a run brings up to date: all, or the targets and what they need.
fn wanted(p: &Pipeline, targets: &[String]) -> Result<HashSet<String>, RunError> {
    if targets.is_empty() {
        Ok(p.stages.iter().map(|s| s.name.clone()).collect())
    } else {
        Ok(p.closure(targets).map_err(RunError::Usage)?.into_iter().collect())
    }
}

/// Writes the lock as stages finish, at most once per `LOCK_WRITE_INTERVAL` and at the
/// end of the run. With a thousand experiments the lock is megabytes of YAML (about
/// 120 ms to write at 1000 stages), and writing it after every stage made a cold run's
/// cost grow with the square of its stages. A run killed
/// in between loses at most that interval's finished stages from the lock (they run
/// again), never the lock itself: each write is whole or not at all.
struct LockWriter {
    path: std::path::PathBuf,
    written: Option<Instant>,
    dirty: bool,
}

const LOCK_WRITE_INTERVAL: std::time::Duration = std::time::Duration::from_secs(1);

impl LockWriter {
    fn new(path: std::path::PathBuf) -> LockWriter {
        LockWriter {
            path,
            written: None,
            dirty: false,
        }
    }

    /// The lock changed: written now if the last write is old enough.
    fn changed(&mut self, lock: &LockFile) -> Result<(), lock::LockError> {
        self.dirty = true;
        if self.due_in().is_zero() {
            self.flush(lock)?;
        }
        Ok(())
    }

    /// How long a change may wait to be written (a long time when nothing waits).
    fn due_in(&self) -> std::time::Duration {
        match (self.dirty, self.written) {
            (false, _) => std::time::Duration::from_secs(3600),
            (true, None) => std::time::Duration::ZERO,
            (true, Some(t)) => LOCK_WRITE_INTERVAL.saturating_sub(t.elapsed()),
        }
    }

    fn flush(&mut self, lock: &LockFile) -> Result<(), lock::LockError> {
        if self.dirty {
            lock::write(&self.path, lock)?;
            self.dirty = false;
            self.written = Some(Instant::now());
        }
        Ok(())
    }
}

/// One stage run in this process for a SLURM job (`exec-stage`): its key parts come
/// from the coordinator, its provenance from the lock.
pub fn execute_job(p: &Pipeline, s: &Instance, cur: &Current, lock: &LockFile) -> Result<crate::slurm::JobResult, RunError> {
    let store = Store::new(p.project.artifacts());
    let provenance = s.kind.provenance.then(|| provenance_of(s, cur, lock));
    let done = execute(p, s, cur, provenance, Vec::new(), &store)?;
    Ok(crate::slurm::JobResult {
        key: cur.key,
        outputs: done.outputs,
        summary: done.summary,
        wall_time_s: done.wall_time_s,
        // an array task by its array and index, as squeue names it
        job_id: match (std::env::var("SLURM_ARRAY_JOB_ID"), std::env::var("SLURM_ARRAY_TASK_ID")) {
            (Ok(array), Ok(task)) => format!("{array}_{task}"),
            _ => std::env::var("SLURM_JOB_ID").unwrap_or_default(),
        },
        peak_rss_mb: crate::bench::peak_rss_mb(),
    })
}

/// The record a provenance-showing stage is handed: its key, and per input the hash
/// and the producing stage's key and code, all from the lock (which holds every
/// upstream by the time a stage is dispatched).
fn provenance_of(s: &Instance, cur: &Current, lock: &LockFile) -> Provenance {
    let inputs = cur
        .inputs
        .iter()
        .map(|i| {
            let stage = i.source.split_once('.').map(|(s, _)| s).filter(|_| !i.source.starts_with("data/"));
            InputProvenance {
                slot: i.slot.clone(),
                source: i.source.clone(),
                hash: i.hash.to_string(),
                producer: stage.and_then(|st| lock.stages.get(st).map(|l| (st, l))).map(|(st, l)| Producer {
                    stage: st.to_owned(),
                    key: l.key.to_string(),
                    code: l.code.to_string(),
                }),
            }
        })
        .collect();
    Provenance {
        key: cur.key.to_string(),
        code: s.code.to_string(),
        engine: format!("wheelrail {}", env!("CARGO_PKG_VERSION")),
        inputs,
    }
}

/// A partial-capable stage as it runs without its failed upstream: the instance with
/// only the bindings that were made, and what it goes without.
fn without_failed(s: &Instance, failed: &HashSet<String>, failure_of: &BTreeMap<String, String>) -> (Instance, Vec<Unavailable>) {
    let mut view = s.clone();
    let mut unavailable = Vec::new();
    view.inputs.retain(|b| match &b.reference {
        Reference::Output { stage, .. } if failed.contains(stage) => {
            unavailable.push(Unavailable {
                slot: b.slot.clone(),
                source: b.reference.to_string(),
                stage: stage.clone(),
                reason: failure_of.get(stage).cloned().unwrap_or_else(|| "failed".into()),
            });
            false
        }
        _ => true,
    });
    view.upstream.retain(|u| !failed.contains(u));
    (view, unavailable)
}

/// Runs one stage; a panic in it (a bug) is its failure, not the end of the run: an
/// executor thread that died would leave the run waiting for it.
fn execute(
    p: &Pipeline,
    s: &Instance,
    cur: &Current,
    provenance: Option<Provenance>,
    unavailable: Vec<Unavailable>,
    store: &Store,
) -> Result<Executed, RunError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        execute_caught(p, s, cur, provenance, unavailable, store)
    }))
    .unwrap_or_else(|payload| {
        let message = payload
            .downcast_ref::<&str>()
            .map(|m| m.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "no message".into());
        Err(RunError::Panicked {
            stage: s.name.clone(),
            message,
        })
    })
}

fn execute_caught(
    p: &Pipeline,
    s: &Instance,
    cur: &Current,
    provenance: Option<Provenance>,
    unavailable: Vec<Unavailable>,
    store: &Store,
) -> Result<Executed, RunError> {
    let started = Instant::now();
    let mut inputs = Inputs {
        provenance,
        unavailable,
        ..Inputs::default()
    };
    for (b, locked) in s.inputs.iter().zip(&cur.inputs) {
        let label = b.reference.to_string();
        let frame = match &b.reference {
            Reference::File(rel) => tabular::read(&p.data_path(rel), &label),
            Reference::Output { .. } => read_object(store, &locked.hash, &label),
        }
        .map_err(|error| RunError::Read {
            stage: s.name.clone(),
            error,
        })?;
        inputs.slots.entry(b.slot.clone()).or_default().push(Table { source: label, frame });
    }
    let out = (s.kind.run)(s.params().map_err(RunError::Params)?, &inputs).map_err(|error| RunError::Stage {
        stage: s.name.clone(),
        error: Box::new(error),
    })?;
    let mut outputs = BTreeMap::new();
    for decl in s.kind.outputs {
        let frame = &out.tables[decl.name];
        let encode_err = |message: String| RunError::Encode {
            stage: s.name.clone(),
            output: decl.name.to_owned(),
            message,
        };
        let bytes = stages::table::parquet_bytes_with_metadata(
            frame,
            &decl.key_value_metadata(frame.get_column_names().into_iter().map(|n| n.as_str())),
        )
        .map_err(|e| encode_err(e.to_string()))?;
        let hash = store.put(&bytes, "parquet")?;
        outputs.insert(
            decl.name.to_owned(),
            LockedOutput {
                hash,
                rows: Some(frame.height() as u64),
                bytes: bytes.len() as u64,
                media_type: None,
            },
        );
    }
    for (name, bytes) in &out.files {
        // the kind checked that every file is declared (stages::api::run_erased)
        let media = s.kind.file_decl(name).map(|d| d.media).ok_or_else(|| RunError::Encode {
            stage: s.name.clone(),
            output: name.clone(),
            message: "not a declared file output".into(),
        })?;
        let hash = store.put(bytes, media.extension())?;
        outputs.insert(
            name.clone(),
            LockedOutput {
                hash,
                rows: None,
                bytes: bytes.len() as u64,
                media_type: Some(media.media_type().to_owned()),
            },
        );
    }
    Ok(Executed {
        outputs,
        summary: out.summary,
        wall_time_s: started.elapsed().as_secs_f64(),
        place: None,
        // the process's peak so far: stages share it when they run in parallel
        peak_rss_mb: crate::bench::peak_rss_mb(),
    })
}

/// The lock entry of a stage that ran (here, as a SLURM job, or in another store that
/// shared it through the cache) under these key parts.
fn locked(s: &Instance, cur: Current, outputs: BTreeMap<String, LockedOutput>) -> Result<LockedStage, RunError> {
    Ok(LockedStage {
        kind: s.kind.name.to_owned(),
        key: cur.key,
        code: s.code,
        build: crate::digest::this_build(),
        params: s.params_digest,
        params_value: s.params().map_err(RunError::Params)?.clone().into(),
        inputs: cur.inputs,
        outputs,
        legacy_wall_time_s: None,
    })
}

/// A trace line for a stage that took no time (fresh, skipped, taken from a cache).
fn trace_now(trace: &Trace, stage: &str, key: Option<&Digest<crate::digest::StageKey>>, status: trace::Status) {
    let now = SystemTime::now();
    trace.line(&trace::Line {
        stage,
        key,
        status,
        place: None,
        start: now,
        end: now,
        peak_rss_mb: None,
    });
}

/// This store's record of `key`, when it is of the stage's kind, names every output
/// the stage declares, and every object it names is intact.
fn run_cache_hit(store: &Store, stats: &mut StatCache, s: &Instance, key: &Digest<crate::digest::StageKey>) -> Option<KeyRecord> {
    let record = store.key_record(key)?;
    let usable = record_serves(s, &record)
        && record
            .outputs
            .values()
            .all(|o| matches!(state::output_state(store, stats, o), state::OutputState::Intact));
    usable.then_some(record)
}

/// Whether a key record (local or from the S3 cache) can stand for a run of `s`: made
/// by this build, for this kind, with every output the stage declares.
fn record_serves(s: &Instance, record: &KeyRecord) -> bool {
    record.build == Some(crate::digest::this_build()) && record.kind == s.kind.name && covers_declared(s, &record.outputs)
}

/// Whether a cached record has every output the stage declares by name.
fn covers_declared(s: &Instance, outputs: &BTreeMap<String, LockedOutput>) -> bool {
    let files = s.kind.files.iter().filter(|f| !f.is_family()).map(|f| f.name);
    s.kind.outputs.iter().map(|o| o.name).chain(files).all(|n| outputs.contains_key(n))
}

/// Points a stage's views at its outputs, and drops views of outputs it no longer has.
fn publish(store: &Store, stats: &mut StatCache, stage: &str, outputs: &BTreeMap<String, LockedOutput>) -> Result<(), StoreError> {
    for (name, o) in outputs {
        store.set_view(stage, name, &o.hash, o.extension(), stats)?;
    }
    // only file families come and go (a figure per experiment); tables are declared
    if outputs.values().any(|o| o.rows.is_none()) {
        let keep: Vec<String> = outputs.iter().map(|(name, o)| format!("{name}.{}", o.extension())).collect();
        store.prune_views(stage, &keep)?;
    }
    Ok(())
}

pub fn read_object(store: &Store, hash: &Digest<Content>, label: &str) -> Result<polars_core::prelude::DataFrame, TabularError> {
    let path = store.object_path(hash);
    let bytes = std::fs::read(&path).map_err(|e| TabularError::Read {
        file: format!("{label} ({})", path.display()),
        message: e.to_string(),
    })?;
    stages::table::read_parquet(bytes).map_err(|e| TabularError::Parquet {
        file: label.to_owned(),
        message: e.to_string(),
    })
}

/// Convenience for commands that need the lock without running.
pub fn read_lock(p: &Pipeline) -> Result<LockFile, lock::LockError> {
    lock::read(&p.project.lock_path())
}
