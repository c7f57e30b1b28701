//! `wheelrail merge-lock BASE OURS THEIRS`: git's merge driver for `pipeline.lock`
//! (README, "Branches"). Two branches that each ran new experiments changed different
//! stages of the lock; a text merge of the YAML conflicts where their entries sit side
//! by side. This merges stage by stage: a stage only one side changed takes that side;
//! a stage both changed the same way takes it; a stage both changed differently (an
//! aggregate such as the summary, which saw each branch's experiments) keeps ours, whose
//! key no longer matches the merged pipeline, so the next `wheelrail run` recomputes it.
//! The lock is a record of results checked by key, never a source of them: a merged
//! entry can only be fresh if its key is the merged pipeline's.

use std::collections::BTreeSet;
use std::path::Path;

use crate::lock::{self, LockFile, LockedStage};

pub struct Merged {
    pub lock: LockFile,
    /// Stages both sides changed differently: ours kept, to be recomputed.
    pub both_changed: Vec<String>,
}

fn same(a: Option<&LockedStage>, b: Option<&LockedStage>) -> bool {
    match (a, b) {
        (None, None) => true,
        (Some(x), Some(y)) => serde_json::to_value(x).ok() == serde_json::to_value(y).ok(),
        _ => false,
    }
}

pub fn merge(base: &LockFile, ours: &LockFile, theirs: &LockFile) -> Merged {
    let names: BTreeSet<&String> = base.stages.keys().chain(ours.stages.keys()).chain(theirs.stages.keys()).collect();
    let mut merged = Merged {
        lock: LockFile::default(),
        both_changed: Vec::new(),
    };
    for name in names {
        let (b, o, t) = (base.stages.get(name), ours.stages.get(name), theirs.stages.get(name));
        let pick = if same(o, t) || same(b, t) {
            o
        } else if same(b, o) {
            t
        } else {
            merged.both_changed.push(name.clone());
            o.or(t)
        };
        if let Some(entry) = pick {
            merged.lock.stages.insert(name.clone(), entry.clone());
        }
    }
    merged
}

/// Reads the three versions git hands the driver and writes the merge over OURS.
pub fn merge_files(base: &Path, ours: &Path, theirs: &Path) -> Result<Merged, lock::LockError> {
    let read = |p: &Path| -> Result<LockFile, lock::LockError> {
        let text = std::fs::read_to_string(p).map_err(|e| lock::LockError::Io(p.display().to_string(), e))?;
        if text.trim().is_empty() {
            return Ok(LockFile::default());
        }
        lock::parse(&text, &p.display().to_string())
    };
    let merged = merge(&read(base)?, &read(ours)?, &read(theirs)?);
    let text = lock::text(&merged.lock)?;
    crate::store::atomic_write(ours, text.as_bytes()).map_err(|e| lock::LockError::Io(ours.display().to_string(), e))?;
    Ok(merged)
}
