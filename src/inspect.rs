//! Read-only commands: `status`, `explain`, `dag`, `show`.

use std::fmt::Write as _;

use polars_core::prelude::*;

use crate::digest::{Content, Digest};
use crate::lock::LockFile;
use crate::pipeline::Pipeline;
use crate::spec::Reference;
use crate::state;
use crate::store::{StatCache, Store};

/// Returns the text and whether every stage is fresh.
pub fn status(p: &Pipeline, lock: &LockFile) -> Result<(String, bool), state::InputError> {
    let store = Store::new(p.project.artifacts());
    let mut stats = StatCache::load(store.root());
    let reports = state::evaluate(p, lock, &store, &mut stats)?;
    stats.save();
    let mut out = String::new();
    let mut all_fresh = true;
    for r in &reports {
        if r.reasons.is_empty() && r.stale_upstream.is_empty() {
            let _ = writeln!(out, "fresh    {}", r.name);
            continue;
        }
        all_fresh = false;
        let mut why: Vec<String> = crate::state::reason_phrases(&r.reasons);
        if !r.stale_upstream.is_empty() {
            why.push(format!("upstream stale: {}", r.stale_upstream.join(", ")));
        }
        let _ = writeln!(out, "stale    {}: {}", r.name, why.join("; "));
    }
    Ok((out, all_fresh))
}

pub fn explain(p: &Pipeline, lock: &LockFile, stage: &str) -> Result<String, String> {
    let s = p.get(stage).ok_or_else(|| format!("no stage `{stage}` in the pipeline"))?;
    let store = Store::new(p.project.artifacts());
    let mut stats = StatCache::load(store.root());
    // upstream hashes as the lock has them: explain compares this stage's own parts
    let mut produced = state::Produced::new();
    for up in &s.upstream {
        if let Some(l) = lock.stages.get(up) {
            produced.insert(up.clone(), state::hashes_of(&l.outputs));
        }
    }
    let now = state::current(p, s, &produced, lock, &mut stats).map_err(|e| e.to_string())?;
    let locked = lock.stages.get(stage);
    let mut out = String::new();
    let mark = |same: bool| if same { "  " } else { "* " };
    let _ = writeln!(out, "stage {stage} (kind {}): {}", s.kind.name, s.kind.doc);
    match (&now, locked) {
        (Some(n), Some(l)) => {
            let _ = writeln!(out, "{}key     {}  (lock {})", mark(n.key == l.key), n.key, l.key);
        }
        (Some(n), None) => {
            let _ = writeln!(out, "* key     {}  (not in the lock: never run)", n.key);
        }
        (None, _) => {
            let _ = writeln!(out, "  key     unknown until upstream runs");
        }
    }
    let same_code = locked.is_some_and(|l| l.code == s.code);
    let _ = writeln!(
        out,
        "{}code    {}{}",
        mark(same_code),
        s.code,
        locked.map(|l| format!("  (lock {})", l.code)).unwrap_or_default()
    );
    let _ = writeln!(out, "          sources {}", s.kind.sources().join(", "));
    let build = crate::digest::this_build();
    let same_build = locked.is_some_and(|l| l.build == build);
    let _ = writeln!(
        out,
        "{}build   {}{}",
        mark(same_build),
        build,
        locked.map(|l| format!("  (lock {})", l.build)).unwrap_or_default()
    );
    let identity = stages::api::build_identity();
    let rustc = identity.rustc.lines().next().unwrap_or("rustc");
    let _ = writeln!(
        out,
        "          {rustc}, {}, {} crates from Cargo.lock",
        identity.target,
        identity.crates.len()
    );
    let _ = writeln!(
        out,
        "          this machine's floating-point arithmetic (the stages' libm and QR): {}",
        &identity.arithmetic[..16]
    );
    let same_params = locked.is_some_and(|l| l.params == s.params_digest);
    let _ = writeln!(
        out,
        "{}params  {}{}",
        mark(same_params),
        s.params_digest,
        locked.map(|l| format!("  (lock {})", l.params)).unwrap_or_default()
    );
    if let Some(l) = locked {
        if !same_params {
            for r in state::reasons(s, now.as_ref(), Some(l), &store, &mut stats) {
                if let state::Reason::Params { changed } = r {
                    for c in changed {
                        let _ = writeln!(out, "          {c}");
                    }
                }
            }
        }
    }
    let _ = writeln!(out, "  inputs");
    if let Some(n) = &now {
        for (i, inp) in n.inputs.iter().enumerate() {
            let old = locked.and_then(|l| l.inputs.get(i)).filter(|o| o.source == inp.source);
            let same = old.is_some_and(|o| o.hash == inp.hash);
            let _ = writeln!(
                out,
                "{}  {:<10} {:<36} {}{}",
                mark(same),
                inp.slot,
                inp.source,
                inp.hash.short(),
                old.map(|o| format!("  (lock {})", o.hash.short()))
                    .unwrap_or_else(|| "  (new)".into())
            );
        }
    }
    if let Some(l) = locked {
        let _ = writeln!(out, "  outputs");
        for (name, o) in &l.outputs {
            let state = match state::output_state(&store, &mut stats, o) {
                state::OutputState::Intact => "intact",
                state::OutputState::Missing => "missing",
                state::OutputState::Corrupt => "CORRUPT",
            };
            let _ = writeln!(out, "    {name:<14} {} {} {} bytes ({state})", o.hash, o.describe(), o.bytes);
        }
        if l.key_from_parts(&s.inputs) != Some(l.key) {
            let _ = writeln!(out, "  note: the lock's key does not follow from its parts");
        }
    }
    stats.save();
    Ok(out)
}

