//! Every preset in `pipelines/` parses and validates, so that a typo in one that no test runs
//! (the real scenes' presets need ../shared) fails here and not in a user's hour-long run.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

use std::path::Path;

use sanerf::config::Pipeline;

#[test]
fn every_preset_parses_and_validates() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // The development scenes are not part of the project; the shipped one stands in for them.
    let scene = format!("ingest.path={:?}", root.join("scenes/fern_small"));
    let mut presets: Vec<_> = std::fs::read_dir(root.join("pipelines"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    presets.sort();
    assert!(presets.len() >= 9, "{presets:?}");
    for path in &presets {
        let pipeline = Pipeline::load(path, std::slice::from_ref(&scene))
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let stem = path.file_stem().unwrap().to_string_lossy();
        assert_eq!(pipeline.name(), stem, "{}", path.display());
    }
}
