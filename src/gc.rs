//! `wheelrail gc`: finds the objects and key records that no kept lock references, and
//! deletes them only when asked. The kept set is the lock in the working tree plus the
//! locks at the named git revisions (`--keep REV`, `--keep-tags`); the same set applies
//! to the S3 cache's prefix with `--cache`. Refused while a run holds the store, so a
//! run never loses an object it is about to record.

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

/// What nothing kept references, by name, with bytes.
#[derive(Default)]
pub struct Garbage {
    pub objects: BTreeMap<String, u64>,
    pub records: BTreeMap<String, u64>,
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

/// Files of `dir` that are not hidden, with their bytes.
fn files(dir: &Path) -> Result<Vec<(String, u64)>, String> {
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
        let bytes = e.metadata().map(|m| m.len()).unwrap_or(0);
        out.push((name, bytes));
    }
    Ok(out)
}

fn garbage(objects: Vec<(String, u64)>, records: Vec<(String, u64)>, kept: &Kept, strip: (&str, &str)) -> Garbage {
    let mut g = Garbage::default();
    for (name, bytes) in objects {
        let bare = name.strip_prefix(strip.0).unwrap_or(&name);
        if !kept.objects.contains(bare) {
            g.objects.insert(name, bytes);
        }
    }
    for (name, bytes) in records {
        let bare = name.strip_prefix(strip.1).unwrap_or(&name);
        let key = bare.strip_suffix(".json").unwrap_or(bare);
        if !kept.keys.contains(key) {
            g.records.insert(name, bytes);
        }
    }
    g
}

fn describe(out: &mut String, place: &str, g: &Garbage, delete: bool, list: bool) {
    if list {
        for (name, bytes) in g.objects.iter().chain(&g.records) {
            out.push_str(&format!("{bytes:>12}  {name}\n"));
        }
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
    let local = garbage(
        files(&root.join("objects")).map_err(anyhow::Error::msg)?,
        files(&root.join("keys")).map_err(anyhow::Error::msg)?,
        &kept,
        ("", ""),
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
    describe(&mut out, &p.project.display(root), &local, opts.delete, list);
    if let Some(c) = cache {
        let remote = garbage(c.list("objects")?, c.list("keys")?, &kept, ("objects/", "keys/"));
        if opts.delete {
            // records first: a record never names an object that is gone
            let records: Vec<String> = remote.records.keys().cloned().collect();
            c.delete(&records)?;
            let objects: Vec<String> = remote.objects.keys().cloned().collect();
            c.delete(&objects)?;
        }
        describe(&mut out, c.url(), &remote, opts.delete, list);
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
