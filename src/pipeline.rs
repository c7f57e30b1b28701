//! Second stage of loading: the raw spec resolved against the registry into stage
//! instances with typed params, input bindings and a DAG in topological order. Also
//! where the project's paths are decided (data root, store, lock).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use petgraph::graphmap::DiGraphMap;

use crate::canon;
use crate::digest::{Code, Digest, Params};
use crate::params_memo::ParamsMemo;
use crate::registry::{self, StageKind};
use crate::spec::{self, Reference, SpecError};

/// Where things live.
#[derive(Debug, Clone)]
pub struct Project {
    pub root: PathBuf,
    pub data_root: PathBuf,
    /// Directory holding `artifacts/` and `pipeline.lock`.
    pub store_root: PathBuf,
}

impl Project {
    pub fn artifacts(&self) -> PathBuf {
        self.store_root.join("artifacts")
    }
    pub fn lock_path(&self) -> PathBuf {
        self.store_root.join("pipeline.lock")
    }
    /// A path for messages: relative to the project root when inside it.
    pub fn display(&self, p: &Path) -> String {
        p.strip_prefix(&self.root).unwrap_or(p).display().to_string()
    }
}

#[derive(Debug, Clone)]
pub struct Binding {
    pub slot: String,
    pub index: usize,
    pub reference: Reference,
}

#[derive(Clone)]
pub struct Instance {
    pub name: String,
    pub kind: StageKind,
    /// The params as the spec writes them (a fan-out's with its experiment entry).
    written_params: serde_yaml_ng::Value,
    /// Their canonical form (`params()`), made on first use where the digest came from
    /// the memo (params_memo.rs).
    canonical_params: std::sync::OnceLock<serde_yaml_ng::Value>,
    /// Digest of the canonical form: the params part of the key.
    pub params_digest: Digest<Params>,
    pub code: Digest<Code>,
    pub inputs: Vec<Binding>,
    /// Stages whose outputs this one reads, sorted.
    pub upstream: Vec<String>,
    /// What its SLURM job asks for.
    pub resources: spec::Resources,
}

pub struct Pipeline {
    pub project: Project,
    /// Stage instances in a topological order (ties broken by file order).
    pub stages: Vec<Instance>,
    /// The canonical params' digests, saved at load where the store exists and by a
    /// run that made a new one.
    pub params_memo: ParamsMemo,
}

/// How the CLI asked to locate the project.
#[derive(Debug, Clone, Default)]
pub struct Locations {
    pub root: PathBuf,
    pub data: Option<PathBuf>,
    pub store: Option<PathBuf>,
}

fn absolute(base: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.join(p)
    }
}

