//! `wheelrail diff [REV_A [REV_B]]`: what moved between two locks. Per stage: added or
//! removed, params changed (old -> new), code changed, outputs whose bytes changed; for
//! the small summary tables a stage declares (`Stage::SUMMARY_OUTPUTS`: Table 6.2, the
//! validation checks, the sensitivities, the calibration's tables) the changed cells
//! with their old and new values and the change. Objects this store lacks come from
//! `--cache`; without them a table is named as changed but not compared.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;

use polars_core::prelude::{Column, DataFrame, DataType};
use serde::Serialize;

use crate::cache::Cache;
use crate::digest::{Content, Digest};
use crate::lock::{LockFile, LockedOutput, LockedStage};
use crate::pipeline::Pipeline;
use crate::store::Store;

/// One side of a comparison: a git revision's lock, or the working tree's.
pub enum Side {
    Rev(String),
    WorkingTree,
}

impl Side {
    fn label(&self) -> String {
        match self {
            Side::Rev(r) => r.clone(),
            Side::WorkingTree => "working tree".into(),
        }
    }

    fn lock(&self, p: &Pipeline) -> Result<LockFile, String> {
        match self {
            Side::Rev(r) => crate::revision::lock_at(&p.project.lock_path(), r),
            Side::WorkingTree => crate::lock::read(&p.project.lock_path()).map_err(|e| e.to_string()),
        }
    }
}

#[derive(Debug, Serialize)]
pub struct Diff {
    pub from: String,
    pub to: String,
    pub stages: Vec<StageDiff>,
}

#[derive(Debug, Serialize)]
pub struct StageDiff {
    pub stage: String,
    /// added, removed or changed
    pub change: &'static str,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub params: Vec<String>,
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    pub code: bool,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub outputs: Vec<OutputDiff>,
}

