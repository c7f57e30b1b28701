//! `pipeline.lock`: per stage instance, the key and its parts, the inputs with their
//! hashes, the outputs with hash, rows and bytes. YAML, committed, so a change of
//! results shows in review; nothing in it varies between runs that give the same
//! results (timings go to the untracked run record, `run_record.rs`). Written whole through a temp file, fsync
//! and rename: a crash leaves the old lock or the new one.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::digest::{Build, Code, Content, Digest, Params, StageKey};
use crate::key::KeyParts;
use crate::pipeline::Binding;
use crate::store::atomic_write;

pub const VERSION: u32 = 1;

/// `P`, the recorded params' form: parsed as read from the YAML, or kept as JSON text
/// when read from the parsed copy (`ParamsValue`).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LockFile<P = ParamsValue> {
    pub version: u32,
    #[serde(default = "BTreeMap::new")]
    pub stages: BTreeMap<String, LockedStage<P>>,
}

impl Default for LockFile {
    fn default() -> Self {
        LockFile {
            version: VERSION,
            stages: BTreeMap::new(),
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LockedStage<P = ParamsValue> {
    pub kind: String,
    pub key: Digest<StageKey>,
    pub code: Digest<Code>,
    /// The build that ran it (the crates the stages link, the compiler). A lock from
    /// before the build joined the key reads with none, and every stage is stale.
    #[serde(default = "no_build")]
    pub build: Digest<Build>,
    pub params: Digest<Params>,
    pub params_value: P,
    pub inputs: Vec<LockedInput>,
    pub outputs: BTreeMap<String, LockedOutput>,
    /// Locks written before timings moved to the run record carry one: accepted so
    /// that such a lock still reads, never written again.
    #[serde(default, rename = "wall_time_s", skip_serializing)]
    #[allow(dead_code)]
    pub legacy_wall_time_s: Option<serde::de::IgnoredAny>,
}

/// A stage's params as the lock records them. Only a stale stage's reasons and a write
/// of the lock read them, so the parsed copy keeps them as JSON text, parsed once when
/// first asked: with a thousand experiments they are most of the lock, and an
/// up-to-date run needs only their digests.
#[derive(Debug, Clone)]
pub enum ParamsValue {
    Parsed(serde_yaml_ng::Value),
    Json {
        text: Box<serde_json::value::RawValue>,
        parsed: std::sync::OnceLock<serde_yaml_ng::Value>,
    },
}

impl ParamsValue {
    pub fn value(&self) -> &serde_yaml_ng::Value {
        match self {
            ParamsValue::Parsed(v) => v,
            // serde_json checked the text when it read the copy, and any JSON is a
            // YAML value: the default is never taken
            ParamsValue::Json { text, parsed } => parsed.get_or_init(|| serde_json::from_str(text.get()).unwrap_or_default()),
        }
    }
}

impl From<serde_yaml_ng::Value> for ParamsValue {
    fn from(v: serde_yaml_ng::Value) -> Self {
        ParamsValue::Parsed(v)
    }
}

impl Serialize for ParamsValue {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        self.value().serialize(serializer)
    }
}

impl<'de> Deserialize<'de> for ParamsValue {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        serde_yaml_ng::Value::deserialize(d).map(ParamsValue::Parsed)
    }
}

fn no_build() -> Digest<Build> {
    Digest::of_bytes(b"no build recorded")
}

impl<P> LockedStage<P> {
    /// The key that follows from the entry's recorded parts, with the input indices
    /// of the stage's current bindings; None when the recorded inputs no longer match
    /// the bindings one to one.
    pub fn key_from_parts(&self, bindings: &[Binding]) -> Option<Digest<StageKey>> {
        if self.inputs.len() != bindings.len() {
            return None;
        }
        let parts = KeyParts {
            kind: &self.kind,
            code: self.code,
            build: self.build,
            params: self.params,
            inputs: self
                .inputs
                .iter()
                .zip(bindings)
                .map(|(i, b)| (i.slot.as_str(), b.index, i.hash))
                .collect(),
            producers: if self.inputs.iter().any(|i| i.producer_key.is_some()) {
                self.inputs.iter().map(|i| i.producer_key).collect()
            } else {
                Vec::new()
            },
        };
        Some(parts.key())
    }
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LockedInput {
    pub slot: String,
    pub source: String,
    pub hash: Digest<Content>,
    /// The key of the stage that produced it, recorded for a stage that shows its
    /// provenance (the report), where it is part of the key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub producer_key: Option<Digest<StageKey>>,
}

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LockedOutput {
    pub hash: Digest<Content>,
    /// Rows of a table; none for a file output.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rows: Option<u64>,
    pub bytes: u64,
    /// A file output's media type (`text/html`, `image/svg+xml`); none for a table,
    /// which is Parquet.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub media_type: Option<String>,
}

impl LockedOutput {
    /// The extension of its object and view: `parquet` for a table.
    pub fn extension(&self) -> &'static str {
        match self.media_type.as_deref().and_then(stages::api::Media::from_media_type) {
            Some(m) => m.extension(),
            None => "parquet",
        }
    }

    pub fn media_type(&self) -> &str {
        self.media_type.as_deref().unwrap_or("application/vnd.apache.parquet")
    }