pub fn load(loc: &Locations) -> Result<Pipeline, SpecError> {
    let root = loc.root.clone();
    let spec_path = root.join("pipeline.yaml");
    let file = "pipeline.yaml".to_owned();
    let text = std::fs::read_to_string(&spec_path).map_err(|e| SpecError::Pipeline {
        file: spec_path.display().to_string(),
        message: format!("cannot read the pipeline: {e}"),
    })?;
    let mut raw = spec::parse(&file, &text)?;
    // `matrix:` entries become one entry per combination of their lists
    let (experiments, entry_lines) = expand_experiments(&file, &text, &raw.experiments)?;
    raw.experiments = experiments;
    let cwd = std::env::current_dir().unwrap_or_else(|_| root.clone());
    let (data_root, default_store) = match &loc.data {
        Some(d) => {
            let d = absolute(&cwd, d);
            (d.clone(), d.join(".wheelrail"))
        }
        None => (absolute(&root, Path::new(&raw.data)), root.clone()),
    };
    let store_root = loc.store.as_ref().map(|s| absolute(&cwd, s)).unwrap_or(default_store);
    let project = Project {
        root,
        data_root,
        store_root,
    };
    let stage_err = |stage: &str, key: &str, message: String| SpecError::Stage {
        file: file.clone(),
        line: spec::line_of(&text, stage, Some(key)),
        stage: stage.to_owned(),
        key: key.to_owned(),
        message,
    };

    let mut ids: Vec<&str> = Vec::new();
    let mut first_entry: std::collections::HashMap<&str, usize> = std::collections::HashMap::new();
    for (i, e) in raw.experiments.iter().enumerate() {
        let id = e.get("id").and_then(|v| v.as_str()).ok_or_else(|| SpecError::Pipeline {
            file: file.clone(),
            message: format!("experiments[{i}]: every experiment needs an `id` (text)"),
        })?;
        if let Some(&first) = first_entry.get(id) {
            return Err(SpecError::Pipeline {
                file: file.clone(),
                message: format!(
                    "line {}: experiment id `{id}` is also the id of the entry on line {}; ids must be unique",
                    entry_lines[i], entry_lines[first]
                ),
            });
        }
        if !spec::is_name(id) || id.contains('@') || id == "*" {
            return Err(SpecError::Pipeline {
                file: file.clone(),
                message: format!("line {}: experiment id `{id}`: use letters, digits, `_` and `-`", entry_lines[i]),
            });
        }
        first_entry.insert(id, i);
        ids.push(id);
    }
    let declared: BTreeMap<&str, &spec::RawStage> = raw.stages.0.iter().map(|(n, s)| (n.as_str(), s)).collect();
    // a fanned-out stage's instances: `name@id`, one per experiment (that has the key
    // the stage `requires`, if it names one)
    let fanned = |name: &str| declared.get(name).is_some_and(|s| s.foreach.is_some());
    let has_key = |entry: &serde_yaml_ng::Mapping, key: &str| entry.get(key).is_some_and(|v| !v.is_null());
    // computed once per stage: a thousand experiments make every reference to a fan-out
    // ask for these, and recomputing them is quadratic
    let fan_ids_of: BTreeMap<&str, (Vec<&str>, std::collections::HashSet<&str>)> = raw
        .stages
        .0
        .iter()
        .map(|(name, stage)| {
            let list: Vec<&str> = raw
                .experiments
                .iter()
                .zip(&ids)
                .filter(|(entry, _)| stage.requires.as_deref().is_none_or(|k| has_key(entry, k)))
                .map(|(_, id)| *id)
                .collect();
            let set = list.iter().copied().collect();
            (name.as_str(), (list, set))
        })
        .collect();
    let fan_ids = |name: &str| -> &[&str] { fan_ids_of.get(name).map_or(&[], |(l, _)| l.as_slice()) };
    let fans_to = |name: &str, id: &str| fan_ids_of.get(name).is_some_and(|(_, s)| s.contains(id));
    let id_set: std::collections::HashSet<&str> = ids.iter().copied().collect();
    let entry_of: std::collections::HashMap<&str, &serde_yaml_ng::Mapping> = ids.iter().copied().zip(raw.experiments.iter()).collect();
    let mut memo = ParamsMemo::load(&project.artifacts());
    // each experiment entry's digest for the memo's keys, made when a stage first fans
    // out over it
    let mut entry_digests: Vec<Option<blake3::Hash>> = vec![None; raw.experiments.len()];
    let mut instances: Vec<Instance> = Vec::new();
    for (name, stage) in &raw.stages.0 {
        if !spec::is_name(name) || name.contains('@') {
            return Err(stage_err(name, name, "stage names use letters, digits, `_` and `-`".into()));
        }
        let kind = registry::find(&stage.uses).ok_or_else(|| {
            let known: Vec<&str> = registry::kinds().iter().map(|k| k.name).collect();
            stage_err(
                name,
                "uses",
                format!("unknown stage kind `{}`; known kinds: {}", stage.uses, known.join(", ")),
            )
        })?;
        if let Err((key, message)) = stage.resources.check() {
            return Err(stage_err(name, "resources", format!("`{key}`: {message}")));
        }
        let code: Digest<Code> = format!("blake3:{}", kind.code_fingerprint())
            .parse()
            .map_err(|_| stage_err(name, "uses", "stage kind has a malformed code fingerprint".into()))?;
        // (instance name, experiment id, params as written plus the experiment entry,
        // their key in the memo)
        let mut variants: Vec<(String, Option<&str>, serde_yaml_ng::Value, String)> = Vec::new();
        match &stage.foreach {
            None => variants.push((
                name.clone(),
                None,
                stage.params.clone(),
                ParamsMemo::key(kind.name, &code, &stage.params),
            )),
            Some(f) if f == "experiments" => {
                let stage_part = ParamsMemo::fanned_stage(kind.name, &code, &stage.params);
                let entries = raw
                    .experiments
                    .iter()
                    .zip(&ids)
                    .enumerate()
                    .filter(|(_, (_, id))| fans_to(name, id));
                for (i, (entry, id)) in entries {
                    let mut params = match &stage.params {
                        serde_yaml_ng::Value::Null => serde_yaml_ng::Mapping::new(),
                        serde_yaml_ng::Value::Mapping(m) => m.clone(),
                        _ => return Err(stage_err(name, "params", "params must be a mapping".into())),
                    };
                    if params.contains_key("experiment") {
                        return Err(stage_err(
                            name,
                            "params",
                            "`experiment` is filled in from each `experiments:` entry; do not set it".into(),
                        ));
                    }
                    params.insert("experiment".into(), serde_yaml_ng::Value::Mapping(entry.clone()));
                    let entry_digest = *entry_digests[i].get_or_insert_with(|| ParamsMemo::entry_digest(entry));
                    let memo_key = ParamsMemo::instance_key(&stage_part, &entry_digest);
                    variants.push((format!("{name}@{id}"), Some(*id), serde_yaml_ng::Value::Mapping(params), memo_key));
                }
            }
            Some(f) => {
                return Err(stage_err(
                    name,
                    "foreach",
                    format!("fan-out over `{f}` is not supported; `foreach: experiments` is"),
                ))
            }
        }
        // the canonical form of the variants the memo does not know, on every core
        let known: Vec<Option<Digest<Params>>> = variants.iter().map(|(_, _, _, k)| memo.get(k)).collect();
        let unknown: Vec<&serde_yaml_ng::Value> = variants
            .iter()
            .zip(&known)
            .filter(|(_, k)| k.is_none())
            .map(|((_, _, w, _), _)| w)
            .collect();
        let mut computed = canonicalize_all(kind.canonical_params, &unknown).into_iter();
        for ((instance_name, experiment, written, memo_key), known) in variants.into_iter().zip(known) {
            let canonical = match known {
                Some(digest) => Ok((None, digest)),
                None => computed
                    .next()
                    .expect("one canonical form per unknown variant")
                    .map(|(v, d)| (Some(v), d)),
            };
            let (params, params_digest) = canonical.map_err(|m| match experiment {
                // an entry's own mistake (a vehicle override, say): its line
                Some(id) => SpecError::Stage {
                    file: file.clone(),
                    line: ids.iter().position(|x| *x == id).map_or(1, |i| entry_lines[i]),
                    stage: name.clone(),
                    key: "experiments".into(),
                    message: format!("experiment `{id}`: {m}"),
                },
                None => stage_err(name, "params", m),
            })?;
            memo.record(memo_key, params_digest);
            let mut inputs = Vec::new();
            for (slot, refs) in &stage.inputs {
                let decl = kind.inputs.iter().find(|d| d.slot == slot).ok_or_else(|| {
                    let slots: Vec<&str> = kind.inputs.iter().map(|d| d.slot).collect();
                    stage_err(
                        name,
                        slot,
                        format!("`{}` has no input `{slot}`; its inputs: {}", kind.name, slots.join(", ")),
                    )
                })?;
                if !decl.many && matches!(refs, spec::OneOrMany::Many(_)) {
                    return Err(stage_err(name, slot, format!("input `{slot}` takes one reference, not a list")));
                }
                let mut index = 0;
                // `{id}`, `{log}`, ... in a fanned-out stage's references: the experiment
                // entry's own values; in a list of a stage that does not fan out, one
                // reference per experiment that has every key it names
                let mut texts: Vec<String> = Vec::new();
                for text_ref in refs.refs() {
                    let entry = experiment.and_then(|id| entry_of.get(id).copied());
                    if experiment.is_none() && decl.many && text_ref.contains('{') {
                        // `requires` limits the expansion to the entries with that key
                        let entries = raw
                            .experiments
                            .iter()
                            .filter(|e| stage.requires.as_deref().is_none_or(|k| has_key(e, k)));
                        for entry in entries {
                            if let Ok(t) = substitute(text_ref, Some(entry)) {
                                texts.push(t);
                            }
                        }
                        continue;
                    }
                    texts.push(substitute(text_ref, entry).map_err(|m| stage_err(name, slot, m))?);
                }
                for text_ref in texts {
                    // `?`: an optional reference, bound only where the run it names exists
                    let (text_ref, optional) = match text_ref.strip_suffix('?') {
                        Some(t) => (t.to_owned(), true),
                        None => (text_ref, false),
                    };
                    let reference = spec::parse_reference(&text_ref).map_err(|m| stage_err(name, slot, m))?;
                    let expanded: Vec<Reference> = match &reference {
                        Reference::Output { stage: up, output } => {
                            let (base, instance) = match up.split_once('@') {
                                Some((b, i)) => (b, Some(i)),
                                None => (up.as_str(), None),
                            };
                            let upstream = declared
                                .get(base)
                                .ok_or_else(|| stage_err(name, slot, format!("`{text_ref}` names no stage of this pipeline")))?;
                            if let Some(k) = registry::find(&upstream.uses) {
                                if let Some(f) = k.file_decl(output) {
                                    return Err(stage_err(
                                        name,
                                        slot,
                                        format!("`{text_ref}` is a file ({}), not a table; stages read tables", f.media.media_type()),
                                    ));
                                }
                                if !k.outputs.iter().any(|o| o.name == output) {
                                    let outs: Vec<&str> = k.outputs.iter().map(|o| o.name).collect();
                                    return Err(stage_err(
                                        name,
                                        slot,
                                        format!("stage `{base}` has no output `{output}`; its outputs: {}", outs.join(", ")),
                                    ));
                                }
                            }
                            match (fanned(base), instance) {
                                (false, None) => vec![reference.clone()],
                                (false, Some(_)) => {
                                    return Err(stage_err(name, slot, format!("`{text_ref}`: stage `{base}` does not fan out")))
                                }
                                (true, None) => {
                                    return Err(stage_err(
                                        name,
                                        slot,
                                        format!("`{base}` runs once per experiment: name one run as `{base}@<id>.{output}` or all as `{base}@*.{output}`"),
                                    ))
                                }
                                (true, Some("*")) => {
                                    if !decl.many {
                                        return Err(stage_err(name, slot, format!("`{text_ref}` names every run; input `{slot}` takes one")));
                                    }
                                    fan_ids(base)
                                        .iter()
                                        .map(|id| Reference::Output {
                                            stage: format!("{base}@{id}"),
                                            output: output.clone(),
                                        })
                                        .collect()
                                }
                                (true, Some(id)) => {
                                    if !id_set.contains(id) {
                                        return Err(stage_err(name, slot, format!("`{text_ref}`: no experiment `{id}`")));
                                    }
                                    match (fans_to(base, id), optional) {
                                        (true, _) => vec![reference.clone()],
                                        (false, true) => Vec::new(),
                                        (false, false) => {
                                            return Err(stage_err(
                                                name,
                                                slot,
                                                format!(
                                                    "`{text_ref}`: `{base}` has no run for `{id}` (it requires `{}`); end the reference with `?` if it is optional",
                                                    upstream.requires.as_deref().unwrap_or("")
                                                ),
                                            ))
                                        }
                                    }
                                }
                            }
                        }
                        // an optional data file (a twin campaign's truth, say) is bound
                        // only where the campaign has it
                        Reference::File(rel) if optional => {
                            if project.data_root.join(rel).exists() {
                                vec![reference.clone()]
                            } else {
                                Vec::new()
                            }
                        }
                        Reference::File(_) => vec![reference.clone()],
                    };
                    for reference in expanded {
                        inputs.push(Binding {
                            slot: slot.clone(),
                            index,
                            reference,
                        });
                        index += 1;
                    }
                }
            }
            for decl in kind.inputs {
                if !decl.optional && !stage.inputs.contains_key(decl.slot) {
                    return Err(stage_err(
                        name,
                        "inputs",
                        format!("input `{}` is missing ({})", decl.slot, decl.doc),
                    ));
                }
            }
            let mut upstream: Vec<String> = inputs
                .iter()
                .filter_map(|b| match &b.reference {
                    Reference::Output { stage, .. } => Some(stage.clone()),
                    Reference::File(_) => None,
                })
                .collect();
            upstream.sort();
            upstream.dedup();
            instances.push(Instance {
                name: instance_name,
                kind: kind.clone(),
                written_params: written,
                canonical_params: params.map(std::sync::OnceLock::from).unwrap_or_default(),
                params_digest,
                code,
                inputs,
                upstream,
                resources: stage.resources.clone(),
            });
        }
    }

    // DAG and topological order (file order among ready stages)
    let mut graph: DiGraphMap<usize, ()> = DiGraphMap::new();
    let index: BTreeMap<&str, usize> = instances.iter().enumerate().map(|(i, s)| (s.name.as_str(), i)).collect();
    for (i, instance) in instances.iter().enumerate() {
        graph.add_node(i);
        for up in &instance.upstream {
            graph.add_edge(index[up.as_str()], i, ());
        }
    }
    if let Err(cycle) = petgraph::algo::toposort(&graph, None) {
        let name = &instances[cycle.node_id()].name;
        return Err(stage_err(name, "inputs", format!("stage `{name}` is part of a cycle of inputs")));
    }
    // the ready stage that comes first in the file, each time (a min-heap of the ready)
    let mut waiting: Vec<usize> = instances.iter().map(|s| s.upstream.len()).collect();
    let mut downstream: Vec<Vec<usize>> = vec![Vec::new(); instances.len()];
    for (i, s) in instances.iter().enumerate() {
        for u in &s.upstream {
            downstream[index[u.as_str()]].push(i);
        }
    }
    let mut ready: std::collections::BinaryHeap<std::cmp::Reverse<usize>> =
        (0..instances.len()).filter(|&i| waiting[i] == 0).map(std::cmp::Reverse).collect();
    let mut order = Vec::with_capacity(instances.len());
    while let Some(std::cmp::Reverse(next)) = ready.pop() {
        order.push(next);
        for &d in &downstream[next] {
            waiting[d] -= 1;
            if waiting[d] == 0 {
                ready.push(std::cmp::Reverse(d));
            }
        }
    }
    // moved, not cloned: with a thousand experiments the params are most of the time
    let mut slots: Vec<Option<Instance>> = instances.into_iter().map(Some).collect();
    let stages = order.into_iter().filter_map(|i| slots[i].take()).collect();
    memo.save();
    Ok(Pipeline {
        project,
        stages,
        params_memo: memo,
    })
}

