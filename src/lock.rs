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
/// when read from the parsed copy (`ParamsValue`); where they are in the copy, in the
/// copy's header (`ParamsAt`).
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
/// of the lock read them, so the parsed copy keeps them as JSON text in a section of its
/// own, parsed once when first asked: with a thousand experiments they are most of the
/// lock, and an up-to-date run needs only their digests.
#[derive(Clone)]
pub enum ParamsValue {
    Parsed(serde_yaml_ng::Value),
    Deferred {
        /// The whole parsed copy as read; `range` is this stage's JSON text in it.
        copy: std::sync::Arc<Vec<u8>>,
        range: std::ops::Range<usize>,
        parsed: std::sync::OnceLock<serde_yaml_ng::Value>,
    },
}

impl ParamsValue {
    pub fn value(&self) -> &serde_yaml_ng::Value {
        match self {
            ParamsValue::Parsed(v) => v,
            // serde_json wrote the text, and the copy's params hash vouched for it when
            // it was read (`read_parsed_copy`): the default is never taken
            ParamsValue::Deferred { copy, range, parsed } => {
                parsed.get_or_init(|| serde_json::from_slice(&copy[range.clone()]).unwrap_or_default())
            }
        }
    }

    /// The params as JSON text, appended to `out`: deferred text as it is, without
    /// parsing it.
    fn write_json(&self, out: &mut Vec<u8>) -> serde_json::Result<()> {
        match self {
            ParamsValue::Deferred { copy, range, .. } => {
                out.extend_from_slice(&copy[range.clone()]);
                Ok(())
            }
            ParamsValue::Parsed(v) => serde_json::to_writer(out, v),
        }
    }
}

impl std::fmt::Debug for ParamsValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.value().fmt(f)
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
/// up-to-date run should not pay that. The params are out of its JSON document, in a
/// section after it that only a stale stage's reasons read: scanning them was most of
/// reading the copy. Any mismatch reads the YAML, which is the truth.
fn parsed_copy_path(lock_path: &Path) -> std::path::PathBuf {
    lock_path.with_file_name("artifacts").join(".lock-parsed.json")
}

/// Where a stage's params are in the parsed copy's params section: `[start, length]`
/// in bytes from the section's start.
type ParamsAt = [usize; 2];

/// The parsed copy's header, one JSON document; a newline and the params section (each
/// stage's params as JSON text, one after another) follow it. Read as `ParsedCopy`,
/// written from a borrow (`ParsedCopyOf`): the same fields.
#[derive(Deserialize)]
struct ParsedCopy {
    lock_blake3: String,
    /// The hash of the params section, so that a damaged section is never read as params.
    params_blake3: String,
    lock: LockFile<ParamsAt>,
}

#[derive(Serialize)]
struct ParsedCopyOf<'a> {
    lock_blake3: &'a str,
    params_blake3: &'a str,
    lock: &'a LockFile<ParamsAt>,
}

fn text_hash(text: &str) -> String {
    blake3::hash(text.as_bytes()).to_hex().to_string()
}

/// The parsed copy's bytes: its header, a newline and the params section.
fn parsed_copy_bytes(lock_blake3: &str, lock: &LockFile) -> serde_json::Result<Vec<u8>> {
    let mut section = Vec::new();
    let mut stages = BTreeMap::new();
    for (name, l) in &lock.stages {
        let start = section.len();
        l.params_value.write_json(&mut section)?;
        let stage = LockedStage {
            kind: l.kind.clone(),
            key: l.key,
            code: l.code,
            build: l.build,
            params: l.params,
            params_value: [start, section.len() - start],
            inputs: l.inputs.clone(),
            outputs: l.outputs.clone(),
            legacy_wall_time_s: None,
        };
        stages.insert(name.clone(), stage);
    }
    let params_blake3 = blake3::hash(&section).to_hex();
    let header = ParsedCopyOf {
        lock_blake3,
        params_blake3: params_blake3.as_str(),
        lock: &LockFile {
            version: lock.version,
            stages,
        },
    };
    let mut bytes = serde_json::to_vec(&header)?;
    bytes.push(b'\n');
    bytes.extend_from_slice(&section);
    Ok(bytes)
}

fn save_parsed_copy(lock_path: &Path, lock_blake3: &str, lock: &LockFile) {
    let path = parsed_copy_path(lock_path);
    if path.parent().is_some_and(|d| d.is_dir()) {
        if let Ok(bytes) = parsed_copy_bytes(lock_blake3, lock) {
            // a lost copy only costs a YAML parse
            let _ = atomic_write(&path, &bytes);
        }
    }
}

