//! Canonical params digests remembered between invocations. Putting a stage's params
//! in canonical form (parsed against its types, a sweep entry's vehicle overrides
//! folded in, every default filled) is most of loading a pipeline with a thousand
//! experiments, and an up-to-date run needs only the digests. The canonical form is a
//! pure function of the params as written, the stage kind and this binary, so an entry
//! is keyed by the first two and the whole memo by the binary's identity (its path,
//! size and modification time: any rebuild discards it). Only successes are
//! remembered: a bad param is reported every time. A lost or stale memo costs the
//! canonicalization, never a wrong key.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::canon;
use crate::digest::{Code, Digest, Params};
use crate::store::atomic_write;

#[derive(Deserialize)]
struct MemoFile {
    binary: String,
    /// `blake3(kind, code, params as written)` -> digest of the canonical params.
    entries: HashMap<String, Digest<Params>>,
}

/// Written from a borrow (`MemoFile`'s fields).
#[derive(Serialize)]
struct MemoFileOf<'a> {
    binary: &'a str,
    entries: &'a HashMap<String, Digest<Params>>,
}

pub struct ParamsMemo {
    /// None without a binary identity. Written only where the store's directory
    /// exists: a `status` of a project that never ran creates nothing.
    path: Option<PathBuf>,
    binary: String,
    known: HashMap<String, Digest<Params>>,
    now: HashMap<String, Digest<Params>>,
    /// Written by this process already: loading a pipeline saves it where the store
    /// exists, and a run saves it again once it has made a new store.
    written: std::sync::atomic::AtomicBool,
}

/// This executable, as precisely as a stat tells: a rebuild changes its mtime.
fn binary_identity() -> Option<String> {
    let exe = std::env::current_exe().ok()?;
    let meta = std::fs::metadata(&exe).ok()?;
    let mtime = meta.modified().ok()?.duration_since(std::time::UNIX_EPOCH).ok()?;
    Some(format!(
        "{} {} {} {}",
        env!("CARGO_PKG_VERSION"),
        exe.display(),
        meta.len(),
        mtime.as_nanos()
    ))
}

impl ParamsMemo {
    /// The memo of the store under `artifacts`; empty when it is missing, unreadable or
    /// another binary's.
    pub fn load(artifacts: &Path) -> ParamsMemo {
        let binary = binary_identity();
        let path = artifacts.join(".params-memo.json");
        let known = match &binary {
            Some(b) => std::fs::read(&path)
                .ok()
                .and_then(|bytes| serde_json::from_slice::<MemoFile>(&bytes).ok())
                .filter(|m| &m.binary == b)
                .map(|m| m.entries)
                .unwrap_or_default(),
            None => HashMap::new(),
        };
        ParamsMemo {
            // without a binary identity nothing is remembered
            path: binary.is_some().then_some(path),
            binary: binary.unwrap_or_default(),
            known,
            now: HashMap::new(),
            written: std::sync::atomic::AtomicBool::new(false),
        }
    }

    /// The key of a stage that does not fan out: its kind, code and params as written.
    pub fn key(kind: &str, code: &Digest<Code>, written: &serde_yaml_ng::Value) -> String {
        let mut h = blake3::Hasher::new();
        canon::str(&mut h, kind);
        h.update(code.as_bytes());
        canon::value(&mut h, written);
        h.finalize().to_hex().to_string()
    }

    /// What the keys of a fanned-out stage's instances share: its kind, code and params
    /// as written, hashed once for all of them (`instance_key` adds the entry).
    pub fn fanned_stage(kind: &str, code: &Digest<Code>, stage_params: &serde_yaml_ng::Value) -> blake3::Hasher {
        let mut h = blake3::Hasher::new();
        h.update(b"fanned-out\0");
        canon::str(&mut h, kind);
        h.update(code.as_bytes());
        canon::value(&mut h, stage_params);
        h
    }

    /// The key of one instance of a fanned-out stage: the stage's part and its
    /// experiment entry's digest (`entry_digest`), which with the stage's params are
    /// its params as written. Each entry is encoded once, however many stages fan out
    /// over it.
    pub fn instance_key(stage: &blake3::Hasher, entry_digest: &blake3::Hash) -> String {
        let mut h = stage.clone();
        h.update(entry_digest.as_bytes());
        h.finalize().to_hex().to_string()
    }

    pub fn entry_digest(entry: &serde_yaml_ng::Mapping) -> blake3::Hash {
        let mut h = blake3::Hasher::new();
        canon::mapping(&mut h, entry);
        h.finalize()
    }

    pub fn get(&self, key: &str) -> Option<Digest<Params>> {
        self.known.get(key).copied()
    }

    /// Remembers a digest of this pipeline's; the memo written keeps only these.
    pub fn record(&mut self, key: String, digest: Digest<Params>) {
        self.now.insert(key, digest);
    }