type Canonical = Result<(serde_yaml_ng::Value, Digest<Params>), String>;

/// Each variant's params in canonical form, with their digest, on every core: with a
/// thousand experiments this is most of loading the pipeline, and each is on its own.
/// The results keep the variants' order.
fn canonicalize_all(
    canonical_params: fn(&serde_yaml_ng::Value) -> Result<serde_yaml_ng::Value, String>,
    raw: &[&serde_yaml_ng::Value],
) -> Vec<Canonical> {
    let one = |v: &serde_yaml_ng::Value| -> Canonical {
        let params = canonical_params(v)?;
        let mut h = blake3::Hasher::new();
        canon::value(&mut h, &params);
        Ok((params, Digest::from_hasher(&h)))
    };
    // threads only pay off from a few dozen variants
    crate::threads::map(raw, crate::threads::cores(), 32, |v| one(v))
}

impl Instance {
    /// The params in canonical form: the ones keyed, recorded and handed to the stage.
    /// They were checked when the pipeline was loaded, here or by an earlier
    /// invocation of this binary (the memo), so making them again does not fail in
    /// practice; if it did, the error says which stage.
    pub fn params(&self) -> Result<&serde_yaml_ng::Value, String> {
        if let Some(v) = self.canonical_params.get() {
            return Ok(v);
        }
        let v = (self.kind.canonical_params)(&self.written_params).map_err(|m| format!("stage `{}`, params: {m}", self.name))?;
        Ok(self.canonical_params.get_or_init(|| v))
    }
}