/// The parsed copy, if it is the copy of the lock text with this hash and its params
/// section is whole; None sends the caller to the YAML.
fn read_parsed_copy(lock_path: &Path, lock_blake3: &str) -> Option<LockFile> {
    let bytes = std::fs::read(parsed_copy_path(lock_path)).ok()?;
    let (copy, section_start) = {
        let mut documents = serde_json::Deserializer::from_slice(&bytes).into_iter::<ParsedCopy>();
        let copy = documents.next()?.ok()?;
        let end = documents.byte_offset();
        (bytes.get(end) == Some(&b'\n')).then_some((copy, end + 1))?
    };
    let section = &bytes[section_start..];
    if copy.lock_blake3 != lock_blake3 || copy.lock.version != VERSION || blake3::hash(section).to_hex().as_str() != copy.params_blake3 {
        return None;
    }
    let section_len = section.len();
    let bytes = std::sync::Arc::new(bytes);
    let mut stages = BTreeMap::new();
    for (name, l) in copy.lock.stages {
        let [start, len] = l.params_value;
        let end = start.checked_add(len).filter(|&e| e <= section_len)?;
        let stage = LockedStage {
            kind: l.kind,
            key: l.key,
            code: l.code,
            build: l.build,
            params: l.params,
            params_value: ParamsValue::Deferred {
                copy: bytes.clone(),
                range: section_start + start..section_start + end,
                parsed: std::sync::OnceLock::new(),
            },
            inputs: l.inputs,
            outputs: l.outputs,
            legacy_wall_time_s: None,
        };
        stages.insert(name, stage);
    }
    Some(LockFile {
        version: copy.lock.version,
        stages,
    })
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

#[cfg(test)]
mod tests {
    use super::*;

    fn lock_with_two_stages() -> LockFile {
        let text = r#"version: 1
stages:
  simulation@exp1:
    kind: simulation
    key: blake3:1111111111111111111111111111111111111111111111111111111111111111
    code: blake3:2222222222222222222222222222222222222222222222222222222222222222
    build: blake3:3333333333333333333333333333333333333333333333333333333333333333
    params: blake3:4444444444444444444444444444444444444444444444444444444444444444
    params_value:
      experiment: {id: exp1, mean_speed_m_s: 2.5, note: "a \"quoted\" word"}
      max_step_s: 0.005
    inputs:
    - slot: run
      source: track_run@exp1.motion
      hash: blake3:5555555555555555555555555555555555555555555555555555555555555555
    outputs:
      forces:
        hash: blake3:6666666666666666666666666666666666666666666666666666666666666666
        rows: 1200
        bytes: 40000
  report:
    kind: report
    key: blake3:7777777777777777777777777777777777777777777777777777777777777777
    code: blake3:8888888888888888888888888888888888888888888888888888888888888888
    build: blake3:9999999999999999999999999999999999999999999999999999999999999999
    params: blake3:aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa
    params_value: {title: Chapter 6}
    inputs: []
    outputs:
      page:
        hash: blake3:bbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbbb
        bytes: 900
        media_type: text/html
"#;
        parse(text, "test").unwrap()
    }

    #[test]
    fn the_parsed_copy_reads_back_as_the_lock_and_a_damaged_copy_is_not_read() {
        let dir = std::env::temp_dir().join(format!("wheelrail-lock-copy-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("artifacts")).unwrap();
        let lock_path = dir.join("pipeline.lock");
        let lock = lock_with_two_stages();
        write(&lock_path, &lock).unwrap();
        let hash = text_hash(&std::fs::read_to_string(&lock_path).unwrap());
        let copy = read_parsed_copy(&lock_path, &hash).expect("the copy of the lock just written");
        assert!(copy.stages.values().all(|l| matches!(l.params_value, ParamsValue::Deferred { .. })));
        // the same lock, params included, down to the text it writes
        assert_eq!(text(&copy).unwrap(), text(&lock).unwrap());
        assert_eq!(
            copy.stages["simulation@exp1"].params_value.value()["experiment"]["note"].as_str(),
            Some("a \"quoted\" word")
        );
        // a copy written from a copy (deferred params passed through) is the same bytes
        let bytes = std::fs::read(parsed_copy_path(&lock_path)).unwrap();
        assert_eq!(parsed_copy_bytes(&hash, &copy).unwrap(), bytes);
        // another lock text's copy is not this one's
        assert!(read_parsed_copy(&lock_path, &text_hash("another lock")).is_none());
        // one byte of the params section changed: the section's hash refuses it
        let mut damaged = bytes.clone();
        let at = damaged.len() - 3;
        damaged[at] ^= 1;
        std::fs::write(parsed_copy_path(&lock_path), &damaged).unwrap();
        assert!(read_parsed_copy(&lock_path, &hash).is_none());
        // and `read` then takes the YAML, and writes the copy again
        assert_eq!(text(&read(&lock_path).unwrap()).unwrap(), text(&lock).unwrap());
        assert_eq!(std::fs::read(parsed_copy_path(&lock_path)).unwrap(), bytes);
        // a copy cut short, in its section or after its header
        std::fs::write(parsed_copy_path(&lock_path), &bytes[..bytes.len() / 2]).unwrap();
        assert!(read_parsed_copy(&lock_path, &hash).is_none());
        let header_end = bytes.iter().position(|&b| b == b'\n').unwrap();
        std::fs::write(parsed_copy_path(&lock_path), &bytes[..header_end]).unwrap();
        assert!(read_parsed_copy(&lock_path, &hash).is_none());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
