//! The pure layers never import the ECS, MCAP or Rerun; only tools/sanerf-replay depends on rerun.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

use std::path::Path;

fn rust_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p);
        }
    }
}

#[test]
fn pure_layers_have_no_ecs_or_io_crates() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    for layer in ["geom", "metrics", "nn", "render"] {
        let dir = root.join("src").join(layer);
        if !dir.exists() {
            continue;
        }
        let mut files = Vec::new();
        rust_files(&dir, &mut files);
        for f in files {
            let text = std::fs::read_to_string(&f).unwrap();
            for banned in ["bevy_ecs", "mcap", "rerun", "std::fs"] {
                assert!(!text.contains(banned), "{} uses {banned}", f.display());
            }
        }
    }
}

#[test]
fn only_the_replay_tool_depends_on_rerun() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let manifest = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
    let deps = manifest.split("[dependencies]").nth(1).unwrap_or("");
    assert!(
        !deps.contains("rerun"),
        "the sanerf crate must not depend on rerun"
    );
    assert!(
        manifest.contains("default-members = [\".\"]"),
        "tools must stay out of default-members"
    );
}
