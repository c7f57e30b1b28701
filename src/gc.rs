//! `wheelrail gc`: finds the objects and key records that no kept lock references, and
//! deletes them only when asked. The kept set is the lock in the working tree plus the
//! locks at the named git revisions (`--keep REV`, `--keep-tags`); the same set applies
//! to the S3 cache's prefix with `--cache`. What was written less than `--older-than`
//! days ago is kept too: 30 days by default in the cache, which a group shares and
//! where another branch's results are not in any lock here (the unsafe default DVC's
//! users reported, its issue 2325), none by default in this working tree's own store.
//! Refused while a run holds the store, so a run never loses an object it is about to
//! record.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::Path;

use crate::cache::Cache;
use crate::lock::LockFile;
use crate::pipeline::Pipeline;
use crate::store::{StatCache, Store, StoreError};

pub struct Options {
    pub keep: Vec<String>,
    pub keep_tags: bool,
    pub delete: bool,
    /// Only what is older counts as garbage; None: each place's default.
    pub older_than_days: Option<f64>,
}

/// The cache's default age: a month, so that what a colleague's branch ran recently
/// survives a gc run from another branch.
pub const CACHE_OLDER_THAN_DAYS: f64 = 30.0;

/// A file of the store or an object of the cache: its name, its bytes and when it was
/// last written.
pub struct Entry {
    pub name: String,
    pub bytes: u64,
    pub written: std::time::SystemTime,
}

/// What is kept: object file names (`<hex>.<ext>`) and stage keys (hex).
#[derive(Default)]
struct Kept {
    objects: BTreeSet<String>,
    keys: BTreeSet<String>,
    locks: Vec<String>,
}

impl Kept {
    fn add(&mut self, label: String, lock: &LockFile) {
        for l in lock.stages.values() {
            self.keys.insert(l.key.hex());
            for o in l.outputs.values() {
                self.objects.insert(format!("{}.{}", o.hash.hex(), o.extension()));
            }
        }
        self.locks.push(label);
    }
}

/// What nothing kept references, by name, with bytes: old enough to go, and too young.
#[derive(Default)]
pub struct Garbage {
    pub objects: BTreeMap<String, u64>,
    pub records: BTreeMap<String, u64>,
    /// Unreferenced, but written within the age limit: kept.
    pub young: BTreeMap<String, u64>,
}

impl Garbage {
    fn bytes(&self) -> u64 {
        self.objects.values().chain(self.records.values()).sum()
    }
}

fn kept(p: &Pipeline, opts: &Options) -> Result<Kept, String> {
    let lock_path = p.project.lock_path();
    let mut kept = Kept::default();
    let working = crate::lock::read(&lock_path).map_err(|e| e.to_string())?;
    kept.add(p.project.display(&lock_path), &working);
    let mut revs = opts.keep.clone();
    if opts.keep_tags {
        revs.extend(crate::revision::tags(&lock_path)?);
    }
    for rev in revs {
        let lock = crate::revision::lock_at(&lock_path, &rev)?;
        kept.add(format!("{rev}:pipeline.lock"), &lock);
    }
    Ok(kept)
}

/// Files of `dir` that are not hidden, with their bytes and modification times.
fn files(dir: &Path) -> Result<Vec<Entry>, String> {
    let entries = match fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(format!("{}: {e}", dir.display())),
    };
    let mut out = Vec::new();
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') {
            continue;
        }
        let meta = e.metadata().map_err(|err| format!("{}: {err}", e.path().display()))?;
        out.push(Entry {
            name,
            bytes: meta.len(),
            written: meta.modified().unwrap_or(std::time::SystemTime::UNIX_EPOCH),
        });
    }
    Ok(out)
}

/// The unreferenced among `objects` and `records`: those written before `written_before`
/// as garbage, the later ones as young.
fn garbage(objects: Vec<Entry>, records: Vec<Entry>, kept: &Kept, strip: (&str, &str), written_before: std::time::SystemTime) -> Garbage {
    let mut g = Garbage::default();
    for e in objects {
        let bare = e.name.strip_prefix(strip.0).unwrap_or(&e.name);
        if !kept.objects.contains(bare) {
            let place = if e.written < written_before { &mut g.objects } else { &mut g.young };
            place.insert(e.name, e.bytes);
        }
    }
    for e in records {
        let bare = e.name.strip_prefix(strip.1).unwrap_or(&e.name);
        let key = bare.strip_suffix(".json").unwrap_or(bare);
        if !kept.keys.contains(key) {
            let place = if e.written < written_before { &mut g.records } else { &mut g.young };
            place.insert(e.name, e.bytes);
        }
    }
    g
}

/// The time before which an unreferenced file is garbage, `days` before now.
fn written_before(days: f64) -> std::time::SystemTime {
    let now = std::time::SystemTime::now();
    now.checked_sub(std::time::Duration::from_secs_f64(days * 86_400.0))
        .unwrap_or(std::time::SystemTime::UNIX_EPOCH)
}

fn describe(out: &mut String, place: &str, g: &Garbage, (delete, list): (bool, bool), days: f64) {
    if list {
        for (name, bytes) in g.objects.iter().chain(&g.records) {
            out.push_str(&format!("{bytes:>12}  {name}\n"));
        }
    }
    if !g.young.is_empty() {
        out.push_str(&format!(
            "{place}: kept {} unreferenced objects and key records, {}, written in the last {days} days (another branch's results may be among them; --older-than sets the age)\n",
            g.young.len(),
            human_bytes(g.young.values().sum())
        ));
    }
    let verb = if delete {
        "deleted"
    } else {
        "unreferenced (not deleted; --delete deletes them)"
    };
    out.push_str(&format!(
        "{place}: {} objects and {} key records, {}, {verb}\n",
        g.objects.len(),
        g.records.len(),
        human_bytes(g.bytes())
    ));
}

