//! Code fingerprints of stages, fixed at build time from the hashes of the source
//! files (see build.rs). A stage's fingerprint covers its own module and the shared
//! modules it declares, so editing one stage leaves the others' keys alone while
//! editing a shared model invalidates every stage that declares it. A test checks
//! that every module a stage imports, directly or through a shared module, is
//! declared.

include!(concat!(env!("OUT_DIR"), "/source_hashes.rs"));

/// Blake3 of a source file's bytes, by path relative to `stages/src`.
pub fn source_hash(path: &str) -> Option<&'static str> {
    SOURCE_HASHES.iter().find(|(p, _)| *p == path).map(|(_, h)| *h)
}

/// The fingerprint of `module` plus `shared`, reading file hashes through `hash_of`.
/// Panics only on a programming error: a stage naming a file that does not exist,
/// which the tests below catch for every registered stage.
pub fn fingerprint_with<'a>(hash_of: impl Fn(&str) -> Option<&'a str>, module: &str, shared: &[&str]) -> String {
    let mut hasher = blake3::Hasher::new();
    hasher.update(b"wheelrail-code-v1\0");
    for path in std::iter::once(&module).chain(shared.iter()) {
        let hash = hash_of(path).unwrap_or_else(|| panic!("stage declares unknown source file {path}"));
        hasher.update(&(path.len() as u64).to_le_bytes());
        hasher.update(path.as_bytes());
        hasher.update(hash.as_bytes());
    }
    hasher.finalize().to_hex().to_string()
}

pub fn fingerprint(module: &str, shared: &[&str]) -> String {
    fingerprint_with(source_hash, module, shared)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    /// Source files a file refers to through `crate::...` paths.
    fn imports(path: &str) -> BTreeSet<String> {
        let text = std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src").join(path)).unwrap();
        let mut out = BTreeSet::new();
        for (i, _) in text.match_indices("crate::") {
            let rest = &text[i + 7..];
            let segments: Vec<&str> = rest
                .split(|c: char| !(c.is_alphanumeric() || c == '_' || c == ':'))
                .next()
                .unwrap_or("")
                .split("::")
                .filter(|s| !s.is_empty())
                .collect();
            // the longest prefix of the path that is a source file
            for n in (1..=segments.len()).rev() {
                let candidate = format!("{}.rs", segments[..n].join("/"));
                if source_hash(&candidate).is_some() {
                    out.insert(candidate);
                    break;
                }
            }
        }
        out.remove(path);
        // computes fingerprints; it takes no part in what a stage produces
        out.remove("fingerprint.rs");
        out
    }

    #[test]
    fn every_stage_declares_every_module_it_uses() {
        for kind in crate::registry() {
            assert!(
                source_hash(kind.module).is_some(),
                "{}: module {} not found",
                kind.name,
                kind.module
            );
            let declared: BTreeSet<String> = kind.shared.iter().map(|s| s.to_string()).collect();
            let mut todo = vec![kind.module.to_owned()];
            let mut seen = BTreeSet::new();
            while let Some(f) = todo.pop() {
                for dep in imports(&f) {
                    if seen.insert(dep.clone()) {
                        todo.push(dep);
                    }
                }
            }
            let undeclared: Vec<_> = seen.difference(&declared).collect();
            assert!(
                undeclared.is_empty(),
                "stage {} uses {:?} without declaring it in SHARED",
                kind.name,
                undeclared
            );
        }
    }

    #[test]
    fn editing_one_stage_changes_only_its_fingerprint_and_a_shared_model_every_user() {
        let kinds = crate::registry();
        let prints = |edited: &str| -> Vec<String> {
            let lookup = |p: &str| if p == edited { Some("edited") } else { source_hash(p) };
            kinds.iter().map(|k| fingerprint_with(lookup, k.module, k.shared)).collect()
        };
        let base = prints("");
        let ingest = kinds.iter().position(|k| k.name == "survey_ingest").unwrap();
        let sync = kinds.iter().position(|k| k.name == "station_sync").unwrap();
        let after = prints("survey_ingest.rs");
        assert_ne!(after[ingest], base[ingest]);
        assert_eq!(after[sync], base[sync]);
        let after = prints("models/rigid.rs");
        assert_eq!(after[ingest], base[ingest]);
        assert_ne!(after[sync], base[sync]);
        let after = prints("table.rs");
        assert!(after.iter().zip(&base).all(|(a, b)| a != b));
    }
}
