//! Code fingerprints of stages and the identity of the build, fixed at build time (see
//! build.rs and build_support.rs). A stage's fingerprint covers the tokens of its own
//! module and of every source file it imports, directly or through another (derived
//! from the `crate::` paths, not declared by hand), so editing one stage leaves the
//! others' keys alone while editing a shared model invalidates every stage that uses
//! it. Comments, formatting and unit-test modules are not part of it.

include!(concat!(env!("OUT_DIR"), "/source_hashes.rs"));

/// Blake3 of a source file's tokens, by path relative to `stages/src`.
pub fn source_hash(path: &str) -> Option<&'static str> {
    SOURCE_HASHES.iter().find(|(p, _)| *p == path).map(|(_, h)| *h)
}

fn imports_of(path: &str) -> &'static [&'static str] {
    SOURCE_IMPORTS.iter().find(|(p, _)| *p == path).map(|(_, d)| *d).unwrap_or(&[])
}

/// The source files a module's code is made of: itself first, then every file it
/// reaches through its imports, sorted.
pub fn source_set(module: &str) -> Vec<String> {
    let mut seen = std::collections::BTreeSet::new();
    let mut todo = vec![module.to_owned()];
    while let Some(f) = todo.pop() {
        if seen.insert(f.clone()) {
            todo.extend(imports_of(&f).iter().map(|d| d.to_string()));
        }
    }
    seen.remove(module);
    std::iter::once(module.to_owned()).chain(seen).collect()
}

/// The fingerprint of a set of files, reading their hashes through `hash_of`. Panics
/// only on a programming error: a stage naming a module that does not exist, which
/// the tests below catch for every registered stage.
pub fn fingerprint_with<'a>(hash_of: impl Fn(&str) -> Option<&'a str>, files: &[String]) -> String {
    let mut hasher = blake3::Hasher::new();
    hasher.update(b"wheelrail-code-v2\0");
    for path in files {
        let hash = hash_of(path).unwrap_or_else(|| panic!("stage names unknown source file {path}"));
        hasher.update(&(path.len() as u64).to_le_bytes());
        hasher.update(path.as_bytes());
        hasher.update(hash.as_bytes());
    }
    hasher.finalize().to_hex().to_string()
}

pub fn fingerprint(module: &str) -> String {
    fingerprint_with(source_hash, &source_set(module))
}

#[cfg(test)]
mod tests {
    use super::*;

    include!("../build_support.rs");
    use build_support::{build_identity, code_hash, imports, linked_crates};

    fn src(path: &str) -> String {
        std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src").join(path)).unwrap()
    }

    #[test]
    fn the_compiled_hashes_are_those_of_this_checkout() {
        for (path, hash) in SOURCE_HASHES {
            assert_eq!(code_hash(&src(path)), *hash, "{path}: build.rs hashed another file");
        }
    }

    #[test]
    fn a_comment_formatting_or_unit_test_edit_leaves_the_hash_and_a_code_edit_moves_it() {
        let text = src("models/vehicle.rs");
        let base = code_hash(&text);
        let commented = text.replacen(
            "\n",
            "\n// a new comment, with crate::models::forces in it\n/* and a block /* nested */ */\n",
            1,
        );
        assert_eq!(code_hash(&commented), base);
        let documented = text.replacen("pub fn ", "/// A new doc line.\npub fn ", 1);
        assert_eq!(code_hash(&documented), base);
        // indentation and spacing changed on every line that holds no literal
        let reformatted: String = text
            .lines()
            .map(|l| {
                if l.contains(['"', '\'']) {
                    l.to_owned()
                } else {
                    let body = l.trim_start();
                    format!("\t{}", body.replace(", ", " ,  ").replace('(', "( "))
                }
            })
            .collect::<Vec<_>>()
            .join("\n");
        assert_ne!(reformatted, text);
        assert_eq!(code_hash(&reformatted), base);
        let tested = text.replacen("mod tests {", "mod tests {\n    #[test]\n    fn another() { assert!(true); }", 1);
        assert!(tested != text, "vehicle.rs has a test module");
        assert_eq!(code_hash(&tested), base);
        // a literal, an operator, a name
        let first_float = text.find("0.5").expect("vehicle.rs has a 0.5");
        let mut edited = text.clone();
        edited.replace_range(first_float..first_float + 3, "0.6");
        assert_ne!(code_hash(&edited), base);
        assert_ne!(
            code_hash("fn f(a: u8, b: &u8) -> bool { a & &b == 0 }"),
            code_hash("fn f(a: u8, b: &u8) -> bool { a && b == 0 }")
        );
        assert_ne!(code_hash("let s = \"// not a comment\";"), code_hash("let s = \"\";"));
        assert_eq!(code_hash("let c = '\\''; // x"), code_hash("let c = '\\'';"));
        assert_ne!(code_hash("fn f<'a>(x: &'a str) {}"), code_hash("fn f<'b>(x: &'b str) {}"));
        // the commas rustfmt adds or drops as it rewraps change nothing; a tuple's do
        for (wrapped, unwrapped) in [
            ("let v = vec![1, 2, 3,];", "let v = vec![1, 2, 3];"),
            ("f(a, b,);", "f(a, b);"),
            ("let s = S { a: 1, b: 2, };", "let s = S { a: 1, b: 2 };"),
            ("match x { A => { 1 }, B => 2, }", "match x { A => { 1 } B => 2 }"),
            ("fn f<A, B,>() {}", "fn f<A, B>() {}"),
            ("let t = (g(a, b,), c,);", "let t = (g(a, b), c);"),
        ] {
            assert_eq!(code_hash(wrapped), code_hash(unwrapped), "{wrapped}");
        }
        for (tuple, not_a_tuple) in [
            ("let t = (a,);", "let t = (a);"),
            ("let t = ({},);", "let t = ({});"),
            ("type T = (u8,);", "type T = (u8);"),
        ] {
            assert_ne!(code_hash(tuple), code_hash(not_a_tuple), "{tuple}");
        }
        assert_ne!(code_hash("f(a, b);"), code_hash("f(a b);"));
    }

