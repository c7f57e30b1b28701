//! The artifact store: content-addressed objects (`objects/<hex>.parquet`), readable
//! views (`<stage>/<output>.parquet`, symlinks to the current object), a temp area,
//! the store lock that admits one run at a time, and a stat cache that lets an
//! up-to-date run trust a recorded hash (or a view's target) while a file's (or the
//! view's link's) size and mtime are unchanged.
//!
//! Every write goes through a temp file, fsync and rename, then an fsync of the
//! directory: a crash at any point leaves the old state or the new, never a torn file.

use std::collections::{BTreeMap, HashMap};
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

use crate::digest::{Content, Digest, StageKey};
use crate::lock::LockedOutput;

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("another wheelrail run holds the store lock {0}; wait for it to finish, or pass --wait")]
    Busy(String),
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> StoreError + '_ {
    move |source| StoreError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Writes `bytes` to `path` atomically (temp in the same directory, fsync, rename,
/// fsync of the directory).
pub fn atomic_write(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    atomic_write_stamped(path, bytes, None)
}

/// As `atomic_write`, with the file's mtime set to `mtime` before it is renamed into
/// place.
fn atomic_write_stamped(path: &Path, bytes: &[u8], mtime: Option<SystemTime>) -> std::io::Result<()> {
    // a bare file name (`.merge_file_x`, as git hands a merge driver) is in "."
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    fs::create_dir_all(dir)?;
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        if let Some(t) = mtime {
            f.set_modified(t)?;
        }
        f.sync_all()?;
    }
    fs::rename(&tmp, path)?;
    sync_dir(dir)
}

fn sync_dir(dir: &Path) -> std::io::Result<()> {
    File::open(dir)?.sync_all()
}

pub struct Store {
    root: PathBuf,
}

/// Threads for stating ahead what an up-to-date run asks of the file system. More than
/// the cores, since a stat waits rather than computes where the kernel must read an inode,
/// as git's `core.preloadIndex` does for its index.
const READ_AHEAD_THREADS: usize = 8;

/// Held for the length of a run; released on drop (and by the OS if the process dies).
pub struct StoreLock {
    _file: File,
}