impl Pipeline {
    pub fn get(&self, name: &str) -> Option<&Instance> {
        self.stages.iter().find(|s| s.name == name)
    }

    /// The stages a name stands for: itself, or every run of a fanned-out stage named by
    /// its base (`simulation` for `simulation@exp1` ...).
    pub fn expand(&self, names: &[String]) -> Result<Vec<String>, String> {
        let mut out = Vec::new();
        for name in names {
            if self.get(name).is_some() {
                out.push(name.clone());
                continue;
            }
            let runs: Vec<String> = self
                .stages
                .iter()
                .filter(|s| s.name.split_once('@').is_some_and(|(b, _)| b == name))
                .map(|s| s.name.clone())
                .collect();
            if runs.is_empty() {
                let names: Vec<&str> = self.stages.iter().map(|s| s.name.as_str()).collect();
                return Err(format!("no stage `{name}` in the pipeline; stages: {}", names.join(", ")));
            }
            out.extend(runs);
        }
        Ok(out)
    }

    /// The named stages and everything upstream of them, in pipeline order.
    pub fn closure(&self, targets: &[String]) -> Result<Vec<String>, String> {
        let mut want: std::collections::HashSet<String> = std::collections::HashSet::new();
        let mut stack: Vec<String> = targets.to_vec();
        while let Some(name) = stack.pop() {
            let Some(stage) = self.get(&name) else {
                // a fanned-out stage's base name stands for all its runs (or is unknown)
                stack.extend(self.expand(std::slice::from_ref(&name))?);
                continue;
            };
            if want.insert(name.clone()) {
                stack.extend(stage.upstream.iter().cloned());
            }
        }
        Ok(self
            .stages
            .iter()
            .filter(|s| want.contains(&s.name))
            .map(|s| s.name.clone())
            .collect())
    }