    /// "1234 rows" for a table, the media type for a file.
    pub fn describe(&self) -> String {
        match self.rows {
            Some(r) => format!("{r} rows"),
            None => self.media_type().to_owned(),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LockError {
    #[error("{0}: {1}")]
    Io(String, std::io::Error),
    #[error("{0}: not a wheelrail lock: {1}")]
    Parse(String, String),
}

/// A JSON copy of the parsed lock beside the artifacts, named by the lock text's hash:
/// with a thousand experiments the YAML takes a quarter of a second to parse, and an
/// up-to-date run should not pay that. Any mismatch reads the YAML, which is the truth.
fn parsed_copy_path(lock_path: &Path) -> std::path::PathBuf {
    lock_path.with_file_name("artifacts").join(".lock-parsed.json")
}

/// Read as `ParsedCopy`, written from a borrow (`ParsedCopyOf`): the same fields.
#[derive(Deserialize)]
struct ParsedCopy {
    lock_blake3: String,
    lock: LockFile<Box<serde_json::value::RawValue>>,
}

impl From<LockFile<Box<serde_json::value::RawValue>>> for LockFile {
    fn from(copy: LockFile<Box<serde_json::value::RawValue>>) -> Self {
        let stages = copy
            .stages
            .into_iter()
            .map(|(name, l)| {
                let stage = LockedStage {
                    kind: l.kind,
                    key: l.key,
                    code: l.code,
                    build: l.build,
                    params: l.params,
                    params_value: ParamsValue::Json {
                        text: l.params_value,
                        parsed: std::sync::OnceLock::new(),
                    },
                    inputs: l.inputs,
                    outputs: l.outputs,
                    legacy_wall_time_s: None,
                };
                (name, stage)
            })
            .collect();
        LockFile {
            version: copy.version,
            stages,
        }
    }
}

#[derive(Serialize)]
struct ParsedCopyOf<'a> {
    lock_blake3: &'a str,
    lock: &'a LockFile,
}

fn text_hash(text: &str) -> String {
    blake3::hash(text.as_bytes()).to_hex().to_string()
}

fn save_parsed_copy(lock_path: &Path, lock_blake3: &str, lock: &LockFile) {
    let copy = ParsedCopyOf { lock_blake3, lock };
    let path = parsed_copy_path(lock_path);
    if path.parent().is_some_and(|d| d.is_dir()) {
        if let Ok(bytes) = serde_json::to_vec(&copy) {
            // a lost copy only costs a YAML parse
            let _ = atomic_write(&path, &bytes);
        }
    }
}

/// The parsed copy, if it is the copy of the lock text with this hash.
fn read_parsed_copy(lock_path: &Path, lock_blake3: &str) -> Option<LockFile> {
    std::fs::read(parsed_copy_path(lock_path))
        .ok()
        .and_then(|b| serde_json::from_slice::<ParsedCopy>(&b).ok())
        .filter(|c| c.lock_blake3 == lock_blake3 && c.lock.version == VERSION)
        .map(|c| c.lock.into())
}

/// As `read`, with the lock's hash from the stat cache where it knows the file: an
/// up-to-date run then reads only the parsed copy, not the YAML as well.
pub fn read_with_stats(path: &Path, stats: &mut crate::store::StatCache) -> Result<LockFile, LockError> {
    match stats.hash_file(path) {
        // the copy is not of this text: the YAML, without looking at the copy again
        Ok((hash, _)) => read_parsed_copy(path, &hash.hex()).map_or_else(|| read_yaml(path, false), Ok),
        Err(_) => read(path),
    }
}

pub fn read(path: &Path) -> Result<LockFile, LockError> {
    read_yaml(path, true)
}

/// The lock from its YAML, or from the parsed copy first when `try_copy`.
fn read_yaml(path: &Path, try_copy: bool) -> Result<LockFile, LockError> {
    match std::fs::read_to_string(path) {
        Ok(text) => {
            let hash = text_hash(&text);
            if let Some(lock) = try_copy.then(|| read_parsed_copy(path, &hash)).flatten() {
                return Ok(lock);
            }
            let lock = parse(&text, &path.display().to_string())?;
            save_parsed_copy(path, &hash, &lock);
            Ok(lock)
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(LockFile::default()),
        Err(e) => Err(LockError::Io(path.display().to_string(), e)),
    }
}

/// A lock from its text (`label` names it in errors: a path, or `REV:pipeline.lock`).
pub fn parse(text: &str, label: &str) -> Result<LockFile, LockError> {
    let lock: LockFile = serde_yaml_ng::from_str(text).map_err(|e| LockError::Parse(label.to_owned(), e.to_string()))?;
    if lock.version != VERSION {
        return Err(LockError::Parse(
            label.to_owned(),
            format!("version {} (this wheelrail reads {VERSION})", lock.version),
        ));
    }
    Ok(lock)
}

/// The lock's text as `write` puts it.
pub fn text(lock: &LockFile) -> Result<String, LockError> {
    let mut text = String::from("# wheelrail pipeline.lock: written by `wheelrail run`; do not edit\n");
    text.push_str(&serde_yaml_ng::to_string(lock).map_err(|e| LockError::Parse("pipeline.lock".into(), e.to_string()))?);
    Ok(text)
}

pub fn write(path: &Path, lock: &LockFile) -> Result<(), LockError> {
    let text = text(lock)?;
    atomic_write(path, text.as_bytes()).map_err(|e| LockError::Io(path.display().to_string(), e))?;
    save_parsed_copy(path, &text_hash(&text), lock);
    Ok(())
}
