//! `pipeline.yaml`, first stage of loading: serde plus validation that needs no I/O.
//! Unknown keys, duplicate stage names and malformed references are errors that name
//! the file, the line and the key.
//!
//! ```yaml
//! data: data                 # data root; `data/...` references are relative to it
//! experiments:               # entries with an `id`, for `foreach: experiments`
//!   - {id: exp1, direction: forward, mean_speed_m_s: 1.7}
//! stages:
//!   survey_ingest:           # stage name
//!     uses: survey_ingest    # stage kind in the registry
//!     inputs:
//!       streams: [data/survey/station1.csv, data/survey/station2.csv]
//!     params: {min_samples: 20}
//!   station_sync:
//!     uses: station_sync
//!     inputs:
//!       points: survey_ingest.points      # another stage's named output
//!   track_run:
//!     uses: track_run
//!     foreach: experiments   # one instance per entry: track_run@exp1, ...; the entry
//!                            # becomes its `experiment` param; `{id}`, `{log}` (any
//!                            # text field of the entry) in references are its values
//!     requires: log          # only the entries that have a `log`
//!     inputs:
//!       encoders: data/{log}/encoders.parquet
//!   simulation:
//!     uses: simulation
//!     foreach: experiments
//!     inputs:
//!       odometry: track_run@{id}.odometry?   # `?`: bound only where that run (or, for a
//!                                            # data file, that file) exists
//!   simulation_summary:
//!     uses: simulation_summary
//!     inputs:
//!       runs: simulation@*.summary        # every run's output, in entry order
//! ```

use std::collections::BTreeMap;
use std::fmt;

use serde::de::{self, MapAccess, Visitor};
use serde::Deserialize;

#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    #[error("{file}: {message}")]
    Yaml { file: String, message: String },
    #[error("{file}:{line}: stage `{stage}`, key `{key}`: {message}")]
    Stage {
        file: String,
        line: usize,
        stage: String,
        key: String,
        message: String,
    },
    #[error("{file}: {message}")]
    Pipeline { file: String, message: String },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSpec {
    #[serde(default = "default_data")]
    pub data: String,
    /// The runs a `foreach: experiments` stage fans out over; each entry is a mapping
    /// with a unique `id`.
    #[serde(default)]
    pub experiments: Vec<serde_yaml_ng::Mapping>,
    pub stages: StageList,
}

fn default_data() -> String {
    "data".into()
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawStage {
    pub uses: String,
    #[serde(default)]
    pub inputs: BTreeMap<String, OneOrMany>,
    #[serde(default)]
    pub params: serde_yaml_ng::Value,
    /// `experiments` fans the stage out, one instance per entry.
    #[serde(default)]
    pub foreach: Option<String>,
    /// With `foreach`: only the entries that have this key (not null). Without it: a
    /// `{key}` reference in a list expands over those entries only.
    #[serde(default)]
    pub requires: Option<String>,
    /// What a SLURM job of this stage asks for (`run --executor slurm`); no part of the
    /// key: it changes where and how a stage runs, not what it gives.
    #[serde(default)]
    pub resources: Resources,
}

/// A stage's SLURM resources, passed to `sbatch` as written once checked:
/// `cpus` (`--cpus-per-task`), `mem` (`--mem`: a size such as `2G` or `512M`), `time`
/// (`--time`: `MM`, `MM:SS`, `HH:MM:SS`, `D-HH`, `D-HH:MM` or `D-HH:MM:SS`, for one
/// stage; a job that runs several (`--batch`) asks for their sum), `account`, `qos`.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Resources {
    pub cpus: Option<u32>,
    pub mem: Option<String>,
    pub time: Option<String>,
    pub account: Option<String>,
    pub qos: Option<String>,
}