    /// Path of a data file reference.
    pub fn data_path(&self, relative: &str) -> PathBuf {
        self.project.data_root.join(relative)
    }
}

/// The 1-based line of each item of the top-level `experiments:` list.
fn experiment_item_lines(text: &str) -> Vec<usize> {
    let lines: Vec<&str> = text.lines().collect();
    let Some(start) = lines.iter().position(|l| l.starts_with("experiments:")) else {
        return Vec::new();
    };
    let mut out = Vec::new();
    let mut item_indent = None;
    for (i, l) in lines.iter().enumerate().skip(start + 1) {
        let t = l.trim_start();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        let indent = l.len() - t.len();
        if indent == 0 {
            break;
        }
        if t.starts_with("- ") && item_indent.is_none_or(|d| d == indent) {
            item_indent = Some(indent);
            out.push(i + 1);
        }
    }
    out
}

/// A value as part of an id: text as it is, a number with `p` for its point and `m`
/// for its minus (ids name files and stage instances, where `.` would be ambiguous).
fn id_part(v: &serde_yaml_ng::Value) -> Option<String> {
    let text = match v {
        serde_yaml_ng::Value::String(s) => s.clone(),
        serde_yaml_ng::Value::Number(n) => n.to_string().replace('.', "p").replace('-', "m"),
        serde_yaml_ng::Value::Bool(b) => b.to_string(),
        _ => return None,
    };
    Some(
        text.chars()
            .map(|c| {
                if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                    c
                } else {
                    '_'
                }
            })
            .collect(),
    )
}

