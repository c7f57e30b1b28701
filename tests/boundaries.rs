//! The engine knows pipelines, not railways: a test keeps the crates' boundaries.
//! - the domain (`stages`) depends on neither the engine nor the twin;
//! - the engine's modules reach the domain only through `stages::api` and the
//!   Parquet helpers of `stages::table`, and only `registry.rs` names the stage list;
//! - only the CLI edge (`main.rs`) calls the twin, and the checks against its truth
//!   (`stages::validation`, for `wheelrail validate`).

use std::path::Path;
use std::process::Command;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

#[test]
fn the_domain_depends_on_neither_the_engine_nor_the_twin() {
    let out = Command::new(env!("CARGO"))
        .args(["metadata", "--format-version", "1", "--no-deps", "--offline"])
        .current_dir(ROOT)
        .output()
        .expect("cargo metadata");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let stages = meta["packages"].as_array().unwrap().iter().find(|p| p["name"] == "stages").unwrap();
    let deps: Vec<&str> = stages["dependencies"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["name"].as_str().unwrap())
        .collect();
    assert!(
        !deps.contains(&"twin") && !deps.contains(&"wheelrail"),
        "stages depends on {deps:?}"
    );
}

#[test]
fn the_engine_sees_the_domain_only_through_its_interface() {
    for entry in std::fs::read_dir(Path::new(ROOT).join("src")).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        let text = std::fs::read_to_string(&path).unwrap();
        for (i, _) in text.match_indices("stages::") {
            let rest = &text[i + 8..];
            let allowed = rest.starts_with("api")
                || rest.starts_with("table::parquet_bytes")
                || rest.starts_with("table::read_parquet")
                || (name == "registry.rs" && rest.starts_with("registry"))
                || (name == "main.rs" && rest.starts_with("validation"));
            assert!(allowed, "{name} reaches into the domain: stages::{}", &rest[..rest.len().min(30)]);
        }
        if name != "main.rs" {
            assert!(!text.contains("twin::"), "{name} uses the twin; only the CLI edge may");
        }
    }
}
