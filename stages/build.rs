//! Hashes every source file of the crate at build time, so that a stage's code
//! fingerprint covers exactly its own module and the shared modules it declares.
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

fn collect(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .expect("read src dir")
        .map(|e| e.expect("dir entry").path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            collect(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    collect(&root, &mut files);
    let mut table = String::from("/// (path relative to stages/src, blake3 of its bytes), sorted by path.\n");
    table.push_str("pub const SOURCE_HASHES: &[(&str, &str)] = &[\n");
    for f in &files {
        println!("cargo:rerun-if-changed={}", f.display());
        let bytes = std::fs::read(f).expect("read source");
        let rel = f.strip_prefix(&root).unwrap().to_string_lossy().replace('\\', "/");
        let _ = writeln!(table, "    ({rel:?}, {:?}),", blake3::hash(&bytes).to_hex().as_str());
    }
    table.push_str("];\n");
    println!("cargo:rerun-if-changed=src");
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap()).join("source_hashes.rs");
    std::fs::write(out, table).expect("write source hashes");
}