pub fn dag(p: &Pipeline, dot: bool) -> String {
    let mut out = String::new();
    if dot {
        out.push_str("digraph wheelrail {\n  rankdir=LR;\n  node [fontname=\"Helvetica\"];\n");
        for s in &p.stages {
            let _ = writeln!(out, "  \"{}\" [shape=box, label=\"{}\\n({})\"];", s.name, s.name, s.kind.name);
            for b in &s.inputs {
                match &b.reference {
                    Reference::File(f) => {
                        let _ = writeln!(out, "  \"data/{f}\" [shape=note];");
                        let _ = writeln!(out, "  \"data/{f}\" -> \"{}\" [label=\"{}\"];", s.name, b.slot);
                    }
                    Reference::Output { stage, output } => {
                        let _ = writeln!(out, "  \"{stage}\" -> \"{}\" [label=\"{output} -> {}\"];", s.name, b.slot);
                    }
                }
            }
        }
        out.push_str("}\n");
        return out;
    }
    for s in &p.stages {
        let _ = writeln!(out, "{} ({})", s.name, s.kind.name);
        for b in &s.inputs {
            let _ = writeln!(out, "  <- {:<10} {}", b.slot, b.reference);
        }
        let outs: Vec<&str> = s.kind.outputs.iter().map(|o| o.name).collect();
        let _ = writeln!(out, "  -> {}", outs.join(", "));
    }
    out
}

/// Six decimals, or six significant digits where those would print a small value as
/// zero (a constraint violation of 5e-9 m).
fn float_cell(v: f64) -> String {
    if v != 0.0 && v.abs() < 1e-3 {
        format!("{v:.5e}")
    } else {
        format!("{v:.6}")
    }
}

pub fn cell(c: &Column, row: usize) -> String {
    match c.dtype() {
        DataType::Float64 => c
            .f64()
            .ok()
            .and_then(|a| a.get(row))
            .map(float_cell)
            .unwrap_or_else(|| "null".into()),
        DataType::Int64 => c
            .i64()
            .ok()
            .and_then(|a| a.get(row))
            .map(|v| v.to_string())
            .unwrap_or_else(|| "null".into()),
        DataType::Boolean => c
            .bool()
            .ok()
            .and_then(|a| a.get(row))
            .map(|v| v.to_string())
            .unwrap_or_else(|| "null".into()),
        DataType::String => c
            .str()
            .ok()
            .and_then(|a| a.get(row))
            .map(|v| format!("{v:?}"))
            .unwrap_or_else(|| "null".into()),
        other => format!("<{other}>"),
    }
}