#[derive(Debug, Serialize)]
pub struct OutputDiff {
    pub output: String,
    pub old: Option<String>,
    pub new: Option<String>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub cells: Vec<CellDiff>,
    /// Why a summary table's cells are not shown (its objects are not here).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

#[derive(Debug, Serialize)]
pub struct CellDiff {
    pub row: String,
    pub column: String,
    pub old: String,
    pub new: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub change: Option<f64>,
}

pub fn diff(p: &Pipeline, a: Side, b: Side, cache: Option<&Cache>) -> Result<Diff, String> {
    let (old, new) = (a.lock(p)?, b.lock(p)?);
    let store = Store::new(p.project.artifacts());
    let names: BTreeSet<&String> = old.stages.keys().chain(new.stages.keys()).collect();
    let mut stages = Vec::new();
    for name in names {
        match (old.stages.get(name), new.stages.get(name)) {
            (Some(_), None) => stages.push(StageDiff {
                stage: name.clone(),
                change: "removed",
                params: Vec::new(),
                code: false,
                outputs: Vec::new(),
            }),
            (None, Some(n)) => stages.push(StageDiff {
                stage: name.clone(),
                change: "added",
                params: Vec::new(),
                code: false,
                outputs: n
                    .outputs
                    .iter()
                    .map(|(o, l)| OutputDiff {
                        output: o.clone(),
                        old: None,
                        new: Some(l.hash.short()),
                        cells: Vec::new(),
                        note: None,
                    })
                    .collect(),
            }),
            (Some(o), Some(n)) => {
                if let Some(d) = stage_diff(p, name, o, n, &store, cache) {
                    stages.push(d);
                }
            }
            (None, None) => {}
        }
    }
    Ok(Diff {
        from: a.label(),
        to: b.label(),
        stages,
    })
}

fn stage_diff(p: &Pipeline, name: &str, o: &LockedStage, n: &LockedStage, store: &Store, cache: Option<&Cache>) -> Option<StageDiff> {
    let params = if o.params == n.params {
        Vec::new()
    } else {
        crate::state::changed_params(o.params_value.value(), n.params_value.value())
    };
    let summary: &[&str] = p.get(name).map(|s| s.kind.summary_outputs).unwrap_or(&[]);
    let mut outputs = Vec::new();
    let outs: BTreeSet<&String> = o.outputs.keys().chain(n.outputs.keys()).collect();
    for out in outs {
        let (a, b) = (o.outputs.get(out), n.outputs.get(out));
        if a.map(|x| x.hash) == b.map(|x| x.hash) {
            continue;
        }
        let mut d = OutputDiff {
            output: out.clone(),
            old: a.map(|x| x.hash.short()),
            new: b.map(|x| x.hash.short()),
            cells: Vec::new(),
            note: None,
        };
        if let (Some(a), Some(b), true) = (a, b, summary.contains(&out.as_str())) {
            match (table(store, cache, a), table(store, cache, b)) {
                (Ok(ta), Ok(tb)) => d.cells = cells(&ta, &tb),
                (Err(e), _) | (_, Err(e)) => d.note = Some(e),
            }
        }
        outputs.push(d);
    }
    let code = o.code != n.code;
    (!params.is_empty() || code || !outputs.is_empty()).then(|| StageDiff {
        stage: name.to_owned(),
        change: "changed",
        params,
        code,
        outputs,
    })
}

/// A table's frame from this store, or fetched from the cache into it.
fn table(store: &Store, cache: Option<&Cache>, o: &LockedOutput) -> Result<DataFrame, String> {
    let path = store.object_path(&o.hash);
    let here = std::fs::read(&path).ok().filter(|b| Digest::<Content>::of_bytes(b) == o.hash);
    let bytes = match here {
        Some(b) => b,
        None => {
            let fetched = match cache {
                Some(c) => c.fetch(o, store).map_err(|e| e.to_string())?,
                None => false,
            };
            if !fetched {
                let whence = if cache.is_some() {
                    "nor in the cache"
                } else {
                    "(pass --cache to fetch it)"
                };
                return Err(format!("object {} is not in this store {whence}", o.hash.short()));
            }
            std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?
        }
    };
    stages::table::read_parquet(bytes).map_err(|e| format!("object {}: {e}", o.hash.short()))
}

fn number(c: &Column, row: usize) -> Option<f64> {
    match c.dtype() {
        DataType::Float64 => c.f64().ok()?.get(row),
        DataType::Float32 => c.f32().ok()?.get(row).map(f64::from),
        DataType::Int64 => c.i64().ok()?.get(row).map(|v| v as f64),
        DataType::Int32 => c.i32().ok()?.get(row).map(f64::from),
        _ => None,
    }
}

/// Row labels: the values of the table's first columns, as few as tell the rows apart
/// in both tables (`experiment=exp1`; `model=reduced, param=friction_coefficient, ...`),
/// else the row numbers.
fn row_labels(a: &DataFrame, b: &DataFrame) -> (Vec<String>, Vec<String>) {
    let label = |t: &DataFrame, names: &[&str], r: usize| -> String {
        names
            .iter()
            .map(|n| {
                let v = t.column(n).map(|c| crate::inspect::cell(c, r)).unwrap_or_default();
                format!("{n}={}", v.trim_matches('"'))
            })
            .collect::<Vec<_>>()
            .join(", ")
    };
    let unique = |v: &[String]| v.iter().collect::<BTreeSet<_>>().len() == v.len();
    let names_a: Vec<&str> = a.columns().iter().map(|c| c.name().as_str()).collect();
    for k in 1..=names_a.len().min(4) {
        let names = &names_a[..k];
        if names.iter().any(|n| b.column(n).is_err()) {
            break;
        }
        let la: Vec<String> = (0..a.height()).map(|r| label(a, names, r)).collect();
        let lb: Vec<String> = (0..b.height()).map(|r| label(b, names, r)).collect();
        if unique(&la) && unique(&lb) {
            return (la, lb);
        }
    }
    let rows = |t: &DataFrame| (0..t.height()).map(|r| format!("row {r}")).collect();
    (rows(a), rows(b))
}

fn cells(a: &DataFrame, b: &DataFrame) -> Vec<CellDiff> {
    let (la, lb) = row_labels(a, b);
    let rows_b: BTreeMap<&String, usize> = lb.iter().enumerate().map(|(i, l)| (l, i)).collect();
    let mut out = Vec::new();
    for (ra, label) in la.iter().enumerate() {
        let Some(&rb) = rows_b.get(label) else {
            out.push(CellDiff {
                row: label.clone(),
                column: "(row)".into(),
                old: "present".into(),
                new: "absent".into(),
                change: None,
            });
            continue;
        };
        for ca in a.columns() {
            let name = ca.name().as_str();
            let Ok(cb) = b.column(name) else { continue };
            let (va, vb) = (crate::inspect::cell(ca, ra), crate::inspect::cell(cb, rb));
            let (na, nb) = (number(ca, ra), number(cb, rb));
            // exact comparison: a result that moved in its last bit moved
            let moved = match (na, nb) {
                (Some(x), Some(y)) => x.to_bits() != y.to_bits(),
                _ => va != vb,
            };
            if moved {
                out.push(CellDiff {
                    row: label.clone(),
                    column: name.to_owned(),
                    old: va,
                    new: vb,
                    change: na.zip(nb).map(|(x, y)| y - x),
                });
            }
        }
    }
    let rows_a: BTreeSet<&String> = la.iter().collect();
    for label in lb.iter().filter(|l| !rows_a.contains(l)) {
        out.push(CellDiff {
            row: label.clone(),
            column: "(row)".into(),
            old: "absent".into(),
            new: "present".into(),
            change: None,
        });
    }
    let columns_a: BTreeSet<&str> = a.columns().iter().map(|c| c.name().as_str()).collect();
    for c in b.columns().iter().filter(|c| !columns_a.contains(c.name().as_str())) {
        out.push(CellDiff {
            row: "(all)".into(),
            column: c.name().to_string(),
            old: "absent".into(),
            new: "present".into(),
            change: None,
        });
    }
    out
}

fn change_text(c: Option<f64>) -> String {
    c.map(|v| format!("{v:+.6}")).unwrap_or_default()
}

impl Diff {
    pub fn text(&self) -> String {
        let mut out = format!("diff {} -> {}\n", self.from, self.to);
        if self.stages.is_empty() {
            out.push_str("no changes\n");
            return out;
        }
        for s in &self.stages {
            let _ = writeln!(out, "{} {}", s.change, s.stage);
            if s.code {
                let _ = writeln!(out, "  code changed");
            }
            for p in &s.params {
                let _ = writeln!(out, "  param {p}");
            }
            for o in &s.outputs {
                let _ = writeln!(
                    out,
                    "  output {}: {} -> {}",
                    o.output,
                    o.old.as_deref().unwrap_or("none"),
                    o.new.as_deref().unwrap_or("none")
                );
                if let Some(n) = &o.note {
                    let _ = writeln!(out, "    ({n})");
                }
                for c in &o.cells {
                    let _ = writeln!(
                        out,
                        "    {} / {}: {} -> {} {}",
                        c.row,
                        c.column,
                        c.old,
                        c.new,
                        change_text(c.change)
                    );
                }
            }
        }
        out
    }

