//! The lock as a git revision has it: what `gc --keep REV` keeps and what `diff REV`
//! compares against. Git is asked through its command line, from the lock's directory,
//! so the lock may sit anywhere in the work tree.

use std::path::Path;
use std::process::Command;

use crate::lock::{self, LockFile};

fn git(dir: &Path, args: &[&str]) -> Result<String, String> {
    let out = Command::new("git")
        .arg("-C")
        .arg(dir)
        .args(args)
        .output()
        .map_err(|e| format!("git {}: {e} (is git installed?)", args.join(" ")))?;
    if !out.status.success() {
        return Err(format!("git {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()));
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

fn dir_and_name(lock_path: &Path) -> (&Path, String) {
    let dir = lock_path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = lock_path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    (dir, name)
}

/// The lock at `rev` (a commit, branch or tag), or an empty lock where the revision has
/// no lock file.
pub fn lock_at(lock_path: &Path, rev: &str) -> Result<LockFile, String> {
    let (dir, name) = dir_and_name(lock_path);
    // a revision that does not exist is an error; one without the file, an empty lock
    git(dir, &["rev-parse", "--verify", "--quiet", &format!("{rev}^{{commit}}")])
        .map_err(|_| format!("`{rev}` is not a git revision of the repository at {}", dir.display()))?;
    let spec = format!("{rev}:./{name}");
    match git(dir, &["show", &spec]) {
        Ok(text) => lock::parse(&text, &spec).map_err(|e| e.to_string()),
        Err(e) if e.contains("does not exist") || e.contains("exists on disk, but not in") => Ok(LockFile::default()),
        Err(e) => Err(e),
    }
}

/// Every tag of the repository holding the lock.
pub fn tags(lock_path: &Path) -> Result<Vec<String>, String> {
    let (dir, _) = dir_and_name(lock_path);
    Ok(git(dir, &["tag", "--list"])?
        .lines()
        .map(str::to_owned)
        .filter(|t| !t.is_empty())
        .collect())
}