pub fn human_bytes(b: u64) -> String {
    match b {
        b if b >= 1_000_000_000 => format!("{:.2} GB", b as f64 / 1e9),
        b if b >= 1_000_000 => format!("{:.1} MB", b as f64 / 1e6),
        b if b >= 1_000 => format!("{:.1} kB", b as f64 / 1e3),
        b => format!("{b} bytes"),
    }
}

pub fn gc(p: &Pipeline, opts: &Options, cache: Option<&Cache>, list: bool) -> anyhow::Result<String> {
    let store = Store::new(p.project.artifacts());
    // a run in progress may be about to record an object nothing references yet
    let _guard = store.lock(false).map_err(|e| match e {
        StoreError::Busy(path) => anyhow::anyhow!("gc refused: a wheelrail run holds the store lock {path}; gc when it has finished"),
        other => other.into(),
    })?;
    let kept = kept(p, opts).map_err(anyhow::Error::msg)?;
    let mut out = format!("kept: the objects of {}\n", kept.locks.join(", "));
    let root = store.root();
    let local_days = opts.older_than_days.unwrap_or(0.0);
    let local = garbage(
        files(&root.join("objects")).map_err(anyhow::Error::msg)?,
        files(&root.join("keys")).map_err(anyhow::Error::msg)?,
        &kept,
        ("", ""),
        written_before(local_days),
    );
    if opts.delete {
        for name in local.objects.keys() {
            remove(&root.join("objects").join(name))?;
        }
        for name in local.records.keys() {
            remove(&root.join("keys").join(name))?;
        }
        drop_dangling_views(root)?;
        // the stat cache's entries of what is gone: else they are kept and loaded forever
        let mut stats = StatCache::load(root);
        stats.forget_missing();
        stats.save();
    }
    describe(&mut out, &p.project.display(root), &local, (opts.delete, list), local_days);
    if let Some(c) = cache {
        let days = opts.older_than_days.unwrap_or(CACHE_OLDER_THAN_DAYS);
        let remote = garbage(
            c.list("objects")?,
            c.list("keys")?,
            &kept,
            ("objects/", "keys/"),
            written_before(days),
        );
        if opts.delete {
            // records first: a record never names an object that is gone
            let records: Vec<String> = remote.records.keys().cloned().collect();
            c.delete(&records)?;
            let objects: Vec<String> = remote.objects.keys().cloned().collect();
            c.delete(&objects)?;
        }
        describe(&mut out, c.url(), &remote, (opts.delete, list), days);
    }
    Ok(out)
}

fn remove(path: &Path) -> anyhow::Result<()> {
    match fs::remove_file(path) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(anyhow::anyhow!("{}: {e}", path.display())),
    }
}

/// Views (symlinks in the stage directories) whose object is gone: views of stages the
/// working lock no longer records.
fn drop_dangling_views(root: &Path) -> anyhow::Result<()> {
    let Ok(dirs) = fs::read_dir(root) else { return Ok(()) };
    for d in dirs.flatten() {
        let dir = d.path();
        let name = d.file_name().to_string_lossy().into_owned();
        if !dir.is_dir() || name.starts_with('.') || name == "objects" || name == "keys" {
            continue;
        }
        let Ok(entries) = fs::read_dir(&dir) else { continue };
        for e in entries.flatten() {
            let is_link = e.file_type().is_ok_and(|t| t.is_symlink());
            if is_link && fs::metadata(e.path()).is_err() {
                remove(&e.path())?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, SystemTime};

    fn entry(name: &str, days_ago: f64) -> Entry {
        Entry {
            name: name.into(),
            bytes: 10,
            written: SystemTime::now() - Duration::from_secs_f64(days_ago * 86_400.0),
        }
    }

    #[test]
    fn what_no_lock_references_is_garbage_only_once_it_is_older_than_the_age() {
        let mut kept = Kept::default();
        kept.objects.insert("aa.parquet".into());
        kept.keys.insert("k1".into());
        let objects = vec![
            entry("objects/aa.parquet", 90.0),
            entry("objects/bb.parquet", 40.0),
            entry("objects/cc.parquet", 1.0),
        ];
        let records = vec![
            entry("keys/k1.json", 90.0),
            entry("keys/k2.json", 31.0),
            entry("keys/k3.json", 29.0),
        ];
        let g = garbage(
            objects,
            records,
            &kept,
            ("objects/", "keys/"),
            written_before(CACHE_OLDER_THAN_DAYS),
        );
        assert_eq!(g.objects.keys().collect::<Vec<_>>(), ["objects/bb.parquet"]);
        assert_eq!(g.records.keys().collect::<Vec<_>>(), ["keys/k2.json"]);
        assert_eq!(g.young.keys().collect::<Vec<_>>(), ["keys/k3.json", "objects/cc.parquet"]);
        // no age: everything unreferenced goes, however young
        let objects = vec![entry("objects/cc.parquet", 0.0)];
        let g = garbage(
            objects,
            Vec::new(),
            &kept,
            ("objects/", "keys/"),
            written_before(0.0) + Duration::from_secs(1),
        );
        assert_eq!(g.objects.len(), 1);
        assert!(g.young.is_empty());
    }
}
