//! Code fingerprints of stages, fixed at build time from the hashes of the source
//! files (see build.rs). A stage's fingerprint covers its own module and the shared
//! modules it declares, so editing one stage leaves the others' keys alone while
//! editing a shared model invalidates every stage that declares it.

include!(concat!(env!("OUT_DIR"), "/source_hashes.rs"));

/// Blake3 of a source file's bytes, by path relative to `stages/src`.
pub fn source_hash(path: &str) -> Option<&'static str> {
    SOURCE_HASHES
        .iter()
        .find(|(p, _)| *p == path)
        .map(|(_, h)| *h)
}

/// Combines the hashes of `module` and of each shared module, in the order given.
/// Panics only on a programming error: a stage naming a file that does not exist,
/// which the crate's tests catch for every registered stage.
pub fn fingerprint(module: &str, shared: &[&str]) -> String {
    let mut hasher = blake3::Hasher::new();
    hasher.update(b"wheelrail-code-v1\0");
    for path in std::iter::once(&module).chain(shared.iter()) {
        let hash = source_hash(path)
            .unwrap_or_else(|| panic!("stage declares unknown source file {path}"));
        hasher.update(&(path.len() as u64).to_le_bytes());
        hasher.update(path.as_bytes());
        hasher.update(hash.as_bytes());
    }
    hasher.finalize().to_hex().to_string()
}
