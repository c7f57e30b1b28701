//! Whether each stage is fresh, and if not, which part of its key changed. Shared by
//! `run` (what to execute), `status` and `explain`.

use std::collections::BTreeMap;

use crate::digest::{Content, Digest, StageKey};
use crate::key::KeyParts;
use crate::lock::{LockFile, LockedInput, LockedOutput, LockedStage};
use crate::pipeline::{Instance, Pipeline};
use crate::spec::Reference;
use crate::store::{StatCache, Store};
use crate::tabular::TabularError;

/// Why a stage must run.
#[derive(Debug, Clone, PartialEq)]
pub enum Reason {
    NeverRun,
    Kind { old: String },
    Code,
    Build,
    Params { changed: Vec<String> },
    Input { slot: String, source: String },
    InputsRewired,
    OutputMissing(String),
    OutputCorrupt(String),
}

/// The reasons as a user reads them: a stage's missing (or corrupt) outputs counted
/// in one phrase where there are several ("55 outputs missing from the store"), the
/// rest each in its own words, in their order.
pub fn reason_phrases(reasons: &[Reason]) -> Vec<String> {
    let missing = reasons.iter().filter(|r| matches!(r, Reason::OutputMissing(_))).count();
    let corrupt = reasons.iter().filter(|r| matches!(r, Reason::OutputCorrupt(_))).count();
    let mut out = Vec::new();
    let (mut said_missing, mut said_corrupt) = (false, false);
    for r in reasons {
        match r {
            Reason::OutputMissing(_) if missing > 1 => {
                if !said_missing {
                    out.push(format!("{missing} outputs missing from the store"));
                    said_missing = true;
                }
            }
            Reason::OutputCorrupt(_) if corrupt > 1 => {
                if !said_corrupt {
                    out.push(format!("{corrupt} outputs corrupt in the store (bytes do not match the lock)"));
                    said_corrupt = true;
                }
            }
            other => out.push(other.to_string()),
        }
    }
    out
}

impl std::fmt::Display for Reason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Reason::NeverRun => write!(f, "never run"),
            Reason::Kind { old } => write!(f, "stage kind changed (was {old})"),
            Reason::Code => write!(f, "code changed"),
            Reason::Build => write!(
                f,
                "another build (locked crates, compiler or floating-point arithmetic; `explain` shows it)"
            ),
            Reason::Params { changed } => write!(f, "params changed: {}", changed.join(", ")),
            Reason::Input { slot, source } => write!(f, "input `{slot}` changed: {source}"),
            Reason::InputsRewired => write!(f, "inputs rewired"),
            Reason::OutputMissing(o) => write!(f, "output `{o}` missing from the store"),
            Reason::OutputCorrupt(o) => write!(f, "output `{o}` corrupt in the store (bytes do not match the lock)"),
        }
    }
}

/// The key parts of a stage as they are now.
pub struct Current {
    pub key: Digest<StageKey>,
    pub inputs: Vec<LockedInput>,
}

/// Hashes of outputs already known: from the lock for fresh stages, from the run
/// for executed ones.
pub type Produced = BTreeMap<String, BTreeMap<String, Digest<Content>>>;

/// The hashes of a stage's outputs, by name, as `Produced` keeps them.
pub fn hashes_of(outputs: &BTreeMap<String, LockedOutput>) -> BTreeMap<String, Digest<Content>> {
    outputs.iter().map(|(n, o)| (n.clone(), o.hash)).collect()
}

#[derive(Debug, thiserror::Error)]
pub enum InputError {
    #[error("stage `{stage}`, input `{slot}`: {error}")]
    File { stage: String, slot: String, error: TabularError },
}

/// `lock` gives the producers' keys of a stage that shows its provenance.
pub fn current(
    p: &Pipeline,
    s: &Instance,
    produced: &Produced,
    lock: &LockFile,
    stats: &mut StatCache,
) -> Result<Option<Current>, InputError> {
    current_with(p, s, produced, lock, stats, true)
}

/// `current` for a partial run (`run`): a producer that is not in the lock (itself a
/// partial run) has no key to show, and the stage runs without it.
pub fn current_partial(
    p: &Pipeline,
    s: &Instance,
    produced: &Produced,
    lock: &LockFile,
    stats: &mut StatCache,
) -> Result<Option<Current>, InputError> {
    current_with(p, s, produced, lock, stats, false)
}

