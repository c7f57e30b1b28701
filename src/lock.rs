//! `pipeline.lock`: per stage instance, the key and its parts, the inputs with their
//! hashes, the outputs with hash, rows and bytes. YAML, committed, so a change of
//! results shows in review; nothing in it varies between runs that give the same
//! results (timings go to the untracked run record, `run_record.rs`). Written whole through a temp file, fsync
//! and rename: a crash leaves the old lock or the new one.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::digest::{Code, Content, Digest, Params, StageKey};
use crate::key::KeyParts;
use crate::pipeline::Binding;
use crate::store::atomic_write;

pub const VERSION: u32 = 1;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LockFile {
    pub version: u32,
    #[serde(default)]
    pub stages: BTreeMap<String, LockedStage>,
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
pub struct LockedStage {
    pub kind: String,
    pub key: Digest<StageKey>,
    pub code: Digest<Code>,
    pub params: Digest<Params>,
    pub params_value: serde_yaml_ng::Value,
    pub inputs: Vec<LockedInput>,
    pub outputs: BTreeMap<String, LockedOutput>,
    /// Locks written before timings moved to the run record carry one: accepted so
    /// that such a lock still reads, never written again.
    #[serde(default, rename = "wall_time_s", skip_serializing)]
    #[allow(dead_code)]
    pub legacy_wall_time_s: Option<serde::de::IgnoredAny>,
}

impl LockedStage {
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
    lock: LockFile,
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

pub fn read(path: &Path) -> Result<LockFile, LockError> {
    match std::fs::read_to_string(path) {
        Ok(text) => {
            let hash = text_hash(&text);
            if let Some(copy) = std::fs::read(parsed_copy_path(path))
                .ok()
                .and_then(|b| serde_json::from_slice::<ParsedCopy>(&b).ok())
                .filter(|c| c.lock_blake3 == hash && c.lock.version == VERSION)
            {
                return Ok(copy.lock);
            }
            let lock: LockFile = serde_yaml_ng::from_str(&text).map_err(|e| LockError::Parse(path.display().to_string(), e.to_string()))?;
            if lock.version != VERSION {
                return Err(LockError::Parse(
                    path.display().to_string(),
                    format!("version {} (this wheelrail reads {VERSION})", lock.version),
                ));
            }
            save_parsed_copy(path, &hash, &lock);
            Ok(lock)
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(LockFile::default()),
        Err(e) => Err(LockError::Io(path.display().to_string(), e)),
    }
}

pub fn write(path: &Path, lock: &LockFile) -> Result<(), LockError> {
    let mut text = String::from("# wheelrail pipeline.lock: written by `wheelrail run`; do not edit\n");
    text.push_str(&serde_yaml_ng::to_string(lock).map_err(|e| LockError::Parse(path.display().to_string(), e.to_string()))?);
    atomic_write(path, text.as_bytes()).map_err(|e| LockError::Io(path.display().to_string(), e))?;
    save_parsed_copy(path, &text_hash(&text), lock);
    Ok(())
}
