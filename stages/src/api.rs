//! The interface between the engine and the stages: what a stage declares (inputs,
//! outputs with their column schemas and units, typed params, code fingerprint) and
//! the one function it exposes, from input tables and params to output tables.

use std::collections::BTreeMap;

use polars_core::prelude::DataFrame;
use serde::de::DeserializeOwned;
use serde::Serialize;

/// One input slot of a stage. `many` slots take a list of references in the spec.
#[derive(Debug, Clone, Copy)]
pub struct InputDecl {
    pub slot: &'static str,
    pub many: bool,
    /// The stage runs without the slot wired (a calibration a simulation may take):
    /// a pipeline.yaml need not name it, and the slot is then empty.
    pub optional: bool,
    pub doc: &'static str,
}

/// One column of an output table: its name carries the unit (`x_m`, `scatter_mm`). A
/// name with one `*` declares a family of columns (`*_normal_n` for every wheel's).
#[derive(Debug, Clone, Copy)]
pub struct ColumnDecl {
    pub name: &'static str,
    pub doc: &'static str,
}

/// A list of column declarations: `columns!["name" => "doc", ...]`.
#[macro_export]
macro_rules! columns {
    ($($name:literal => $doc:literal),* $(,)?) => {
        &[$($crate::api::ColumnDecl { name: $name, doc: $doc }),*]
    };
}

#[derive(Debug, Clone, Copy)]
pub struct OutputDecl {
    pub name: &'static str,
    pub doc: &'static str,
    pub columns: &'static [ColumnDecl],
}

/// Whether `name` is `pattern`, or belongs to it where `pattern` has one `*` (a
/// family: `*_normal_n`, `figure_*`): one or more characters in its place.
pub fn name_matches(pattern: &str, name: &str) -> bool {
    match pattern.split_once('*') {
        None => pattern == name,
        Some((head, tail)) => name.len() > head.len() + tail.len() && name.starts_with(head) && name.ends_with(tail),
    }
}

impl ColumnDecl {
    fn matches(&self, column: &str) -> bool {
        name_matches(self.name, column)
    }
}

/// The kind of a file output (one that is not a table).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Media {
    Html,
    Svg,
}

impl Media {
    pub const ALL: [Media; 2] = [Media::Html, Media::Svg];

    /// The IANA media type, as the lock records it.
    pub fn media_type(self) -> &'static str {
        match self {
            Media::Html => "text/html",
            Media::Svg => "image/svg+xml",
        }
    }

    /// The file name extension of its objects and views.
    pub fn extension(self) -> &'static str {
        match self {
            Media::Html => "html",
            Media::Svg => "svg",
        }
    }

    pub fn from_media_type(media_type: &str) -> Option<Media> {
        Media::ALL.into_iter().find(|m| m.media_type() == media_type)
    }
}

/// A file output: a page or a figure, content-addressed like a table. A name with one
/// `*` declares a family (`figure_*`): the stage returns as many as it draws.
#[derive(Debug, Clone, Copy)]
pub struct FileDecl {
    pub name: &'static str,
    pub doc: &'static str,
    pub media: Media,
}

impl FileDecl {
    pub fn is_family(&self) -> bool {
        self.name.contains('*')
    }
}

impl OutputDecl {
    /// The doc of a column: its own declaration, else the first family it belongs to.
    pub fn doc_of(&self, column: &str) -> Option<&'static str> {
        let exact = self.columns.iter().find(|c| c.name == column);
        exact.or_else(|| self.columns.iter().find(|c| c.matches(column))).map(|c| c.doc)
    }

    /// The declaration as Parquet key-value metadata for a table with these columns,
    /// so that any reader sees it (pyarrow's `schema.metadata`, DuckDB's
    /// `parquet_kv_metadata`): the table's doc under `wheelrail:table`, and each
    /// column's doc and unit under `wheelrail:doc:<column>` and
    /// `wheelrail:unit:<column>`, in column order so the bytes stay deterministic.
    pub fn key_value_metadata<'a>(&self, columns: impl IntoIterator<Item = &'a str>) -> Vec<(String, String)> {
        let mut kv = vec![("wheelrail:table".to_owned(), format!("{}: {}", self.name, self.doc))];
        for c in columns {
            kv.push((format!("wheelrail:doc:{c}"), self.doc_of(c).unwrap_or("").to_owned()));
            kv.push((format!("wheelrail:unit:{c}"), unit_of(c).to_owned()));
        }
        kv
    }
}

