//! Runs the binary on `pipelines/smoke.toml` and compares a JSON summary of what
//! it wrote with `tests/golden/smoke.json` (regenerate with `UPDATE_GOLDEN=1`).
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use common::{run_ok, temp_dir};
use prost::Message as _;
use sanerf::channels::proto::ImageManifest;
use sanerf::channels::read_stage_file;
use sanerf::stages::Stage;

fn summary(run_dir: &Path) -> serde_json::Value {
    let path = run_dir.join("00_ingest.mcap");
    let bytes = std::fs::read(&path).unwrap();
    let s = mcap::Summary::read(&bytes).unwrap().expect("summary");
    let mut topics = BTreeMap::new();
    let stats = s.stats.as_ref().expect("statistics");
    for (id, ch) in &s.channels {
        let count = stats.channel_message_counts.get(id).copied().unwrap_or(0);
        topics.insert(
            ch.topic.clone(),
            serde_json::json!({
                "schema": ch.schema.as_ref().map(|s| s.name.clone()),
                "encoding": ch.message_encoding,
                "count": count,
            }),
        );
    }
    let record = read_stage_file(&path, Stage::Ingest, None).unwrap();
    let manifest = ImageManifest::decode(
        record
            .on("/ingest/manifest")
            .next()
            .unwrap()
            .data
            .as_slice(),
    )
    .unwrap();
    let images: Vec<serde_json::Value> = manifest
        .images
        .iter()
        .map(|e| {
            serde_json::json!({
                "file": e.file, "sha256": e.sha256, "split": e.split, "size": [e.width, e.height],
                "source_size": [e.source_width, e.source_height], "intrinsics": e.intrinsics_source,
            })
        })
        .collect();
    let mean: Vec<f64> = (0..manifest.images.len())
        .map(|i| {
            let m = record
                .on(&format!("/ingest/cam{i:02}/image"))
                .next()
                .unwrap();
            let img = foxglove::messages::RawImage::decode(m.data.as_slice()).unwrap();
            let sum: u64 = img.data.iter().map(|&b| u64::from(b)).sum();
            (sum as f64 / img.data.len() as f64 * 100.0).round() / 100.0
        })
        .collect();
    let sift = read_stage_file(
        &run_dir.join("01_sift_triplets.mcap"),
        Stage::SiftTriplets,
        None,
    )
    .unwrap();
    let sift = sanerf::stages::sift_triplets::restore(&sift, &path, manifest.images.len()).unwrap();
    let reference = read_stage_file(
        &run_dir.join("02_reference_frame.mcap"),
        Stage::ReferenceFrame,
        None,
    )
    .unwrap();
    let reference = sanerf::stages::reference_frame::restore(&reference, &path).unwrap();
    let keypoints: Vec<usize> = sift.features.0.iter().map(|f| f.keypoints.len()).collect();
    let verified: usize = sift.pairs.pairs.iter().map(|p| p.inliers()).sum();
    let mut metadata: Vec<String> = s.metadata_indexes.iter().map(|m| m.name.clone()).collect();
    metadata.sort();
    serde_json::json!({
        "profile": "sanerf",
        "topics": topics,
        "metadata": metadata,
        "format": manifest.format,
        "images": images,
        "mean_pixel": mean,
        "stage_end": { "stage": record.end.stage, "message_count": record.end.message_count },
        "sift_triplets": {
            "keypoints": keypoints,
            "pairs": sift.pairs.pairs.len(),
            "verified_matches": verified,
            "triplets": sift.triplets.0.len(),
        },
        "reference_frame": {
            "reference": reference.0.reference,
            "hops": reference.0.hops,
            "uncovered": reference.0.uncovered,
        },
    })
}

#[test]
fn smoke_pipeline_matches_golden() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = temp_dir("smoke");
    let run_dir = dir.join("run");
    run_ok(&[
        root.join("pipelines/smoke.toml").to_str().unwrap(),
        "--run-dir",
        run_dir.to_str().unwrap(),
    ]);
    let bytes = std::fs::read(run_dir.join("00_ingest.mcap")).unwrap();
    assert_eq!(&bytes[..8], mcap::MAGIC);
    let got = summary(&run_dir);
    let golden = root.join("tests/golden/smoke.json");
    if std::env::var_os("UPDATE_GOLDEN").is_some() {
        std::fs::write(&golden, serde_json::to_string_pretty(&got).unwrap() + "\n").unwrap();
    }
    let want: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&golden).unwrap()).unwrap();
    assert_eq!(
        got, want,
        "run with UPDATE_GOLDEN=1 if the change is intended"
    );
    // The resolved config is logged with the run.
    assert!(
        std::fs::read_to_string(run_dir.join("pipeline.resolved.toml"))
            .unwrap()
            .contains("[ingest]")
    );
}