impl Store {
    pub fn new(root: PathBuf) -> Store {
        Store { root }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn lock(&self, wait: bool) -> Result<StoreLock, StoreError> {
        fs::create_dir_all(&self.root).map_err(io(&self.root))?;
        let path = self.root.join(".lock");
        let file = File::options()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(io(&path))?;
        if wait {
            file.lock().map_err(io(&path))?;
        } else {
            match file.try_lock() {
                Ok(()) => {}
                Err(fs::TryLockError::WouldBlock) => return Err(StoreError::Busy(path.display().to_string())),
                Err(fs::TryLockError::Error(e)) => return Err(io(&path)(e)),
            }
        }
        Ok(StoreLock { _file: file })
    }

    /// Removes temp files a killed run left behind: in the objects, in each view
    /// directory, and beside the lock (`lock_dir`). Call with the store lock held.
    pub fn clean_tmp(&self, lock_dir: &Path) {
        let mut dirs = vec![self.root.clone(), lock_dir.to_path_buf()];
        if let Ok(entries) = fs::read_dir(&self.root) {
            dirs.extend(entries.flatten().map(|e| e.path()).filter(|p| p.is_dir()));
        }
        for dir in dirs {
            if let Ok(entries) = fs::read_dir(&dir) {
                for e in entries.flatten() {
                    let n = e.file_name().to_string_lossy().into_owned();
                    if n.starts_with('.') && n.ends_with(".tmp") {
                        let _ = fs::remove_file(e.path());
                    }
                }
            }
        }
    }

    /// A table's object.
    pub fn object_path(&self, hash: &Digest<Content>) -> PathBuf {
        self.object_path_with(hash, "parquet")
    }

    /// An object with the extension of its media (`parquet`, `html`, `svg`).
    pub fn object_path_with(&self, hash: &Digest<Content>, extension: &str) -> PathBuf {
        hash.with_hex(|hex| self.in_root("objects", &[hex, ".", extension]))
    }

    /// The key record of a stage key: the local run-cache, laid out as the S3 cache's.
    pub fn key_record_path(&self, key: &Digest<StageKey>) -> PathBuf {
        key.with_hex(|hex| self.in_root("keys", &[hex, ".json"]))
    }

    /// `<root>/<dir>/<name>`, spelt as `Path::join` spells it (a `/` after the root unless
    /// it ends with one), built in one buffer: an up-to-date run of a 1000-experiment
    /// sweep builds some 25 000 object and view paths, and `join` with `format!` took
    /// about 2 800 instructions a path. The stat cache knows files by this text.
    fn in_root(&self, dir: &str, name: &[&str]) -> PathBuf {
        let root = self.root.as_os_str();
        let length = root.len() + 2 + dir.len() + name.iter().map(|part| part.len()).sum::<usize>();
        let mut path = std::ffi::OsString::with_capacity(length);
        path.push(root);
        if !root.is_empty() && !root.as_encoded_bytes().ends_with(b"/") {
            path.push("/");
        }
        path.push(dir);
        path.push("/");
        for part in name {
            path.push(part);
        }
        PathBuf::from(path)
    }

    /// Records what a stage produced under `key` (written whole or not at all).
    pub fn put_key_record(&self, key: &Digest<StageKey>, record: &KeyRecord) -> Result<(), StoreError> {
        let path = self.key_record_path(key);
        let bytes = serde_json::to_vec_pretty(record).map_err(|e| StoreError::Io {
            path: path.display().to_string(),
            source: std::io::Error::other(e),
        })?;
        atomic_write(&path, &bytes).map_err(io(&path))
    }

    /// The key record of `key`, if this store has a readable one (an unreadable record
    /// is no record: it only costs a run).
    pub fn key_record(&self, key: &Digest<StageKey>) -> Option<KeyRecord> {
        let bytes = fs::read(self.key_record_path(key)).ok()?;
        serde_json::from_slice(&bytes).ok()
    }

    pub fn view_path(&self, stage: &str, output: &str, extension: &str) -> PathBuf {
        self.in_root(stage, &[output, ".", extension])
    }

    /// Stores bytes under their hash; an intact existing object is kept as it is.
    ///
    /// A new object's mtime is set in the past (`OBJECT_MTIME_AGE` before now) before it
    /// is renamed into place: any later write to it stamps the current time, which can
    /// never equal that stamp, so the stat cache may record the object at once
    /// (`StatCache::record_written`) with the guarantee its racy window gives a file
    /// hashed when its mtime was old. The first up-to-date run after a cold run then
    /// rehashes nothing.
    pub fn put(&self, bytes: &[u8], extension: &str) -> Result<Digest<Content>, StoreError> {
        let hash = Digest::of_bytes(bytes);
        let path = self.object_path_with(&hash, extension);
        let intact = fs::read(&path).is_ok_and(|b| Digest::<Content>::of_bytes(&b) == hash);
        if !intact {
            atomic_write_stamped(&path, bytes, Some(past_stamp())).map_err(io(&path))?;
        }
        Ok(hash)
    }

    /// Points the view of (stage, output) at an object, atomically; a view that already
    /// does is left as it is (`StatCache::view_points_at` says which).
    ///
    /// A new link's mtime is set in the past (`OBJECT_MTIME_AGE`) before it is renamed
    /// into place, as an object's is, and recorded at once: any link made later has the
    /// current time, so the next run can trust the link's stat for its target.
    pub fn set_view(
        &self,
        stage: &str,
        output: &str,
        hash: &Digest<Content>,
        extension: &str,
        stats: &mut StatCache,
    ) -> Result<(), StoreError> {
        let view = self.view_path(stage, output, extension);
        if stats.view_points_at(&view, hash, extension) {
            return Ok(());
        }
        let target = link_target(hash, extension);
        let dir = view.parent().expect("view has a parent");
        fs::create_dir_all(dir).map_err(io(dir))?;
        let tmp = dir.join(format!(".{output}.{extension}.{}.tmp", std::process::id()));
        let _ = fs::remove_file(&tmp);
        std::os::unix::fs::symlink(&target, &tmp).map_err(io(&tmp))?;
        let stamp = filetime::FileTime::from_system_time(past_stamp());
        filetime::set_symlink_file_times(&tmp, stamp, stamp).map_err(io(&tmp))?;
        fs::rename(&tmp, &view).map_err(io(&view))?;
        sync_dir(dir).map_err(io(dir))?;
        stats.record_view(&view, hash);
        Ok(())
    }

    /// The object a view points at, if it is a view.
    pub fn view_target(&self, stage: &str, output: &str, extension: &str) -> Option<String> {
        let t = fs::read_link(self.view_path(stage, output, extension)).ok()?;
        t.file_stem().map(|s| s.to_string_lossy().into_owned())
    }

    /// Removes the views of a stage that are not among `keep` (file names): a figure
    /// the stage no longer draws, say. Views are symlinks; nothing else is touched.
    pub fn prune_views(&self, stage: &str, keep: &[String]) -> Result<(), StoreError> {
        let dir = self.root.join(stage);
        let Ok(entries) = fs::read_dir(&dir) else { return Ok(()) };
        let mut removed = false;
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let is_link = e.file_type().is_ok_and(|t| t.is_symlink());
            if is_link && !name.starts_with('.') && !keep.contains(&name) {
                fs::remove_file(e.path()).map_err(io(&e.path()))?;
                removed = true;
            }
        }
        if removed {
            sync_dir(&dir).map_err(io(&dir))?;
        }
        Ok(())
    }
}