/// Unit of a column from the suffix of its name ("" for counts, flags and labels).
pub fn unit_of(column: &str) -> &'static str {
    // longest suffixes first; `shape_v` is the thesis's v(r), a shape normalised to 1
    const UNITS: &[(&str, &str)] = &[
        ("shape_v", ""),
        ("_um_per_n", "um/N"),
        ("_ue_per_n", "ue/N"),
        ("_n_per_mm", "N/mm"),
        ("_n_per_m", "N/m"),
        ("_v_per_ue", "V/ue"),
        ("_m_s2", "m/s^2"),
        ("_rad_s", "rad/s"),
        ("_mm_s", "mm/s"),
        ("_m_s", "m/s"),
        ("_1_m", "1/m"),
        ("_mrad", "mrad"),
        ("_urad", "urad"),
        ("_mm", "mm"),
        ("_um", "um"),
        ("_ue", "ue"),
        ("_m", "m"),
        ("_s", "s"),
        ("_deg", "deg"),
        ("_rad", "rad"),
        ("_n", "N"),
        ("_hz", "Hz"),
        ("_v", "V"),
        ("_pct", "%"),
        ("_percent", "%"),
    ];
    UNITS
        .iter()
        .find(|(suffix, _)| column.ends_with(suffix))
        .map(|(_, u)| *u)
        .unwrap_or("")
}

/// A table handed to a stage, with the label of where it came from (a data file
/// path or `stage.output`) so that errors can name it.
#[derive(Debug, Clone)]
pub struct Table {
    pub source: String,
    pub frame: DataFrame,
}

/// The experiment id of a fanned-out artifact's label (`track_run@exp1.forces`).
pub fn experiment_of(source: &str) -> Option<&str> {
    source.split_once('@').and_then(|(_, rest)| rest.rsplit_once('.')).map(|(id, _)| id)
}

/// The table of a fanned-out slot that belongs to experiment `id`.
pub fn of_experiment<'a>(tables: &'a [Table], id: &str) -> Option<&'a Table> {
    tables.iter().find(|t| experiment_of(&t.source) == Some(id))
}

/// The tables of every input slot, in the order the spec lists them, and for a stage
/// that asks for it (`Stage::PROVENANCE`) where each came from.
#[derive(Debug, Default)]
pub struct Inputs {
    pub slots: BTreeMap<String, Vec<Table>>,
    pub provenance: Option<Provenance>,
    /// For a stage that runs on what succeeded (`Stage::PARTIAL`): the inputs left out
    /// because the stage that makes them failed in this run, or was skipped for an
    /// upstream failure. Empty in a complete run.
    pub unavailable: Vec<Unavailable>,
}

/// An input a partial run goes without: its slot and reference, the stage that should
/// have made it, and why it did not (that stage's error, or the upstream failure that
/// kept it from running).
#[derive(Debug, Clone, PartialEq)]
pub struct Unavailable {
    pub slot: String,
    pub source: String,
    pub stage: String,
    pub reason: String,
}

impl Inputs {
    /// Whether this is a partial run (some inputs unavailable).
    pub fn is_partial(&self) -> bool {
        !self.unavailable.is_empty()
    }
}

/// What made a stage's inputs: the engine's record, for a stage that shows it (the
/// report). Everything here is part of the stage's key, so output that shows it stays
/// a function of the key.
#[derive(Debug, Clone, Default)]
pub struct Provenance {
    /// The stage's own key and code fingerprint.
    pub key: String,
    pub code: String,
    /// The engine's version (`wheelrail 0.1.0`).
    pub engine: String,
    pub inputs: Vec<InputProvenance>,
}

#[derive(Debug, Clone)]
pub struct InputProvenance {
    pub slot: String,
    /// `stage.output` or `data/...`, as the table's `source`.
    pub source: String,
    /// blake3 of the artifact's bytes, `blake3:<hex>`.
    pub hash: String,
    /// For a stage's output: that stage's name, key and code fingerprint.
    pub producer: Option<Producer>,
}

#[derive(Debug, Clone)]
pub struct Producer {
    pub stage: String,
    pub key: String,
    pub code: String,
}

impl Provenance {
    pub fn of(&self, source: &str) -> Option<&InputProvenance> {
        self.inputs.iter().find(|i| i.source == source)
    }
}

impl Inputs {
    pub fn one(&self, slot: &str) -> Result<&Table, StageError> {
        match self.slots.get(slot).map(Vec::as_slice) {
            Some([table]) => Ok(table),
            _ => Err(StageError::Invalid {
                artifact: format!("input slot `{slot}`"),
                message: "expected exactly one table".into(),
            }),
        }
    }