    pub fn markdown(&self) -> String {
        let mut out = format!("## wheelrail diff: {} → {}\n\n", self.from, self.to);
        if self.stages.is_empty() {
            out.push_str("No changes.\n");
            return out;
        }
        out.push_str("| stage | change | params | outputs changed |\n|---|---|---|---|\n");
        for s in &self.stages {
            let mut params = s.params.join("; ");
            if s.code {
                params = if params.is_empty() {
                    "code changed".into()
                } else {
                    format!("code changed; {params}")
                };
            }
            let outputs: Vec<&str> = s.outputs.iter().map(|o| o.output.as_str()).collect();
            let _ = writeln!(out, "| `{}` | {} | {} | {} |", s.stage, s.change, md(&params), outputs.join(", "));
        }
        for s in &self.stages {
            for o in s.outputs.iter().filter(|o| !o.cells.is_empty() || o.note.is_some()) {
                let _ = writeln!(out, "\n### `{}.{}`\n", s.stage, o.output);
                if let Some(n) = &o.note {
                    let _ = writeln!(out, "_{n}_\n");
                    continue;
                }
                out.push_str("| row | column | old | new | change |\n|---|---|---:|---:|---:|\n");
                for c in &o.cells {
                    let _ = writeln!(
                        out,
                        "| {} | `{}` | {} | {} | {} |",
                        md(&c.row),
                        c.column,
                        md(&c.old),
                        md(&c.new),
                        change_text(c.change)
                    );
                }
            }
        }
        out
    }
}

fn md(s: &str) -> String {
    s.replace('|', "\\|")
}