/// What a stage run under a key produced: its outputs' hashes, rows, bytes and media
/// types, and its summary lines. Kept per key in the store (`keys/<key>.json`, the
/// local run-cache) and in the S3 cache under the same name.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeyRecord {
    pub stage: String,
    pub kind: String,
    pub outputs: BTreeMap<String, LockedOutput>,
    #[serde(default)]
    pub summary: Vec<String>,
    /// The build that produced it; a record of another build (or of none) is a miss.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub build: Option<Digest<crate::digest::Build>>,
}

#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
struct StatEntry {
    size: u64,
    mtime_ns: u128,
    hash: Digest<Content>,
}

/// Remembers the hash of a file with its size and mtime, and the object a view's link
/// names with the link's. An entry is only made for files and
/// links whose mtime is a few seconds old, so that a write in the same clock tick as
/// the hashing cannot hide behind an unchanged mtime.
#[derive(Debug, Default)]
pub struct StatCache {
    path: PathBuf,
    /// Hashed, not ordered: an up-to-date run with a thousand experiments looks up some
    /// ten thousand paths that share their first fifty bytes. Written in path order.
    entries: HashMap<String, StatEntry>,
    /// Files and views stat'ed ahead (`stat_ahead`), each answer taken once by
    /// `hash_file` or `view_points_at`.
    stated: HashMap<String, fs::Metadata>,
    dirty: bool,
}

pub const RACY_WINDOW: Duration = Duration::from_secs(3);

/// How far in the past a new object's (and view's) mtime is set: beyond the racy window.
pub const OBJECT_MTIME_AGE: Duration = Duration::from_secs(10);

/// The mtime a new object or view gets (`OBJECT_MTIME_AGE` before now).
fn past_stamp() -> SystemTime {
    SystemTime::now().checked_sub(OBJECT_MTIME_AGE).unwrap_or(UNIX_EPOCH)
}

impl StatCache {
    /// The store's cache (`.stat-cache.bin`); a missing or damaged one is an empty cache.
    /// A store whose cache is still the JSON of earlier builds has it read once, written
    /// anew by the next save and the JSON removed.
    pub fn load(store_root: &Path) -> StatCache {
        let path = store_root.join(STAT_CACHE_FILE);
        let legacy = store_root.join(LEGACY_STAT_CACHE_FILE);
        let mut cache = StatCache {
            entries: fs::read(&path).ok().and_then(|b| decode_entries(&b)).unwrap_or_default(),
            path,
            stated: HashMap::new(),
            dirty: false,
        };
        if cache.entries.is_empty() {
            if let Some(entries) = fs::read(&legacy).ok().and_then(|b| serde_json::from_slice(&b).ok()) {
                cache.entries = entries;
                cache.dirty = true;
            }
        }
        cache
    }