    /// A slot bound to at most one table: None where its optional reference (`?`)
    /// named a run that does not exist.
    pub fn optional(&self, slot: &str) -> Result<Option<&Table>, StageError> {
        match self.slots.get(slot).map(Vec::as_slice) {
            None | Some([]) => Ok(None),
            Some([table]) => Ok(Some(table)),
            _ => Err(StageError::Invalid {
                artifact: format!("input slot `{slot}`"),
                message: "expected at most one table".into(),
            }),
        }
    }

    /// Every table of a slot whose references may all be optional (`stage@*` over a
    /// fan-out that `requires` a key no entry has): empty then.
    pub fn many_or_none(&self, slot: &str) -> &[Table] {
        self.slots.get(slot).map_or(&[], Vec::as_slice)
    }

    pub fn many(&self, slot: &str) -> Result<&[Table], StageError> {
        self.slots.get(slot).map(Vec::as_slice).ok_or_else(|| StageError::Invalid {
            artifact: format!("input slot `{slot}`"),
            message: "missing".into(),
        })
    }
}

/// What a stage returns: one frame per declared output, the bytes of each file output
/// (its name a declared file or a member of a declared family), and a few summary
/// lines for people (printed by the engine after the stage ran).
#[derive(Debug, Default)]
pub struct StageOutput {
    pub tables: BTreeMap<String, DataFrame>,
    pub files: BTreeMap<String, Vec<u8>>,
    pub summary: Vec<String>,
}

/// Errors a stage reports. Input errors name the artifact, column and row; numerical
/// failures name what diverged.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error("{artifact}: missing column `{column}`")]
    MissingColumn { artifact: String, column: String },
    #[error("{artifact}: column `{column}` has type {found}, expected {expected}{at}")]
    WrongType {
        artifact: String,
        column: String,
        expected: &'static str,
        found: String,
        at: String,
    },
    #[error("{artifact}: column `{column}`, row {row}: {message}")]
    BadValue {
        artifact: String,
        column: String,
        row: usize,
        message: String,
    },
    #[error("{artifact}: no rows")]
    Empty { artifact: String },
    #[error("{artifact}: {message}")]
    Invalid { artifact: String, message: String },
    #[error("numerical failure: {0}")]
    Numerical(String),
    #[error("internal: {0}")]
    Polars(#[from] polars_core::error::PolarsError),
}

/// What built this binary's stages, as the engine puts it in every key: the crates they
/// link (from Cargo.lock) and the compiler (see build.rs), and how the machine that runs
/// them computes (arithmetic.rs).
pub struct BuildIdentity {
    /// Blake3 (hex) of the crates and the compiler.
    pub digest: &'static str,
    /// `rustc -vV` as the build ran it.
    pub rustc: &'static str,
    pub target: &'static str,
    /// `name version checksum` of every linked crate, sorted.
    pub crates: &'static [&'static str],
    /// Blake3 (hex) of this process's floating-point results on fixed arguments: the
    /// guard that machines which share keys compute the same bits. The stages' own
    /// libm and QR make it the same on every x86-64 CPU (arithmetic.rs).
    pub arithmetic: &'static str,
}

pub fn build_identity() -> BuildIdentity {
    BuildIdentity {
        digest: crate::fingerprint::BUILD,
        rustc: crate::fingerprint::BUILD_RUSTC,
        target: crate::fingerprint::BUILD_TARGET,
        crates: crate::fingerprint::BUILD_CRATES,
        arithmetic: crate::arithmetic::fingerprint(),
    }
}

/// A stage: typed params, declared inputs and outputs, and a pure run function.
pub trait Stage {
    const KIND: &'static str;
    const DOC: &'static str;
    /// Path of the stage's module relative to `stages/src`.
    const MODULE: &'static str;
    const INPUTS: &'static [InputDecl];
    const OUTPUTS: &'static [OutputDecl];
    /// Outputs that are files, not tables (a report's page and figures).
    const FILES: &'static [FileDecl] = &[];
    /// Whether the stage is handed `Inputs::provenance`; its producers' keys then
    /// join its own key, so that what it shows of them is never stale.
    const PROVENANCE: bool = false;
    /// Outputs small enough to compare cell by cell (`wheelrail diff`): the summary
    /// tables a reader of results looks at.
    const SUMMARY_OUTPUTS: &'static [&'static str] = &[];
    /// Whether the stage still runs when some of its upstream stages failed, on the
    /// inputs that succeeded (`Inputs::unavailable` lists the others), so that one
    /// failure does not cost the summaries and the report. Its outputs then reach the
    /// store and its views, never the lock: it is not the result the pipeline declares.
    const PARTIAL: bool = false;
    type Params: DeserializeOwned + Serialize + Default;

    /// Checks params beyond their types and puts them in canonical form, the one that
    /// is keyed (the simulation folds an experiment's vehicle overrides into its
    /// vehicle here). The default takes them as they are.
    fn canonicalize(params: Self::Params) -> Result<Self::Params, String> {
        Ok(params)
    }

    fn run(params: &Self::Params, inputs: &Inputs) -> Result<StageOutput, StageError>;
}