    #[test]
    fn imports_follow_crate_paths_use_trees_and_child_modules() {
        let files: std::collections::BTreeSet<String> = [
            "api.rs",
            "table.rs",
            "models.rs",
            "models/vehicle.rs",
            "models/ode.rs",
            "report.rs",
            "report/plot.rs",
            "lib.rs",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let text = "use crate::{api::{Stage, StageError}, models::vehicle::Vehicle as V};\n\
                    mod plot;\n\
                    fn f() { crate::table::frame(); let s = \"crate::models::ode\"; }\n\
                    #[cfg(test)]\nmod tests { use crate::models::ode; }";
        let found: Vec<String> = imports("report.rs", text, &files).into_iter().collect();
        assert_eq!(found, ["api.rs", "models/vehicle.rs", "report/plot.rs", "table.rs"]);
        let nested: Vec<String> = imports("models/vehicle.rs", "use super::ode::step;", &files).into_iter().collect();
        assert_eq!(nested, ["models/ode.rs"]);
    }

    #[test]
    fn every_stage_s_sources_are_found_and_hold_what_it_uses() {
        for kind in crate::registry() {
            assert!(
                source_hash(kind.module).is_some(),
                "{}: module {} not found",
                kind.name,
                kind.module
            );
            let set = source_set(kind.module);
            assert!(set.iter().all(|f| source_hash(f).is_some()), "{}: {set:?}", kind.name);
            assert!(set.contains(&"api.rs".to_string()), "{}: {set:?}", kind.name);
        }
        let of = |kind: &str| source_set(crate::registry().iter().find(|k| k.name == kind).unwrap().module);
        assert!(of("simulation").contains(&"models/vehicle.rs".to_string()));
        assert!(of("simulation_3d").contains(&"models/multibody3d/profile.rs".to_string()));
        assert!(of("report").contains(&"report/plot.rs".to_string()));
        assert!(!of("geometry_fit").contains(&"models/vehicle.rs".to_string()));
        assert!(!of("survey_ingest").contains(&"models/rigid.rs".to_string()));
        assert!(of("station_sync").contains(&"models/rigid.rs".to_string()));
    }

    #[test]
    fn editing_one_stage_changes_only_its_fingerprint_and_a_shared_model_every_user() {
        let kinds = crate::registry();
        let prints = |edited: &str| -> Vec<String> {
            let lookup = |p: &str| if p == edited { Some("edited") } else { source_hash(p) };
            kinds.iter().map(|k| fingerprint_with(lookup, &source_set(k.module))).collect()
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
        let after = prints("api.rs");
        assert!(after.iter().zip(&base).all(|(a, b)| a != b));
    }

    /// The release profile's crates at opt-level 0 are linked by none of its crates at
    /// opt-level 1: those two levels share their generic instances, so an optimised
    /// crate would run an unoptimised one's (see the profile in Cargo.toml). The graph is
    /// this target's, from `cargo tree` (Cargo.lock also holds other platforms' crates).
    #[test]
    fn no_crate_at_opt_level_1_depends_on_one_at_opt_level_0() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let manifest = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
        let mut levels: Vec<(String, String)> = Vec::new();
        let mut package: Option<String> = None;
        for line in manifest.lines().map(str::trim) {
            if line.starts_with('[') {
                package = line
                    .strip_prefix("[profile.release.package.")
                    .and_then(|l| l.strip_suffix(']'))
                    .map(|p| p.trim_matches('"').to_owned());
            } else if let (Some(p), Some(level)) = (&package, line.strip_prefix("opt-level =")) {
                levels.push((p.clone(), level.trim().to_owned()));
            }
        }
        let at = |level: &str| -> Vec<&str> { levels.iter().filter(|(_, l)| l == level).map(|(p, _)| p.as_str()).collect() };
        let (unoptimised, light) = (at("0"), at("1"));
        assert!(
            unoptimised.contains(&"polars-core") && light.contains(&"polars-parquet"),
            "{levels:?}"
        );
        // the edges of the build's graph: `cargo tree --prefix depth` prints each crate
        // under its parent, one depth more
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let tree = std::process::Command::new(cargo)
            .args([
                "tree",
                "-e",
                "normal",
                "--prefix",
                "depth",
                "--format",
                "{p}",
                "--locked",
                "--offline",
                "--workspace",
                "--manifest-path",
            ])
            .arg(root.join("Cargo.toml"))
            .output()
            .unwrap();
        assert!(tree.status.success(), "cargo tree: {}", String::from_utf8_lossy(&tree.stderr));
        let mut deps: std::collections::BTreeMap<String, std::collections::BTreeSet<String>> = Default::default();
        let mut parents: Vec<String> = Vec::new();
        for line in String::from_utf8(tree.stdout).unwrap().lines() {
            let digits = line.len() - line.trim_start_matches(|c: char| c.is_ascii_digit()).len();
            let (Ok(depth), Some(name)) = (line[..digits].parse::<usize>(), line[digits..].split_whitespace().next()) else {
                continue;
            };
            parents.truncate(depth);
            if let Some(parent) = parents.last() {
                deps.entry(parent.clone()).or_default().insert(name.to_owned());
            }
            parents.push(name.to_owned());
        }
        let closure = |start: &str| {
            let mut seen = std::collections::BTreeSet::new();
            let mut todo = vec![start.to_owned()];
            while let Some(p) = todo.pop() {
                for d in deps.get(&p).into_iter().flatten() {
                    if seen.insert(d.clone()) {
                        todo.push(d.clone());
                    }
                }
            }
            seen
        };
        let built = closure("wheelrail");
        for (p, _) in &levels {
            assert!(built.contains(p), "Cargo.toml's profile names `{p}`, which the build does not have");
        }
        for p in &light {
            let upstream = closure(p);
            let shared: Vec<&&str> = unoptimised.iter().filter(|u| upstream.contains(**u)).collect();
            assert!(shared.is_empty(), "`{p}` (opt-level 1) depends on {shared:?} (opt-level 0)");
        }
        // and the check can fail: regex is one of polars-parquet's
        assert!(closure("polars-parquet").contains("regex-automata"));
    }

    #[test]
    fn the_build_identity_is_this_cargo_lock_and_compiler_and_moves_with_a_locked_crate() {
        let lock = std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../Cargo.lock")).unwrap();
        let crates = linked_crates(&lock, "stages");
        assert_eq!(crates, BUILD_CRATES);
        assert!(crates.iter().any(|c| c.starts_with("polars-core ")) && crates.iter().any(|c| c.starts_with("nalgebra ")));
        // the crates of the engine alone are not the stages' build
        assert!(!crates.iter().any(|c| c.starts_with("indicatif ") || c.starts_with("clap ")));
        assert_eq!(build_identity(&crates, BUILD_RUSTC, BUILD_TARGET), BUILD);
        // a scratch copy of the lock with one checksum changed: another build
        let polars = crates.iter().find(|c| c.starts_with("polars-core ")).unwrap();
        let checksum = polars.rsplit(' ').next().unwrap();
        let edited = lock.replace(checksum, &"0".repeat(checksum.len()));
        assert_ne!(build_identity(&linked_crates(&edited, "stages"), BUILD_RUSTC, BUILD_TARGET), BUILD);
        // and another compiler
        assert_ne!(build_identity(&crates, "rustc 0.0.0", BUILD_TARGET), BUILD);
    }
}