/// Schema, units and head of an artifact (`stage.output`) or of a Parquet/CSV file.
pub fn show(p: &Pipeline, lock: &LockFile, what: &str, rows: usize) -> Result<String, String> {
    let mut out = String::new();
    let mut decl_of_output: Option<&stages::api::OutputDecl> = None;
    let store = Store::new(p.project.artifacts());
    // a stage's name alone: every output it recorded, tables and files
    if let Some(l) = lock.stages.get(what) {
        let _ = writeln!(out, "{what} ({}): {} outputs", l.kind, l.outputs.len());
        let _ = writeln!(out, "{:<40} {:<24} {:>10}  file", "output", "rows or media type", "bytes");
        for (name, o) in &l.outputs {
            let path = store.view_path(what, name, o.extension());
            let _ = writeln!(out, "{name:<40} {:<24} {:>10}  {}", o.describe(), o.bytes, p.project.display(&path));
        }
        return Ok(out);
    }
    let frame = if let Ok(Reference::Output { stage, output }) = crate::spec::parse_reference(what) {
        let l = lock
            .stages
            .get(&stage)
            .ok_or_else(|| format!("stage `{stage}` has not run (not in the lock)"))?;
        let o = l
            .outputs
            .get(&output)
            .ok_or_else(|| format!("stage `{stage}` has no output `{output}`"))?;
        if let Some(media_type) = &o.media_type {
            // a file output: what it is, how big, where
            let doc = p.get(&stage).and_then(|s| s.kind.file_decl(&output)).map(|d| d.doc).unwrap_or("");
            let _ = writeln!(out, "{what}: {doc}");
            let _ = writeln!(out, "object     {}", o.hash);
            let _ = writeln!(out, "media type {media_type}");
            let _ = writeln!(out, "size       {} bytes", o.bytes);
            let _ = writeln!(
                out,
                "file       {}",
                p.project.display(&store.object_path_with(&o.hash, o.extension()))
            );
            let _ = writeln!(
                out,
                "view       {}",
                p.project.display(&store.view_path(&stage, &output, o.extension()))
            );
            return Ok(out);
        }
        if let Some(s) = p.get(&stage) {
            if let Some(decl) = s.kind.outputs.iter().find(|d| d.name == output) {
                let _ = writeln!(out, "{what}: {}", decl.doc);
                decl_of_output = Some(decl);
            }
        }
        let _ = writeln!(out, "object {} ({}, {} bytes)", o.hash, o.describe(), o.bytes);
        let _ = writeln!(out, "file   {}", p.project.display(&store.object_path(&o.hash)));
        crate::run::read_object(&store, &o.hash, what).map_err(|e| e.to_string())?
    } else {
        let path = std::path::Path::new(what);
        let bytes = std::fs::read(path).map_err(|e| format!("{what}: {e}"))?;
        let _ = writeln!(out, "file   {what} ({})", Digest::<Content>::of_bytes(&bytes));
        crate::tabular::read(path, what).map_err(|e| e.to_string())?
    };
    let _ = writeln!(out, "{} rows x {} columns", frame.height(), frame.width());
    let _ = writeln!(out, "{:<18} {:<8} {:<6} description", "column", "type", "unit");
    for c in frame.columns() {
        let name = c.name().as_str();
        let doc = decl_of_output.and_then(|d| d.doc_of(name)).unwrap_or("");
        let _ = writeln!(
            out,
            "{name:<18} {:<8} {:<6} {doc}",
            c.dtype().to_string(),
            stages::api::unit_of(name)
        );
    }
    let n = rows.min(frame.height());
    if n > 0 {
        let _ = writeln!(out, "first {n} rows:");
        let header: Vec<String> = frame.columns().iter().map(|c| c.name().to_string()).collect();
        let _ = writeln!(out, "{}", header.join("\t"));
        for r in 0..n {
            let cells: Vec<String> = frame.columns().iter().map(|c| cell(c, r)).collect();
            let _ = writeln!(out, "{}", cells.join("\t"));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_small_value_keeps_its_digits_and_an_ordinary_one_its_decimals() {
        assert_eq!(super::float_cell(5.512e-9), "5.51200e-9");
        assert_eq!(super::float_cell(-2.5e-4), "-2.50000e-4");
        assert_eq!(super::float_cell(0.0), "0.000000");
        assert_eq!(super::float_cell(24.16), "24.160000");
    }
}