    pub fn save(&mut self) {
        if self.dirty {
            // a lost cache only costs a rehash
            if atomic_write(&self.path, &encode_entries(&self.entries)).is_ok() {
                if let Some(dir) = self.path.parent() {
                    let _ = fs::remove_file(dir.join(LEGACY_STAT_CACHE_FILE));
                }
            }
            self.dirty = false;
        }
    }

    /// Records the hash of a file this run just wrote with known bytes (an object from
    /// `Store::put`), under the rule `hash_file` keeps: only when its mtime is older
    /// than the racy window (true of every object `put` writes; an object that was
    /// already there keeps whatever entry it had and is hashed when next asked).
    pub fn record_written(&mut self, path: &Path, hash: Digest<Content>) {
        self.record(path, |p| fs::metadata(p), hash);
    }

    /// Records what `path` (stated by `stat`: following links or not) holds, as this run
    /// just wrote it; a stat taken ahead of the write no longer holds.
    fn record(&mut self, path: &Path, stat: fn(&Path) -> std::io::Result<fs::Metadata>, hash: Digest<Content>) {
        let key = path_key(path);
        self.stated.remove(key.as_ref());
        let Ok(meta) = stat(path) else { return };
        let Ok(mtime) = meta.modified() else { return };
        self.remember(&key, meta.len(), mtime, hash);
    }

    /// The stat of `path` taken ahead (`stat_ahead`), once, or else asked now with `stat`.
    fn take_stat(&mut self, key: &str, path: &Path, stat: fn(&Path) -> std::io::Result<fs::Metadata>) -> std::io::Result<fs::Metadata> {
        match self.stated.remove(key) {
            Some(meta) => Ok(meta),
            None => stat(path),
        }
    }

    /// Stats these files and views (links, not followed) ahead, on several threads, for
    /// `hash_file` and `view_points_at` to take instead of asking when they come to each
    /// (see `READ_AHEAD_THREADS`). Only what is found is kept (a missing one is asked
    /// again), each answer is taken once, and a file or view this run writes
    /// (`record_written`, `record_view`) is asked again.
    pub fn stat_ahead(&mut self, files: Vec<PathBuf>, views: Vec<PathBuf>) {
        let stated = crate::threads::map(&files, READ_AHEAD_THREADS, 256, |p| fs::metadata(p).ok());
        let linked = crate::threads::map(&views, READ_AHEAD_THREADS, 256, |p| fs::symlink_metadata(p).ok());
        for (path, meta) in files.iter().zip(stated).chain(views.iter().zip(linked)) {
            if let Some(meta) = meta {
                self.stated.insert(path_key(path).into_owned(), meta);
            }
        }
    }

    /// Whether the view (a symlink) at `view` points at the object `hash` (its link's text
    /// `../objects/<hash>.<extension>`). Answered from the link's stat when its size and
    /// mtime are those recorded with the object (a link is replaced, never changed in
    /// place, and a new one has a new mtime), otherwise by reading the link, and recorded
    /// under the racy window's rule when it matches.
    ///
    /// The stat is not for speed alone: under `relatime` the first read of a new link
    /// writes its access time, and right after a 1000-experiment cold run the first
    /// up-to-date run's 6 205 link reads blocked 2 917 times on the journal (128 ms,
    /// against 16 ms for as many stats of the links, which write nothing).
    pub fn view_points_at(&mut self, view: &Path, hash: &Digest<Content>, extension: &str) -> bool {
        let key = path_key(view);
        let Ok(meta) = self.take_stat(&key, view, |p| fs::symlink_metadata(p)) else {
            return false;
        };
        let Ok(mtime) = meta.modified() else { return false };
        if !meta.file_type().is_symlink() {
            return false;
        }
        if let Some(e) = self.entries.get(key.as_ref()) {
            if e.size == meta.len() && e.mtime_ns == mtime_ns(mtime) {
                return e.hash == *hash;
            }
        }
        match fs::read_link(view) {
            Ok(t) if t == link_target(hash, extension) => {
                self.remember(&key, meta.len(), mtime, *hash);
                true
            }
            _ => false,
        }
    }