/// A stage kind with its type erased, as the engine's registry holds it.
#[derive(Clone)]
pub struct StageKind {
    pub name: &'static str,
    pub doc: &'static str,
    pub module: &'static str,
    pub inputs: &'static [InputDecl],
    pub outputs: &'static [OutputDecl],
    pub files: &'static [FileDecl],
    pub provenance: bool,
    pub summary_outputs: &'static [&'static str],
    pub partial: bool,
    /// Parses params against the typed struct (unknown keys are errors) and returns
    /// them with every default filled in: the canonical form that goes into the key.
    pub canonical_params: fn(&serde_yaml_ng::Value) -> Result<serde_yaml_ng::Value, String>,
    pub run: fn(&serde_yaml_ng::Value, &Inputs) -> Result<StageOutput, StageError>,
}

impl StageKind {
    pub fn of<S: Stage>() -> Self {
        StageKind {
            name: S::KIND,
            doc: S::DOC,
            module: S::MODULE,
            inputs: S::INPUTS,
            outputs: S::OUTPUTS,
            files: S::FILES,
            provenance: S::PROVENANCE,
            summary_outputs: S::SUMMARY_OUTPUTS,
            partial: S::PARTIAL,
            canonical_params: canonical_params::<S>,
            run: run_erased::<S>,
        }
    }

    /// The file declaration an output of this name belongs to.
    pub fn file_decl(&self, output: &str) -> Option<&'static FileDecl> {
        self.files.iter().find(|f| name_matches(f.name, output))
    }

    /// Blake3 (hex) of the tokens of the stage's module and every source file it imports.
    /// The source files the fingerprint covers (derived from the imports at build time).
    pub fn sources(&self) -> Vec<String> {
        crate::fingerprint::source_set(self.module)
    }

    pub fn code_fingerprint(&self) -> String {
        crate::fingerprint::fingerprint(self.module)
    }
}

fn parse_params<S: Stage>(value: &serde_yaml_ng::Value) -> Result<S::Params, String> {
    if value.is_null() {
        return Ok(S::Params::default());
    }
    serde_yaml_ng::from_value(value.clone()).map_err(|e| e.to_string())
}

fn canonical_params<S: Stage>(value: &serde_yaml_ng::Value) -> Result<serde_yaml_ng::Value, String> {
    let params = S::canonicalize(parse_params::<S>(value)?)?;
    serde_yaml_ng::to_value(&params).map_err(|e| e.to_string())
}

fn run_erased<S: Stage>(value: &serde_yaml_ng::Value, inputs: &Inputs) -> Result<StageOutput, StageError> {
    let params = parse_params::<S>(value).map_err(|message| StageError::Invalid {
        artifact: format!("params of {}", S::KIND),
        message,
    })?;
    let out = S::run(&params, inputs)?;
    for decl in S::OUTPUTS {
        if !out.tables.contains_key(decl.name) {
            return Err(StageError::Numerical(format!(
                "{} did not produce its declared output `{}`",
                S::KIND,
                decl.name
            )));
        }
    }
    for decl in S::FILES.iter().filter(|d| !d.is_family()) {
        if !out.files.contains_key(decl.name) {
            return Err(StageError::Numerical(format!(
                "{} did not produce its declared file `{}`",
                S::KIND,
                decl.name
            )));
        }
    }
    for name in out.files.keys() {
        let declared = S::FILES.iter().any(|d| name_matches(d.name, name));
        if !declared || !crate::api::is_output_name(name) || S::OUTPUTS.iter().any(|o| o.name == name) {
            return Err(StageError::Numerical(format!(
                "{} produced a file `{name}` it does not declare",
                S::KIND
            )));
        }
    }
    Ok(out)
}

/// Output names are used as file names: letters, digits and `_`.
pub fn is_output_name(name: &str) -> bool {
    !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
}