    /// Writes the memo when it changed and the store's directory exists, once (a lost
    /// write only costs a canonicalization). A cold run into a new store calls it after
    /// making the store, so that its first up-to-date run does not canonicalize again.
    pub fn save(&self) {
        use std::sync::atomic::Ordering;
        let Some(path) = &self.path else { return };
        if self.now == self.known || !path.parent().is_some_and(Path::is_dir) || self.written.load(Ordering::Relaxed) {
            return;
        }
        let file = MemoFileOf {
            binary: &self.binary,
            entries: &self.now,
        };
        if let Ok(bytes) = serde_json::to_vec(&file) {
            self.written.store(atomic_write(path, &bytes).is_ok(), Ordering::Relaxed);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn yaml(text: &str) -> serde_yaml_ng::Value {
        serde_yaml_ng::from_str(text).unwrap()
    }

    fn code(byte: u8) -> Digest<Code> {
        format!("blake3:{}", hex(&[byte; 32])).parse().unwrap()
    }

    fn hex(b: &[u8]) -> String {
        b.iter().map(|x| format!("{x:02x}")).collect()
    }

    #[test]
    fn the_key_moves_with_the_kind_the_code_and_the_written_params_not_their_spelling() {
        let base = ParamsMemo::key("simulation", &code(1), &yaml("{a: 1, b: {c: 0.3}}"));
        assert_eq!(base, ParamsMemo::key("simulation", &code(1), &yaml("{b: {c: 0.30}, a: 1}")));
        assert_ne!(base, ParamsMemo::key("simulation", &code(2), &yaml("{a: 1, b: {c: 0.3}}")));
        assert_ne!(base, ParamsMemo::key("report", &code(1), &yaml("{a: 1, b: {c: 0.3}}")));
        assert_ne!(base, ParamsMemo::key("simulation", &code(1), &yaml("{a: 1, b: {c: 0.4}}")));
        // an instance of a fanned-out stage: the stage's params and the entry apart
        let entry = |t: &str| ParamsMemo::entry_digest(yaml(t).as_mapping().unwrap());
        let stage = ParamsMemo::fanned_stage("simulation", &code(1), &yaml("{a: 1}"));
        let instance = ParamsMemo::instance_key(&stage, &entry("{id: exp1, v: 2.5}"));
        assert_eq!(instance, ParamsMemo::instance_key(&stage, &entry("{v: 2.50, id: exp1}")));
        assert_ne!(instance, ParamsMemo::instance_key(&stage, &entry("{id: exp1, v: 2.6}")));
        for other in [
            ParamsMemo::fanned_stage("simulation", &code(1), &yaml("{a: 2}")),
            ParamsMemo::fanned_stage("simulation", &code(2), &yaml("{a: 1}")),
            ParamsMemo::fanned_stage("simulation_3d", &code(1), &yaml("{a: 1}")),
        ] {
            assert_ne!(instance, ParamsMemo::instance_key(&other, &entry("{id: exp1, v: 2.5}")));
        }
        assert_ne!(
            instance,
            ParamsMemo::key("simulation", &code(1), &yaml("{a: 1, experiment: {id: exp1, v: 2.5}}"))
        );
    }

    #[test]
    fn a_saved_memo_reads_back_keeps_only_this_pipeline_s_entries_and_another_binary_s_is_ignored() {
        let dir = std::env::temp_dir().join(format!("wheelrail-memo-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let digest = |b: u8| -> Digest<Params> { format!("blake3:{}", hex(&[b; 32])).parse().unwrap() };
        let mut memo = ParamsMemo::load(&dir);
        assert!(memo.get("a").is_none());
        memo.record("a".into(), digest(7));
        memo.record("b".into(), digest(8));
        memo.save();
        let mut memo = ParamsMemo::load(&dir);
        assert_eq!(memo.get("a"), Some(digest(7)));
        // the next pipeline has only `b`: `a` is not written again
        memo.record("b".into(), digest(8));
        memo.save();
        let memo = ParamsMemo::load(&dir);
        assert_eq!((memo.get("a"), memo.get("b")), (None, Some(digest(8))));
        // a memo written by another build of the binary is not trusted
        let path = dir.join(".params-memo.json");
        let text = std::fs::read_to_string(&path).unwrap();
        let other = text.replace(&binary_identity().unwrap().replace('\\', "\\\\"), "wheelrail 0.0.0 /elsewhere 1 2");
        assert_ne!(other, text);
        std::fs::write(&path, other).unwrap();
        assert_eq!(ParamsMemo::load(&dir).get("b"), None);
        // a store that does not exist yet gets no memo written, until a run makes it
        let missing = dir.join("not-yet");
        let mut memo = ParamsMemo::load(&missing);
        memo.record("a".into(), digest(1));
        memo.save();
        assert!(!missing.exists());
        std::fs::create_dir_all(&missing).unwrap();
        memo.save();
        assert_eq!(ParamsMemo::load(&missing).get("a"), Some(digest(1)));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