    /// Records the object a view this run just linked points at (`Store::set_view`,
    /// whose links are stamped beyond the racy window).
    pub fn record_view(&mut self, view: &Path, hash: &Digest<Content>) {
        self.record(view, |p| fs::symlink_metadata(p), *hash);
    }

    /// Drops the entries of files and views that are no longer there (after `gc`
    /// deletes objects and views): an entry nothing will match again is only weight.
    pub fn forget_missing(&mut self) {
        let before = self.entries.len();
        self.entries.retain(|path, _| fs::symlink_metadata(path).is_ok());
        self.dirty |= self.entries.len() != before;
    }

    /// Keeps (size, mtime) -> hash for a file whose mtime is older than the racy window,
    /// and forgets the file otherwise: a write in the same clock tick as the hashing
    /// could hide behind an unchanged mtime.
    fn remember(&mut self, key: &str, size: u64, mtime: SystemTime, hash: Digest<Content>) {
        let old_enough = SystemTime::now().duration_since(mtime).is_ok_and(|age| age > RACY_WINDOW);
        if !old_enough {
            if self.entries.remove(key).is_some() {
                self.dirty = true;
            }
            return;
        }
        let entry = StatEntry {
            size,
            mtime_ns: mtime_ns(mtime),
            hash,
        };
        if self.entries.get(key) != Some(&entry) {
            self.entries.insert(key.to_owned(), entry);
            self.dirty = true;
        }
    }

    /// Hash of a file, from the cache when size and mtime match.
    pub fn hash_file(&mut self, path: &Path) -> std::io::Result<(Digest<Content>, u64)> {
        let key = path_key(path);
        let meta = self.take_stat(&key, path, |p| fs::metadata(p))?;
        let mtime = meta.modified()?;
        if let Some(e) = self.entries.get(key.as_ref()) {
            if e.size == meta.len() && e.mtime_ns == mtime_ns(mtime) {
                return Ok((e.hash, e.size));
            }
        }
        let bytes = fs::read(path)?;
        let hash = Digest::of_bytes(&bytes);
        self.remember(&key, bytes.len() as u64, mtime, hash);
        Ok((hash, bytes.len() as u64))
    }
}

/// A path as the stat cache names it: its text, borrowed where it is UTF-8.
fn path_key(path: &Path) -> std::borrow::Cow<'_, str> {
    path.to_string_lossy()
}

const STAT_CACHE_FILE: &str = ".stat-cache.bin";
/// The same entries as JSON, as builds before `STAT_CACHE_FILE` kept them.
const LEGACY_STAT_CACHE_FILE: &str = ".stat-cache.json";
const STAT_CACHE_MAGIC: &[u8] = b"wheelrail stat cache 1\n";

/// The stat cache's bytes, as git's index keeps its entries: the magic line, the blake3
/// of the rest (a damaged cache must read as none, never as another file's hash), then
/// per entry in path order the path's length (u32) and UTF-8 text, the size (u64), the
/// mtime in ns (u128) and the hash (32 bytes), little-endian. Parsing it is about a
/// tenth of the JSON's work (12 400 entries with 1000 experiments).
fn encode_entries(entries: &HashMap<String, StatEntry>) -> Vec<u8> {
    let mut ordered: Vec<(&String, &StatEntry)> = entries.iter().collect();
    ordered.sort_unstable_by(|a, b| a.0.cmp(b.0));
    let mut body = Vec::with_capacity(ordered.iter().map(|(k, _)| k.len() + 60).sum());
    for (path, e) in ordered {
        body.extend_from_slice(&(path.len() as u32).to_le_bytes());
        body.extend_from_slice(path.as_bytes());
        body.extend_from_slice(&e.size.to_le_bytes());
        body.extend_from_slice(&e.mtime_ns.to_le_bytes());
        body.extend_from_slice(e.hash.as_bytes());
    }
    let mut bytes = STAT_CACHE_MAGIC.to_vec();
    bytes.extend_from_slice(blake3::hash(&body).as_bytes());
    bytes.extend_from_slice(&body);
    bytes
}