/// The `experiments:` list with every `matrix:` entry expanded: the product of its
/// lists, in the order written (the last list varies fastest), each combination one
/// entry with the entry's other keys; a dotted key (`vehicle.friction_coefficient`)
/// sets a nested one. Each generated id is the entry's `id` (or `sweep`) followed by
/// its values (`mu-forward-mean_speed_m_s-1p5-friction_coefficient-0p25`). Returns the
/// entries with the line each came from.
fn expand_experiments(
    file: &str,
    text: &str,
    raw: &[serde_yaml_ng::Mapping],
) -> Result<(Vec<serde_yaml_ng::Mapping>, Vec<usize>), SpecError> {
    use serde_yaml_ng::{Mapping, Value};
    let item_lines = experiment_item_lines(text);
    let mut entries = Vec::new();
    let mut lines = Vec::new();
    for (i, entry) in raw.iter().enumerate() {
        let line = item_lines.get(i).copied().unwrap_or(1);
        let err = |message: String| SpecError::Pipeline {
            file: file.to_owned(),
            message: format!("line {line}: experiments: {message}"),
        };
        let Some(matrix) = entry.get("matrix") else {
            entries.push(entry.clone());
            lines.push(line);
            continue;
        };
        let Value::Mapping(matrix) = matrix else {
            return Err(err("`matrix` takes a mapping of keys to lists of values".into()));
        };
        let mut base = entry.clone();
        base.remove("matrix");
        let prefix = match base.remove("id") {
            None => "sweep".to_owned(),
            Some(v) => id_part(&v).ok_or_else(|| err("a matrix entry's `id` is the prefix of its ids: text".into()))?,
        };
        let mut axes: Vec<(String, Vec<Value>)> = Vec::new();
        for (k, v) in matrix {
            let key = k.as_str().ok_or_else(|| err("matrix keys are text".into()))?.to_owned();
            if key == "id" {
                return Err(err("`id` cannot be swept: each entry's id is made from its values".into()));
            }
            let values = match v {
                Value::Sequence(s) if !s.is_empty() => s.clone(),
                _ => return Err(err(format!("matrix `{key}` takes a non-empty list of values"))),
            };
            if values.iter().any(|v| id_part(v).is_none()) {
                return Err(err(format!("matrix `{key}`: values are text, numbers or booleans")));
            }
            axes.push((key, values));
        }
        let combinations: usize = axes.iter().map(|(_, v)| v.len()).product();
        for n in 0..combinations {
            let mut e = base.clone();
            let mut id = prefix.clone();
            let mut rest = n;
            let mut picks = vec![0usize; axes.len()];
            for (a, (_, values)) in axes.iter().enumerate().rev() {
                picks[a] = rest % values.len();
                rest /= values.len();
            }
            for ((key, values), &pick) in axes.iter().zip(&picks) {
                let value = values[pick].clone();
                let part = id_part(&value).expect("checked above");
                let (label, target) = (key.rsplit('.').next().unwrap_or(key), key.split('.').collect::<Vec<_>>());
                id.push('-');
                if !matches!(value, Value::String(_)) {
                    id.push_str(label);
                    id.push('-');
                }
                id.push_str(&part);
                // set the (possibly nested) key
                let mut map = &mut e;
                for seg in &target[..target.len() - 1] {
                    let slot = map.entry(Value::from(*seg)).or_insert_with(|| Value::Mapping(Mapping::new()));
                    map = match slot {
                        Value::Mapping(m) => m,
                        _ => return Err(err(format!("matrix `{key}`: `{seg}` is not a mapping in the entry"))),
                    };
                }
                let leaf = Value::from(target[target.len() - 1]);
                if map.contains_key(&leaf) {
                    return Err(err(format!("`{key}` is both swept and fixed in the entry")));
                }
                map.insert(leaf, value);
            }
            e.insert("id".into(), Value::String(id));
            entries.push(e);
            lines.push(line);
        }
    }
    Ok((entries, lines))
}

/// `{key}` in a reference replaced by the experiment entry's value for `key` (text or a
/// number); outside a fan-out, or for a key the entry lacks, an error.
fn substitute(text: &str, entry: Option<&serde_yaml_ng::Mapping>) -> Result<String, String> {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(open) = rest.find('{') {
        let close = rest[open..]
            .find('}')
            .map(|c| open + c)
            .ok_or_else(|| format!("`{text}`: an unclosed `{{`"))?;
        let key = &rest[open + 1..close];
        let value = entry
            .ok_or_else(|| {
                format!("`{text}`: `{{{key}}}` only means something in a stage with `foreach: experiments`, or in a list of references")
            })?
            .get(key)
            .and_then(|v| match v {
                serde_yaml_ng::Value::String(s) => Some(s.clone()),
                serde_yaml_ng::Value::Number(n) => Some(n.to_string()),
                _ => None,
            })
            .ok_or_else(|| format!("`{text}`: the experiment has no text field `{key}`"))?;
        out.push_str(&rest[..open]);
        out.push_str(&value);
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}