fn current_with(
    p: &Pipeline,
    s: &Instance,
    produced: &Produced,
    lock: &LockFile,
    stats: &mut StatCache,
    producers_locked: bool,
) -> Result<Option<Current>, InputError> {
    let mut inputs = Vec::with_capacity(s.inputs.len());
    for b in &s.inputs {
        let hash = match &b.reference {
            Reference::File(rel) => {
                let path = p.data_path(rel);
                let label = b.reference.to_string();
                match stats.hash_file(&path) {
                    Ok((h, _)) => h,
                    Err(e) => {
                        let error = if e.kind() == std::io::ErrorKind::NotFound {
                            TabularError::Missing {
                                file: format!("{label} ({})", path.display()),
                            }
                        } else {
                            TabularError::Read {
                                file: label,
                                message: e.to_string(),
                            }
                        };
                        return Err(InputError::File {
                            stage: s.name.clone(),
                            slot: b.slot.clone(),
                            error,
                        });
                    }
                }
            }
            Reference::Output { stage, output } => match produced.get(stage).and_then(|o| o.get(output)) {
                Some(h) => *h,
                None => return Ok(None),
            },
        };
        let producer_key = match &b.reference {
            Reference::Output { stage, .. } if s.kind.provenance => match lock.stages.get(stage) {
                Some(l) => Some(l.key),
                None if producers_locked => return Ok(None),
                None => None,
            },
            _ => None,
        };
        inputs.push(LockedInput {
            slot: b.slot.clone(),
            source: b.reference.to_string(),
            hash,
            producer_key,
        });
    }
    let parts = KeyParts {
        kind: s.kind.name,
        code: s.code,
        build: crate::digest::this_build(),
        params: s.params_digest,
        inputs: inputs
            .iter()
            .zip(&s.inputs)
            .map(|(i, b)| (b.slot.as_str(), b.index, i.hash))
            .collect(),
        producers: if s.kind.provenance {
            inputs.iter().map(|i| i.producer_key).collect()
        } else {
            Vec::new()
        },
    };
    Ok(Some(Current { key: parts.key(), inputs }))
}

/// Reasons a stage with current parts `now` differs from its lock entry (empty when
/// fresh). Outputs are checked against the store through the stat cache.
pub fn reasons(s: &Instance, now: Option<&Current>, locked: Option<&LockedStage>, store: &Store, stats: &mut StatCache) -> Vec<Reason> {
    let Some(l) = locked else { return vec![Reason::NeverRun] };
    let mut out = Vec::new();
    if l.kind != s.kind.name {
        out.push(Reason::Kind { old: l.kind.clone() });
    }
    if l.code != s.code {
        out.push(Reason::Code);
    }
    if l.build != crate::digest::this_build() {
        out.push(Reason::Build);
    }
    if l.params != s.params_digest {
        out.push(Reason::Params {
            changed: match s.params() {
                Ok(now) => changed_params(l.params_value.value(), now),
                Err(_) => vec!["(all)".into()],
            },
        });
    }
    if let Some(now) = now {
        if now.inputs.len() != l.inputs.len()
            || now
                .inputs
                .iter()
                .zip(&l.inputs)
                .any(|(a, b)| a.slot != b.slot || a.source != b.source)
        {
            out.push(Reason::InputsRewired);
        } else {
            for (a, b) in now.inputs.iter().zip(&l.inputs) {
                if a.hash != b.hash || a.producer_key != b.producer_key {
                    out.push(Reason::Input {
                        slot: a.slot.clone(),
                        source: a.source.clone(),
                    });
                }
            }
        }
        if out.is_empty() && now.key != l.key {
            out.push(Reason::InputsRewired);
        }
    }
    let declared_files = s.kind.files.iter().filter(|d| !d.is_family()).map(|d| d.name);
    for name in s.kind.outputs.iter().map(|d| d.name).chain(declared_files) {
        if !l.outputs.contains_key(name) {
            out.push(Reason::OutputMissing(name.to_owned()));
        }
    }
    // every recorded output, a family's members included, must be intact
    for (name, o) in &l.outputs {
        match output_state(store, stats, o) {
            OutputState::Intact => {}
            OutputState::Missing => out.push(Reason::OutputMissing(name.clone())),
            OutputState::Corrupt => out.push(Reason::OutputCorrupt(name.clone())),
        }
    }
    out
}