/// The entries of `encode_entries`' bytes; `None` for anything else.
fn decode_entries(bytes: &[u8]) -> Option<HashMap<String, StatEntry>> {
    let (sum, mut body) = bytes.strip_prefix(STAT_CACHE_MAGIC)?.split_first_chunk::<32>()?;
    if blake3::hash(body).as_bytes() != sum {
        return None;
    }
    let mut entries = HashMap::with_capacity(body.len() / 150);
    while !body.is_empty() {
        let (len, rest) = body.split_first_chunk::<4>()?;
        let (path, rest) = rest.split_at_checked(u32::from_le_bytes(*len) as usize)?;
        let (size, rest) = rest.split_first_chunk::<8>()?;
        let (mtime_ns, rest) = rest.split_first_chunk::<16>()?;
        let (hash, rest) = rest.split_first_chunk::<32>()?;
        let entry = StatEntry {
            size: u64::from_le_bytes(*size),
            mtime_ns: u128::from_le_bytes(*mtime_ns),
            hash: Digest::from_raw(*hash),
        };
        entries.insert(std::str::from_utf8(path).ok()?.to_owned(), entry);
        body = rest;
    }
    Some(entries)
}

/// The text of a view's link to an object (relative, so a store can be moved whole).
fn link_target(hash: &Digest<Content>, extension: &str) -> PathBuf {
    PathBuf::from(format!("../objects/{}.{extension}", hash.hex_display()))
}