impl Resources {
    /// Checks every field; the error names the field (`resources.mem`) and what it takes.
    pub fn check(&self) -> Result<(), (String, String)> {
        if self.cpus == Some(0) {
            return Err(("resources.cpus".into(), "must be at least 1".into()));
        }
        if let Some(m) = &self.mem {
            let digits = m.trim_end_matches(['K', 'M', 'G', 'T']);
            let one_suffix = m.len() - digits.len() <= 1;
            if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) || !one_suffix {
                return Err((
                    "resources.mem".into(),
                    format!("`{m}` is not a size: megabytes, or a number with K, M, G or T (`2G`, `512M`)"),
                ));
            }
        }
        if let Some(t) = &self.time {
            if time_seconds(t).is_none() {
                return Err((
                    "resources.time".into(),
                    format!("`{t}` is not a SLURM time: MM, MM:SS, HH:MM:SS, D-HH, D-HH:MM or D-HH:MM:SS"),
                ));
            }
        }
        for (key, v) in [("resources.account", &self.account), ("resources.qos", &self.qos)] {
            if v.as_ref().is_some_and(|v| v.is_empty() || v.contains(char::is_whitespace)) {
                return Err((key.into(), "a name without spaces".into()));
            }
        }
        Ok(())
    }

    /// The `sbatch` options for a job that runs `stages` stages one after another.
    pub fn sbatch_args(&self, stages: usize) -> Vec<String> {
        let mut out = Vec::new();
        if let Some(c) = self.cpus {
            out.push(format!("--cpus-per-task={c}"));
        }
        if let Some(m) = &self.mem {
            out.push(format!("--mem={m}"));
        }
        if let Some(secs) = self.time.as_deref().and_then(time_seconds) {
            let total = secs * stages.max(1) as u64;
            out.push(format!("--time={}", total.div_ceil(60).max(1)));
        }
        if let Some(a) = &self.account {
            out.push(format!("--account={a}"));
        }
        if let Some(q) = &self.qos {
            out.push(format!("--qos={q}"));
        }
        out
    }
}

/// Seconds of a SLURM time limit (sbatch's formats), None when it is not one.
pub fn time_seconds(t: &str) -> Option<u64> {
    let num = |s: &str| -> Option<u64> {
        (!s.is_empty() && s.bytes().all(|b| b.is_ascii_digit()))
            .then(|| s.parse().ok())
            .flatten()
    };
    let (days, rest) = match t.split_once('-') {
        Some((d, r)) => (Some(num(d)?), r),
        None => (None, t),
    };
    let parts: Vec<u64> = rest.split(':').map(num).collect::<Option<_>>()?;
    let secs = match (days, parts.as_slice()) {
        (None, [m]) => m * 60,
        (None, [m, s]) => m * 60 + s,
        (None, [h, m, s]) => h * 3600 + m * 60 + s,
        (Some(d), [h]) => d * 86_400 + h * 3600,
        (Some(d), [h, m]) => d * 86_400 + h * 3600 + m * 60,
        (Some(d), [h, m, s]) => d * 86_400 + h * 3600 + m * 60 + s,
        _ => return None,
    };
    Some(secs)
}

#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
pub enum OneOrMany {
    One(String),
    Many(Vec<String>),
}

impl OneOrMany {
    pub fn refs(&self) -> Vec<&str> {
        match self {
            OneOrMany::One(s) => vec![s.as_str()],
            OneOrMany::Many(v) => v.iter().map(String::as_str).collect(),
        }
    }
}

/// Stages in file order; a name given twice is an error (YAML would keep the last).
#[derive(Debug)]
pub struct StageList(pub Vec<(String, RawStage)>);

impl<'de> Deserialize<'de> for StageList {
    fn deserialize<D: de::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = StageList;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a mapping from stage names to stage definitions")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<StageList, A::Error> {
                let mut out: Vec<(String, RawStage)> = Vec::new();
                while let Some(name) = map.next_key::<String>()? {
                    if out.iter().any(|(n, _)| *n == name) {
                        return Err(de::Error::custom(format!("duplicate stage name `{name}`")));
                    }
                    let stage: RawStage = map.next_value()?;
                    out.push((name, stage));
                }
                Ok(StageList(out))
            }
        }
        d.deserialize_map(V)
    }
}

/// A parsed input reference.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub enum Reference {
    /// `data/<path>`: a file under the data root.
    File(String),
    /// `<stage>.<output>`
    Output { stage: String, output: String },
}

impl fmt::Display for Reference {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Reference::File(p) => write!(f, "data/{p}"),
            Reference::Output { stage, output } => write!(f, "{stage}.{output}"),
        }
    }
}