pub enum OutputState {
    Intact,
    Missing,
    Corrupt,
}

pub fn output_state(store: &Store, stats: &mut StatCache, o: &LockedOutput) -> OutputState {
    match stats.hash_file(&store.object_path_with(&o.hash, o.extension())) {
        Ok((h, _)) if h == o.hash => OutputState::Intact,
        Ok(_) => OutputState::Corrupt,
        Err(_) => OutputState::Missing,
    }
}

pub fn changed_params(old: &serde_yaml_ng::Value, new: &serde_yaml_ng::Value) -> Vec<String> {
    if old.as_mapping().is_none() || new.as_mapping().is_none() {
        return vec!["(all)".into()];
    }
    let mut changed = Vec::new();
    changed_under("", old, new, &mut changed);
    changed
}

/// The changed leaves of two params mappings, by dotted path (`vehicle.friction_coefficient
/// 0.3 -> 0.35`): a nested mapping is walked, anything else compared whole.
fn changed_under(prefix: &str, old: &serde_yaml_ng::Value, new: &serde_yaml_ng::Value, out: &mut Vec<String>) {
    let inline = |x: &serde_yaml_ng::Value| match x {
        serde_yaml_ng::Value::Mapping(_) | serde_yaml_ng::Value::Sequence(_) => serde_json::to_string(x).unwrap_or_default(),
        _ => serde_yaml_ng::to_string(x).unwrap_or_default().trim().to_owned(),
    };
    let (Some(o), Some(n)) = (old.as_mapping(), new.as_mapping()) else {
        if old != new {
            out.push(format!("{prefix} {} -> {}", inline(old), inline(new)));
        }
        return;
    };
    let path = |k: &serde_yaml_ng::Value| {
        let k = k.as_str().unwrap_or("?");
        if prefix.is_empty() {
            k.to_owned()
        } else {
            format!("{prefix}.{k}")
        }
    };
    for (k, v) in n {
        match o.get(k) {
            Some(was) => changed_under(&path(k), was, v, out),
            None => out.push(format!("{} unset -> {}", path(k), inline(v))),
        }
    }
    out.extend(
        o.iter()
            .filter(|(k, _)| !n.contains_key(*k))
            .map(|(k, _)| format!("{} removed", path(k))),
    );
}

/// Freshness of every stage of the pipeline, in pipeline order, for `status`.
pub struct Report {
    pub name: String,
    pub reasons: Vec<Reason>,
    /// Upstream stages that are not fresh (their outputs may change).
    pub stale_upstream: Vec<String>,
}

pub fn evaluate(p: &Pipeline, lock: &LockFile, store: &Store, stats: &mut StatCache) -> Result<Vec<Report>, InputError> {
    let mut produced = Produced::new();
    let mut fresh: BTreeMap<String, bool> = BTreeMap::new();
    let mut out = Vec::new();
    for s in &p.stages {
        let locked = lock.stages.get(&s.name);
        let stale_upstream: Vec<String> = s
            .upstream
            .iter()
            .filter(|u| !fresh.get(*u).copied().unwrap_or(false))
            .cloned()
            .collect();
        let now = current(p, s, &produced, lock, stats)?;
        let reasons = reasons(s, now.as_ref(), locked, store, stats);
        let is_fresh = reasons.is_empty() && stale_upstream.is_empty();
        if let (true, Some(l)) = (is_fresh, locked) {
            produced.insert(s.name.clone(), hashes_of(&l.outputs));
        }
        fresh.insert(s.name.clone(), is_fresh);
        out.push(Report {
            name: s.name.clone(),
            reasons,
            stale_upstream,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn many_missing_outputs_read_as_one_count_and_a_single_one_by_name() {
        let mut reasons = vec![Reason::Code];
        reasons.extend((0..55).map(|i| Reason::OutputMissing(format!("figure_{i}"))));
        reasons.push(Reason::InputsRewired);
        assert_eq!(
            reason_phrases(&reasons),
            ["code changed", "55 outputs missing from the store", "inputs rewired"]
        );
        let one = [Reason::OutputMissing("page".into())];
        assert_eq!(reason_phrases(&one), ["output `page` missing from the store"]);
    }
}
