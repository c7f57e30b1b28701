//! Fixes at build time what a stage's key says about its code and the build
//! (build_support.rs): per source file the hash of its tokens and the files it imports,
//! and the identity of the build (the crates `stages` links, from Cargo.lock, and
//! `rustc -vV`). Paths come from the environment at run time: a build script's
//! compile-time `env!` would keep the checkout it was first compiled in.
use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

include!("build_support.rs");
use build_support::{build_identity, code_hash, imports, linked_crates};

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
    let manifest = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"));
    let root = manifest.join("src");
    let mut paths = Vec::new();
    collect(&root, &mut paths);
    let mut texts: BTreeMap<String, String> = BTreeMap::new();
    for f in &paths {
        println!("cargo:rerun-if-changed={}", f.display());
        let rel = f.strip_prefix(&root).unwrap().to_string_lossy().replace('\\', "/");
        texts.insert(rel, std::fs::read_to_string(f).expect("read source"));
    }
    println!("cargo:rerun-if-changed={}", root.display());
    println!("cargo:rerun-if-changed={}", manifest.join("build_support.rs").display());
    let files: BTreeSet<String> = texts.keys().cloned().collect();

    let mut table = String::from("/// (path relative to stages/src, blake3 of its tokens), sorted by path.\n");
    table.push_str("pub const SOURCE_HASHES: &[(&str, &str)] = &[\n");
    for (rel, text) in &texts {
        let _ = writeln!(table, "    ({rel:?}, {:?}),", code_hash(text));
    }
    table.push_str("];\n");
    table.push_str("/// (path, the source files it imports), sorted by path.\n");
    table.push_str("pub const SOURCE_IMPORTS: &[(&str, &[&str])] = &[\n");
    for (rel, text) in &texts {
        let mut deps = imports(rel, text, &files);
        // computes fingerprints, and probes the machine's arithmetic for the key's build
        // part; neither takes part in what a stage produces
        deps.remove("fingerprint.rs");
        deps.remove("arithmetic.rs");
        let _ = writeln!(table, "    ({rel:?}, &{:?}),", deps.iter().collect::<Vec<_>>());
    }
    table.push_str("];\n");

    // the build: the crates this crate links, and the compiler
    let cargo_lock = manifest.parent().expect("workspace root").join("Cargo.lock");
    println!("cargo:rerun-if-changed={}", cargo_lock.display());
    println!("cargo:rerun-if-env-changed=RUSTC");
    let lock_text = std::fs::read_to_string(&cargo_lock).unwrap_or_default();
    let crates = linked_crates(&lock_text, "stages");
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into());
    let rustc_vv = std::process::Command::new(&rustc)
        .arg("-vV")
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).into_owned())
        .unwrap_or_else(|| format!("{rustc}: unknown version"));
    let target = std::env::var("TARGET").unwrap_or_default();
    let _ = writeln!(table, "/// The build's identity (blake3 hex): see build_support.rs.");
    let _ = writeln!(table, "pub const BUILD: &str = {:?};", build_identity(&crates, &rustc_vv, &target));
    let _ = writeln!(table, "/// `rustc -vV` as the build ran it.");
    let _ = writeln!(table, "pub const BUILD_RUSTC: &str = {:?};", rustc_vv.trim());
    let _ = writeln!(table, "pub const BUILD_TARGET: &str = {target:?};");
    let _ = writeln!(table, "/// The crates `stages` links, as `name version checksum`, sorted.");
    let _ = writeln!(table, "pub const BUILD_CRATES: &[&str] = &{crates:?};");
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap()).join("source_hashes.rs");
    std::fs::write(out, table).expect("write source hashes");
}
