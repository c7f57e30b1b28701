//! What each run did, stage by stage, kept beside the artifacts and never committed:
//! `artifacts/.trace.tsv` gets one line per stage per run (Nextflow's `-with-trace`
//! in spirit), and `artifacts/.logs/<stage>.log` holds the messages of a stage's last
//! execution (why it ran, its summary lines, how it ended). Both are for people; no
//! result depends on them, so a failure to write them is ignored.

use std::fs::{self, File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{SystemTime, UNIX_EPOCH};

use crate::digest::{Digest, StageKey};

pub const HEADER: &str = "run_id\tstage\tkey\tstatus\twhere\tstart_utc\tend_utc\twall_s\tpeak_rss_mb";

/// How a stage came to be current in a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// Executed here or as a SLURM job.
    Ran,
    /// Its lock entry matched; nothing done.
    Fresh,
    /// Taken from the shared S3 cache.
    Cache,
    /// Taken from this store's own key records (an earlier result under the same key).
    RunCache,
    Failed,
    /// Not run: an upstream stage failed.
    Skipped,
    /// Run on what its failed upstream left (`Stage::PARTIAL`): in the store, not the lock.
    Partial,
}

impl Status {
    pub fn word(self) -> &'static str {
        match self {
            Status::Ran => "ran",
            Status::Fresh => "fresh",
            Status::Cache => "cache",
            Status::RunCache => "run-cache",
            Status::Failed => "failed",
            Status::Skipped => "skipped",
            Status::Partial => "partial",
        }
    }
}

pub struct Trace {
    /// Buffered: an up-to-date run of a thousand experiments writes two thousand
    /// `fresh` lines, and a write each would cost milliseconds. Lines of stages that
    /// ran are flushed at once, the rest when the run ends.
    file: Option<Mutex<BufWriter<File>>>,
    logs: PathBuf,
    run_id: String,
    host: String,
}

/// One stage's line.
pub struct Line<'a> {
    pub stage: &'a str,
    pub key: Option<&'a Digest<StageKey>>,
    pub status: Status,
    /// The host, or `slurm:<job id>` for a stage run as a job.
    pub place: Option<&'a str>,
    pub start: SystemTime,
    pub end: SystemTime,
    pub peak_rss_mb: Option<f64>,
}

impl Trace {
    /// Opens the trace of the store at `store_root` for appending, a header first when
    /// the file is new.
    pub fn open(store_root: &Path) -> Trace {
        let path = store_root.join(".trace.tsv");
        let fresh = !path.exists();
        let file = OpenOptions::new().create(true).append(true).open(&path).ok().map(|mut f| {
            if fresh {
                let _ = writeln!(f, "{HEADER}");
            }
            Mutex::new(BufWriter::new(f))
        });
        let now = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
        let mut h = blake3::Hasher::new();
        h.update(&now.to_le_bytes());
        h.update(&std::process::id().to_le_bytes());
        let run_id = h.finalize().to_hex()[..12].to_owned();
        Trace {
            file,
            logs: store_root.join(".logs"),
            run_id,
            host: hostname(),
        }
    }

    /// The first line of a stage's log: which run, which stage, which key.
    pub fn header(&self, stage: &str, key: &Digest<StageKey>) -> String {
        format!("run {} of {stage} under key {}", self.run_id, key.hex())
    }

    pub fn line(&self, l: &Line) {
        let Some(file) = &self.file else { return };
        let wall = l.end.duration_since(l.start).map(|d| d.as_secs_f64()).unwrap_or(0.0);
        let Ok(mut f) = file.lock() else { return };
        // written into the buffer as it is formed: an up-to-date run of a thousand
        // experiments writes two thousand lines
        let start = utc(l.start);
        let end = if l.end == l.start { start.clone() } else { utc(l.end) };
        let _ = write!(
            f,
            "{}\t{}\t{}\t{}\t{}\t{start}\t{end}\t{wall:.3}\t",
            self.run_id,
            l.stage,
            l.key.map(|k| k.hex()).unwrap_or_default(),
            l.status.word(),
            l.place.unwrap_or(&self.host),
        );
        let _ = match l.peak_rss_mb {
            Some(m) => writeln!(f, "{m:.1}"),
            None => writeln!(f),
        };
        if matches!(l.status, Status::Ran | Status::Failed) {
            let _ = f.flush();
        }
    }

    /// Replaces a stage's log with the messages of this execution.
    pub fn log(&self, stage: &str, lines: &[String]) {
        if fs::create_dir_all(&self.logs).is_err() {
            return;
        }
        let mut text = String::new();
        for l in lines {
            text.push_str(l);
            text.push('\n');
        }
        let _ = crate::store::atomic_write(&self.logs.join(format!("{stage}.log")), text.as_bytes());
    }
}

impl Drop for Trace {
    fn drop(&mut self) {
        if let Some(Ok(mut f)) = self.file.take().map(Mutex::into_inner) {
            let _ = f.flush();
        }
    }
}

fn hostname() -> String {
    fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_owned())
        .ok()
        .filter(|h| !h.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "localhost".into())
}

/// An instant as ISO 8601 UTC with milliseconds (`2026-12-16T21:17:32.123Z`).
pub fn utc(t: SystemTime) -> String {
    let d = t.duration_since(UNIX_EPOCH).unwrap_or_default();
    let secs = d.as_secs() as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // civil from days (Howard Hinnant's algorithm)
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}.{:03}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60,
        d.subsec_millis()
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn instants_read_as_utc_dates() {
        assert_eq!(utc(UNIX_EPOCH), "1970-01-01T00:00:00.000Z");
        // 2026-12-16T21:17:32.5Z
        let t = UNIX_EPOCH + Duration::from_millis(1_797_455_852_500);
        assert_eq!(utc(t), "2026-12-16T21:17:32.500Z");
        let leap = UNIX_EPOCH + Duration::from_secs(951_782_400); // 2000-02-29
        assert_eq!(utc(leap), "2000-02-29T00:00:00.000Z");
    }
}
