//! What a run tells people: on a terminal an overall bar and a spinner line per
//! running stage (indicatif); otherwise plain lines, one per event, for logs and CI.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::Duration;

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

use crate::digest::{Digest, StageKey};
use crate::lock::LockedOutput;
use crate::run::{Outcome, RunError};
use crate::state::Reason;

pub struct Progress {
    bars: Option<Bars>,
    quiet: bool,
}

struct Bars {
    multi: MultiProgress,
    overall: ProgressBar,
    running: Mutex<BTreeMap<String, ProgressBar>>,
}

impl Progress {
    pub fn new(quiet: bool) -> Progress {
        let bars = (!quiet && std::io::stdout().is_terminal()).then(|| {
            let multi = MultiProgress::new();
            let overall = multi.add(ProgressBar::new(0));
            overall.set_style(
                ProgressStyle::with_template("{bar:30.cyan/blue} {pos}/{len} stages {msg}")
                    .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
            Bars {
                multi,
                overall,
                running: Mutex::new(BTreeMap::new()),
            }
        });
        Progress { bars, quiet }
    }

    fn line(&self, text: String) {
        if self.quiet {
            return;
        }
        match &self.bars {
            Some(b) => b.multi.println(text).unwrap_or(()),
            None => println!("{text}"),
        }
    }

    pub fn begin(&self, total: usize) {
        if let Some(b) = &self.bars {
            b.overall.set_length(total as u64);
        }
    }

    pub fn fresh(&self, stage: &str) {
        self.line(format!("fresh    {stage}"));
        if let Some(b) = &self.bars {
            b.overall.inc(1);
        }
    }

    /// A stage taken from the shared cache instead of being run.
    pub fn cached(&self, stage: &str, url: &str, summary: &[String]) {
        self.line(format!("cached   {stage} from {url}"));
        for l in summary {
            self.line(format!("         {l}"));
        }
        if let Some(b) = &self.bars {
            b.overall.inc(1);
        }
    }

    /// A stage taken from this store's key records: run before under the same key.
    pub fn reused(&self, stage: &str, key: &Digest<StageKey>, summary: &[String]) {
        self.line(format!("reused   {stage}@{} from the run-cache", key.short()));
        for l in summary {
            self.line(format!("         {l}"));
        }
        if let Some(b) = &self.bars {
            b.overall.inc(1);
        }
    }

    /// Something the user must see even with --quiet (the cache failing, say).
    pub fn warn(&self, text: &str) {
        match &self.bars {
            Some(b) => b.multi.suspend(|| eprintln!("warning: {text}")),
            None => eprintln!("warning: {text}"),
        }
    }

    pub fn start(&self, stage: &str, key: &Digest<StageKey>, reasons: &[Reason]) {
        let why: Vec<String> = crate::state::reason_phrases(reasons);
        match &self.bars {
            Some(b) => {
                let bar = b.multi.insert_before(&b.overall, ProgressBar::new_spinner());
                bar.set_style(
                    ProgressStyle::with_template("{spinner} {msg} {elapsed}").unwrap_or_else(|_| ProgressStyle::default_spinner()),
                );
                bar.set_message(format!("{stage}@{}", key.short()));
                bar.enable_steady_tick(Duration::from_millis(120));
                if let Ok(mut r) = b.running.lock() {
                    r.insert(stage.to_owned(), bar);
                }
                self.line(format!("run      {stage}@{} ({})", key.short(), why.join("; ")));
            }
            None => self.line(format!("run      {stage}@{} ({})", key.short(), why.join("; "))),
        }
    }

    fn clear(&self, stage: &str) {
        if let Some(b) = &self.bars {
            if let Some(bar) = b.running.lock().ok().and_then(|mut r| r.remove(stage)) {
                bar.finish_and_clear();
            }
            b.overall.inc(1);
        }
    }

    pub fn finish(&self, stage: &str, wall_s: f64, outputs: &BTreeMap<String, LockedOutput>, summary: &[String]) {
        self.clear(stage);
        // tables one by one; files by media type (a report draws a hundred figures)
        let mut outs: Vec<String> = outputs
            .iter()
            .filter_map(|(n, o)| o.rows.map(|r| format!("{n} {r} rows")))
            .collect();
        let mut files: BTreeMap<&str, (usize, u64)> = BTreeMap::new();
        for o in outputs.values().filter(|o| o.rows.is_none()) {
            let e = files.entry(o.media_type()).or_default();
            e.0 += 1;
            e.1 += o.bytes;
        }
        for (media, (n, bytes)) in files {
            outs.push(format!("{n} {media} ({:.0} kB)", bytes as f64 / 1e3));
        }
        self.line(format!("done     {stage} in {wall_s:.2} s: {}", outs.join(", ")));
        for l in summary {
            self.line(format!("         {l}"));
        }
    }

    pub fn failed(&self, stage: &str, e: &RunError) {
        self.clear(stage);
        self.line(format!("FAILED   {stage}: {e}"));
    }

    pub fn skipped(&self, stage: &str) {
        self.clear(stage);
        self.line(format!("skipped  {stage} (an upstream stage failed)"));
    }

    /// A stage run on what its failed upstream left: in the store and its views, not
    /// in the lock.
    pub fn partial(&self, stage: &str, wall_s: f64, without: &[String], summary: &[String]) {
        self.clear(stage);
        self.line(format!(
            "partial  {stage} in {wall_s:.2} s, without {} (not recorded in the lock)",
            without.join(", ")
        ));
        for l in summary {
            self.line(format!("         {l}"));
        }
    }

    pub fn end(&self, o: &Outcome) {
        if let Some(b) = &self.bars {
            b.overall.finish_and_clear();
        }
        let cached = if o.cached.is_empty() {
            String::new()
        } else {
            format!(", {} from the cache", o.cached.len())
        };
        let reused = if o.reused.is_empty() {
            String::new()
        } else {
            format!(", {} from the run-cache", o.reused.len())
        };
        let partial = if o.partial.is_empty() {
            String::new()
        } else {
            format!(", {} partial", o.partial.len())
        };
        self.line(format!(
            "{} run, {} fresh{cached}{reused}{partial}, {} failed",
            o.executed.len(),
            o.fresh.len(),
            o.failures.len()
        ));
    }
}