fn mtime_ns(mtime: SystemTime) -> u128 {
    mtime.duration_since(UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("wheelrail-store-test-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// Sets a file's mtime beyond the racy window, as objects are written.
    fn age(path: &Path) {
        let f = File::options().write(true).open(path).unwrap();
        f.set_modified(SystemTime::now() - OBJECT_MTIME_AGE).unwrap();
    }

    #[test]
    fn a_stat_read_ahead_is_taken_once_and_a_write_of_the_run_is_stated_again() {
        let dir = scratch("stat-ahead");
        let (a, b) = (dir.join("a"), dir.join("b"));
        fs::write(&a, b"first").unwrap();
        age(&a);
        let mut stats = StatCache::load(&dir);
        // `b` does not exist when read ahead: asked again once it does
        stats.stat_ahead(vec![a.clone(), b.clone()], Vec::new());
        fs::write(&b, b"bee").unwrap();
        assert_eq!(stats.hash_file(&b).unwrap().0, Digest::of_bytes(b"bee"));
        // the answer read ahead serves once; after it the file is asked again: rewritten
        // with as many bytes and an older mtime, the stale answer would match the entry
        // of `first` and give its hash
        assert_eq!(stats.hash_file(&a).unwrap().0, Digest::of_bytes(b"first"));
        fs::write(&a, b"other").unwrap();
        let f = File::options().write(true).open(&a).unwrap();
        f.set_modified(SystemTime::now() - 2 * OBJECT_MTIME_AGE).unwrap();
        assert_eq!(stats.hash_file(&a).unwrap().0, Digest::of_bytes(b"other"));
        // a file read ahead and then written by the run (`record_written`) is asked again
        stats.stat_ahead(vec![a.clone()], Vec::new());
        fs::write(&a, b"third, and longer still").unwrap();
        age(&a);
        stats.record_written(&a, Digest::of_bytes(b"third, and longer still"));
        assert_eq!(stats.hash_file(&a).unwrap(), (Digest::of_bytes(b"third, and longer still"), 23));
        let _ = fs::remove_dir_all(&dir);
    }

    /// Replaces the link at `view` by one to `target`, as another program would.
    fn relink(view: &Path, target: &Path, mtime: Option<SystemTime>) {
        let tmp = view.with_extension("relink");
        std::os::unix::fs::symlink(target, &tmp).unwrap();
        if let Some(t) = mtime {
            let t = filetime::FileTime::from_system_time(t);
            filetime::set_symlink_file_times(&tmp, t, t).unwrap();
        }
        fs::rename(&tmp, view).unwrap();
    }

    #[test]
    fn a_view_is_checked_by_its_links_stat_and_a_link_made_since_is_read() {
        let dir = scratch("views");
        let store = Store::new(dir.clone());
        let mut stats = StatCache::load(&dir);
        let (one, two) = (Digest::<Content>::of_bytes(b"1"), Digest::<Content>::of_bytes(b"2"));
        let target = |h: &Digest<Content>| PathBuf::from(format!("../objects/{}.parquet", h.hex()));
        let read = |v: &Path| fs::read_link(v).unwrap();
        store.set_view("stage", "table", &one, "parquet", &mut stats).unwrap();
        let view = store.view_path("stage", "table", "parquet");
        assert_eq!(read(&view), target(&one));
        // the new link is stamped beyond the racy window and recorded, so its stat
        // answers: a link to `two` given the recorded mtime (which no run makes) is
        // taken for the recorded one, which shows the link is not read
        let stamp = fs::symlink_metadata(&view).unwrap().modified().unwrap();
        assert!(SystemTime::now().duration_since(stamp).unwrap() > RACY_WINDOW);
        relink(&view, &target(&two), Some(stamp));
        assert!(stats.view_points_at(&view, &one, "parquet"));
        assert!(!stats.view_points_at(&view, &two, "parquet"));
        // a link made now has another mtime: it is read, and replaced where it points elsewhere
        relink(&view, &target(&two), None);
        assert!(!stats.view_points_at(&view, &one, "parquet"));
        store.set_view("stage", "table", &one, "parquet", &mut stats).unwrap();
        assert_eq!(read(&view), target(&one));
        // stated ahead, then set elsewhere by the run: the answer taken ahead is not reused
        let missing = store.view_path("stage", "missing", "parquet");
        stats.stat_ahead(Vec::new(), vec![view.clone(), missing.clone()]);
        store.set_view("stage", "table", &two, "parquet", &mut stats).unwrap();
        assert_eq!(read(&view), target(&two));
        store.set_view("stage", "table", &one, "parquet", &mut stats).unwrap();
        assert_eq!(read(&view), target(&one));
        // a view missing when stated ahead is made
        store.set_view("stage", "missing", &two, "parquet", &mut stats).unwrap();
        assert_eq!(store.view_target("stage", "missing", "parquet"), Some(two.hex()));
        // the record outlives the run
        stats.save();
        let mut again = StatCache::load(&dir);
        relink(&view, &target(&two), Some(fs::symlink_metadata(&view).unwrap().modified().unwrap()));
        assert!(again.view_points_at(&view, &one, "parquet"));
        // a deleted view is made again, and so is one a file took the place of
        for damage in [None, Some(b"not a link".as_slice())] {
            fs::remove_file(&view).unwrap();
            if let Some(bytes) = damage {
                fs::write(&view, bytes).unwrap();
                age(&view);
            }
            assert!(!again.view_points_at(&view, &one, "parquet"));
            store.set_view("stage", "table", &one, "parquet", &mut again).unwrap();
            assert_eq!(read(&view), target(&one));
        }
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_stat_cache_reads_back_its_entries_and_a_damaged_file_as_none() {
        let entry = |n: u8| StatEntry {
            size: 1000 + n as u64,
            mtime_ns: 1_766_000_000_123_456_789 + n as u128,
            hash: Digest::of_bytes(&[n]),
        };
        let entries: HashMap<String, StatEntry> = [("/store/objects/b.parquet", 2), ("/store/stage/é.parquet", 3), ("/a", 1)]
            .map(|(p, n)| (p.to_owned(), entry(n)))
            .into();
        let bytes = encode_entries(&entries);
        assert_eq!(decode_entries(&bytes), Some(entries.clone()));
        assert_eq!(encode_entries(&decode_entries(&bytes).unwrap()), bytes, "written in path order");
        assert_eq!(decode_entries(&encode_entries(&HashMap::new())), Some(HashMap::new()));
        // any byte changed, and any cut, reads as no cache
        for at in [0, STAT_CACHE_MAGIC.len() + 3, STAT_CACHE_MAGIC.len() + 40, bytes.len() - 1] {
            let mut damaged = bytes.clone();
            damaged[at] ^= 1;
            assert_eq!(decode_entries(&damaged), None, "byte {at} changed");
        }
        for len in [0, 10, STAT_CACHE_MAGIC.len() + 32 + 5, bytes.len() - 1] {
            assert_eq!(decode_entries(&bytes[..len]), None, "cut at {len}");
        }
    }

    #[test]
    fn a_stat_cache_kept_as_json_is_read_once_and_replaced() {
        let dir = scratch("stat-legacy");
        let file = dir.join("file");
        fs::write(&file, b"bytes").unwrap();
        age(&file);
        let mtime = mtime_ns(fs::metadata(&file).unwrap().modified().unwrap());
        let key = file.display().to_string();
        // as earlier builds wrote it, with a hash no hashing would give: the entry answers
        let hash = Digest::<Content>::of_bytes(b"recorded");
        let json = serde_json::json!({ key.clone(): { "size": 5, "mtime_ns": mtime, "hash": hash } });
        fs::write(dir.join(LEGACY_STAT_CACHE_FILE), serde_json::to_vec(&json).unwrap()).unwrap();
        let mut stats = StatCache::load(&dir);
        assert_eq!(stats.hash_file(&file).unwrap(), (hash, 5));
        stats.save();
        assert!(!dir.join(LEGACY_STAT_CACHE_FILE).exists() && dir.join(STAT_CACHE_FILE).exists());
        assert_eq!(StatCache::load(&dir).hash_file(&file).unwrap(), (hash, 5));
        // a damaged cache is no cache: the file is hashed
        let mut bytes = fs::read(dir.join(STAT_CACHE_FILE)).unwrap();
        *bytes.last_mut().unwrap() ^= 1;
        fs::write(dir.join(STAT_CACHE_FILE), bytes).unwrap();
        assert_eq!(StatCache::load(&dir).hash_file(&file).unwrap(), (Digest::of_bytes(b"bytes"), 5));
        let _ = fs::remove_dir_all(&dir);
    }

    #[test]
    fn store_paths_are_spelt_as_path_join_spells_them() {
        // the stat cache knows files by this text: another spelling would miss every entry
        let hash = Digest::<Content>::of_bytes(b"object");
        let key = Digest::<StageKey>::of_bytes(b"key");
        for root in ["/tmp/store", "/tmp/store/", "/tmp/store//", "artifacts", "./artifacts", "."] {
            let store = Store::new(PathBuf::from(root));
            let root = Path::new(root);
            // compared as text: paths compare by components, `a//b` equal to `a/b`
            let text = |p: PathBuf| p.into_os_string();
            let object = root.join("objects").join(format!("{}.svg", hash.hex()));
            assert_eq!(text(store.object_path_with(&hash, "svg")), text(object), "{root:?}");
            let table = root.join("objects").join(format!("{}.parquet", hash.hex()));
            assert_eq!(text(store.object_path(&hash)), text(table));
            let record = root.join("keys").join(format!("{}.json", key.hex()));
            assert_eq!(text(store.key_record_path(&key)), text(record));
            let view = root.join("simulation@exp1").join("forces.parquet");
            assert_eq!(text(store.view_path("simulation@exp1", "forces", "parquet")), text(view));
        }
    }

    #[test]
    fn the_stat_cache_forgets_files_and_views_that_are_gone() {
        let dir = scratch("forget");
        let store = Store::new(dir.clone());
        let mut stats = StatCache::load(&dir);
        let (kept, gone) = (dir.join("kept"), dir.join("gone"));
        for f in [&kept, &gone] {
            fs::write(f, b"bytes").unwrap();
            age(f);
            stats.hash_file(f).unwrap();
        }
        let object = Digest::<Content>::of_bytes(b"object");
        store.set_view("stage", "table", &object, "parquet", &mut stats).unwrap();
        store.set_view("stage", "gone", &object, "parquet", &mut stats).unwrap();
        // a dangling view (its object was never written) is still a view
        assert_eq!(stats.entries.len(), 4);
        fs::remove_file(&gone).unwrap();
        fs::remove_file(store.view_path("stage", "gone", "parquet")).unwrap();
        stats.forget_missing();
        stats.save();
        let again = StatCache::load(&dir);
        let mut known: Vec<&str> = again.entries.keys().map(String::as_str).collect();
        known.sort();
        let view = store.view_path("stage", "table", "parquet");
        assert_eq!(known, [kept.to_str().unwrap(), view.to_str().unwrap()]);
        let _ = fs::remove_dir_all(&dir);
    }
}