pub fn parse_reference(text: &str) -> Result<Reference, String> {
    if let Some(path) = text.strip_prefix("data/") {
        if path.is_empty() || path.split('/').any(|c| c == ".." || c.is_empty()) {
            return Err(format!("`{text}`: a data path must stay inside the data root"));
        }
        return Ok(Reference::File(path.to_owned()));
    }
    match text.split_once('.') {
        // `stage@*` names every run of a fanned-out stage
        Some((stage, output)) if (is_name(stage) || stage.strip_suffix("@*").is_some_and(is_name)) && is_name(output) => {
            Ok(Reference::Output {
                stage: stage.to_owned(),
                output: output.to_owned(),
            })
        }
        _ => Err(format!(
            "`{text}` is neither a data file (`data/<path>`) nor a stage output (`<stage>.<output>`)"
        )),
    }
}

pub fn is_name(s: &str) -> bool {
    !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-' || c == '@')
}

pub fn parse(file: &str, text: &str) -> Result<RawSpec, SpecError> {
    if text.trim().is_empty() {
        return Err(SpecError::Yaml {
            file: file.into(),
            message: "empty file: a pipeline needs `stages:`".into(),
        });
    }
    serde_yaml_ng::from_str(text).map_err(|e| SpecError::Yaml {
        file: file.into(),
        message: e.to_string(),
    })
}

/// 1-based line of `key:` inside the block of stage `stage` (or of the stage itself),
/// for error messages about a parsed spec.
pub fn line_of(text: &str, stage: &str, key: Option<&str>) -> usize {
    let lines: Vec<&str> = text.lines().collect();
    let indent = |l: &str| l.len() - l.trim_start().len();
    let is_key = |l: &str, k: &str| {
        let t = l.trim_start();
        t.strip_prefix(k).is_some_and(|r| r.trim_start().starts_with(':'))
    };
    let Some(start) = lines.iter().position(|l| is_key(l, stage) && indent(l) > 0) else {
        return 1;
    };
    let Some(key) = key else { return start + 1 };
    let base = indent(lines[start]);
    for (i, l) in lines.iter().enumerate().skip(start + 1) {
        if l.trim().is_empty() || l.trim_start().starts_with('#') {
            continue;
        }
        if indent(l) <= base {
            break;
        }
        if is_key(l, key) || l.contains(key) {
            return i + 1;
        }
    }
    start + 1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn references_parse_and_refuse_escapes() {
        assert_eq!(parse_reference("data/survey/a.csv"), Ok(Reference::File("survey/a.csv".into())));
        assert_eq!(
            parse_reference("survey_ingest.points"),
            Ok(Reference::Output {
                stage: "survey_ingest".into(),
                output: "points".into()
            })
        );
        assert!(parse_reference("data/../etc/passwd").is_err());
        assert!(parse_reference("survey.csv/x").is_err());
    }

    #[test]
    fn duplicate_and_unknown_keys_are_errors_with_a_line() {
        let dup = "stages:\n  a:\n    uses: x\n  a:\n    uses: y\n";
        let e = parse("p.yaml", dup).unwrap_err().to_string();
        assert!(e.contains("duplicate stage name `a`") && e.contains("line"), "{e}");
        let unknown = "stages:\n  a:\n    uses: x\n    param: {}\n";
        let e = parse("p.yaml", unknown).unwrap_err().to_string();
        assert!(e.contains("unknown field `param`") && e.contains("line 4"), "{e}");
        assert_eq!(line_of(unknown, "a", Some("uses")), 3);
    }
}

#[cfg(test)]
mod resource_tests {
    use super::*;

    #[test]
    fn slurm_times_and_sizes_are_read_as_sbatch_reads_them() {
        assert_eq!(time_seconds("30"), Some(1800));
        assert_eq!(time_seconds("5:30"), Some(330));
        assert_eq!(time_seconds("1:00:00"), Some(3600));
        assert_eq!(time_seconds("2-1"), Some(2 * 86_400 + 3600));
        assert_eq!(time_seconds("1-0:30:00"), Some(86_400 + 1800));
        assert_eq!(time_seconds("an hour"), None);
        assert_eq!(time_seconds("1:2:3:4"), None);
        let r = Resources {
            cpus: Some(2),
            mem: Some("2G".into()),
            time: Some("10".into()),
            account: Some("rail".into()),
            qos: None,
        };
        assert!(r.check().is_ok());
        assert_eq!(r.sbatch_args(3), ["--cpus-per-task=2", "--mem=2G", "--time=30", "--account=rail"]);
        let bad = Resources {
            mem: Some("2GB".into()),
            ..Resources::default()
        };
        assert_eq!(bad.check().unwrap_err().0, "resources.mem");
    }
}
