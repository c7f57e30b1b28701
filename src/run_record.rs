//! The record of each stage's last execution: its key and wall time. It lives in the
//! store beside the stat cache and is never committed, so that `pipeline.lock` records
//! only what determines results and stays byte-identical when a rerun reproduces them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::digest::{Digest, StageKey};
use crate::store::atomic_write;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StageRun {
    pub key: Digest<StageKey>,
    pub wall_time_s: f64,
}

#[derive(Debug, Default)]
pub struct RunRecord {
    path: PathBuf,
    pub stages: BTreeMap<String, StageRun>,
}

impl RunRecord {
    pub fn path_in(store_root: &Path) -> PathBuf {
        store_root.join(".run-record.json")
    }

    /// The record in `path`; empty when there is none or it cannot be read (it holds
    /// timings only, nothing a result depends on).
    pub fn load(path: PathBuf) -> RunRecord {
        let stages = std::fs::read(&path)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok())
            .unwrap_or_default();
        RunRecord { path, stages }
    }

    /// Records one finished stage and writes the record through (atomically).
    pub fn finished(&mut self, stage: &str, key: Digest<StageKey>, wall_time_s: f64) {
        self.stages.insert(stage.to_owned(), StageRun { key, wall_time_s });
        if let Ok(bytes) = serde_json::to_vec_pretty(&self.stages) {
            // a lost record only loses timings
            let _ = atomic_write(&self.path, &bytes);
        }
    }
}
