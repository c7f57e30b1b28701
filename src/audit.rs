//! `wheelrail audit`: rehashes every artifact in full (no stat cache), checks that
//! each lock entry's key follows from its parts, that each input produced by another
//! stage has the hash that stage recorded (lineage), that data files still hash as
//! recorded, and that the views point at the recorded objects. `--reproduce` reruns
//! the whole pipeline into a scratch store and compares the bytes.

use std::fmt::Write as _;

use crate::digest::{Content, Digest};
use crate::lock::LockFile;
use crate::pipeline::{Locations, Pipeline};
use crate::progress::Progress;
use crate::spec::Reference;

pub struct AuditReport {
    pub text: String,
    pub problems: usize,
}

pub fn audit(p: &Pipeline, lock: &LockFile) -> AuditReport {
    let store = crate::store::Store::new(p.project.artifacts());
    let mut text = String::new();
    let mut problems = 0usize;
    let mut problem = |text: &mut String, msg: String| {
        problems += 1;
        let _ = writeln!(text, "FAIL  {msg}");
    };
    for s in &p.stages {
        if !lock.stages.contains_key(&s.name) {
            problem(&mut text, format!("{}: not in the lock (never run)", s.name));
        }
    }
    for (name, l) in &lock.stages {
        let Some(s) = p.get(name) else {
            problem(&mut text, format!("{name}: in the lock but not in the pipeline"));
            continue;
        };
        if l.key_from_parts(&s.inputs) != Some(l.key) {
            problem(&mut text, format!("{name}: the lock's key does not follow from its recorded parts"));
        }
        if l.code != s.code {
            problem(&mut text, format!("{name}: stale: code changed since the run"));
        }
        if l.params != s.params_digest {
            problem(&mut text, format!("{name}: stale: params changed since the run"));
        }
        for (inp, b) in l.inputs.iter().zip(&s.inputs) {
            match &b.reference {
                Reference::File(rel) => match std::fs::read(p.data_path(rel)) {
                    Ok(bytes) if Digest::<Content>::of_bytes(&bytes) == inp.hash => {}
                    Ok(_) => problem(&mut text, format!("{name}: input {} changed since the run", inp.source)),
                    Err(e) => problem(&mut text, format!("{name}: input {}: {e}", inp.source)),
                },
                Reference::Output { stage, output } => {
                    if let Some(k) = inp.producer_key {
                        if lock.stages.get(stage).map(|u| u.key) != Some(k) {
                            problem(
                                &mut text,
                                format!(
                                    "{name}: lineage broken: input {} was made by {stage} under key {}, not the lock's",
                                    inp.source,
                                    k.short()
                                ),
                            );
                        }
                    }
                    let recorded = lock.stages.get(stage).and_then(|u| u.outputs.get(output)).map(|o| o.hash);
                    if recorded != Some(inp.hash) {
                        problem(
                            &mut text,
                            format!(
                                "{name}: lineage broken: input {} is {} but {stage} recorded {}",
                                inp.source,
                                inp.hash.short(),
                                recorded.map(|h| h.short()).unwrap_or_else(|| "nothing".into())
                            ),
                        );
                    }
                }
            }
        }
        for (out, o) in &l.outputs {
            let path = store.object_path_with(&o.hash, o.extension());
            match std::fs::read(&path) {
                Ok(bytes) if Digest::<Content>::of_bytes(&bytes) == o.hash && bytes.len() as u64 == o.bytes => {
                    let _ = writeln!(text, "ok    {name}.{out} {}", o.hash.short());
                }
                Ok(_) => problem(
                    &mut text,
                    format!(
                        "{name}.{out}: artifact {} is corrupt (its bytes do not hash to its name)",
                        p.project.display(&path)
                    ),
                ),
                Err(_) => problem(&mut text, format!("{name}.{out}: artifact {} is missing", p.project.display(&path))),
            }
            if store.view_target(name, out, o.extension()).as_deref() != Some(o.hash.hex().as_str()) {
                problem(
                    &mut text,
                    format!(
                        "{name}.{out}: view {} does not point at {}",
                        p.project.display(&store.view_path(name, out, o.extension())),
                        o.hash.short()
                    ),
                );
            }
        }
    }
    // no torn or stray objects: every object's name is its hash
    if let Ok(entries) = std::fs::read_dir(store.root().join("objects")) {
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            let Some((hex, _extension)) = name.split_once('.') else { continue };
            if name.starts_with('.') {
                continue;
            }
            if let Ok(bytes) = std::fs::read(e.path()) {
                if Digest::<Content>::of_bytes(&bytes).hex() != hex {
                    problem(&mut text, format!("object {name} is torn or corrupt"));
                }
            }
        }
    }
    let _ = writeln!(
        text,
        "{}",
        if problems == 0 {
            "audit passed".to_owned()
        } else {
            format!("audit FAILED: {problems} problem(s)")
        }
    );
    AuditReport { text, problems }
}

/// Reruns every stage into a scratch store and compares output bytes with the lock.
pub fn reproduce(loc: &Locations, lock: &LockFile, jobs: usize) -> Result<AuditReport, String> {
    let scratch = std::env::temp_dir().join(format!("wheelrail-reproduce-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&scratch);
    let mut scratch_loc = loc.clone();
    scratch_loc.store = Some(scratch.clone());
    if scratch_loc.data.is_none() {
        // keep the data root the spec names
        let p = crate::pipeline::load(loc).map_err(|e| e.to_string())?;
        scratch_loc.data = Some(p.project.data_root.clone());
    }
    let p = crate::pipeline::load(&scratch_loc).map_err(|e| e.to_string())?;
    let opts = crate::run::Options {
        targets: Vec::new(),
        jobs,
        wait: false,
        force: true,
        force_stages: Default::default(),
        cache: None,
        slurm: None,
    };
    let outcome = crate::run::run(&p, &opts, &Progress::new(true)).map_err(|e| e.to_string())?;
    let mut text = String::new();
    let mut problems = outcome.failures.len();
    for f in &outcome.failures {
        let _ = writeln!(text, "FAIL  {f}");
    }
    let fresh = crate::run::read_lock(&p).map_err(|e| e.to_string())?;
    for (name, l) in &lock.stages {
        for (out, o) in &l.outputs {
            match fresh.stages.get(name).and_then(|f| f.outputs.get(out)) {
                Some(r) if r.hash == o.hash => {
                    let _ = writeln!(text, "same  {name}.{out} {}", o.hash.short());
                }
                Some(r) => {
                    problems += 1;
                    let _ = writeln!(
                        text,
                        "FAIL  {name}.{out}: rerun gives {} where the lock has {}",
                        r.hash.short(),
                        o.hash.short()
                    );
                }
                None => {
                    problems += 1;
                    let _ = writeln!(text, "FAIL  {name}.{out}: not produced by the rerun");
                }
            }
        }
    }
    let _ = std::fs::remove_dir_all(&scratch);
    let _ = writeln!(
        text,
        "{}",
        if problems == 0 {
            "reproduce passed: every artifact re-derived bit for bit".to_owned()
        } else {
            format!("reproduce FAILED: {problems} problem(s)")
        }
    );
    Ok(AuditReport { text, problems })
}
