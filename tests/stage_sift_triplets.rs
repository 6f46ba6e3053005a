//! Stages `sift_triplets` and `reference_frame` on the shipped scene: the systems
//! on a World with an in-memory log, determinism, textureless and duplicated
//! images, and (ignored: needs ../shared/data) accuracy against reference poses.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

use std::path::{Path, PathBuf};

use bevy_ecs::world::World;
use sanerf::app::{Preprocess, preprocess_schedule};
use sanerf::channels::{LogTarget, McapLog, RunMetadata, read_stage};
use sanerf::geom::{fundamental_from_poses, symmetric_epipolar_distance};
use sanerf::stages::ingest::{self, Images, IngestConfig, IngestOutput, TrainImage};
use sanerf::stages::reference_frame::{
    self, ReferenceFrame, ReferenceFrameConfig, select_reference_frame,
};
use sanerf::stages::sift_triplets::{
    self, Features, PairMatches, SiftTripletsConfig, Triplets, duplicates,
};
use sanerf::stages::{RunPlan, RunStatus, Stage};

fn scene() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/fern_small")
}

fn ingest_scene(path: &Path) -> IngestOutput {
    ingest::ingest(
        &IngestConfig {
            path: path.to_owned(),
            ..IngestConfig::default()
        },
        &|| {},
    )
    .unwrap()
}

#[test]
fn systems_write_outputs_and_messages_that_restore() {
    let out = ingest_scene(&scene());
    let mut world = World::new();
    world.insert_resource(out.images.clone());
    world.insert_resource(out.intrinsics.clone());
    world.insert_resource(SiftTripletsConfig::default());
    world.insert_resource(ReferenceFrameConfig::default());
    world.insert_resource(McapLog::new(LogTarget::Memory, RunMetadata::default()));
    world.insert_resource(RunPlan {
        first: Stage::SiftTriplets,
        last: Stage::ReferenceFrame,
    });
    world.insert_resource(RunStatus::default());
    world.add_schedule(preprocess_schedule());
    world.run_schedule(Preprocess);
    if let Some((stage, e)) = &world.resource::<RunStatus>().failure {
        panic!("{stage}: {e}");
    }
    let features = world.resource::<Features>();
    assert_eq!(features.0.len(), 20);
    assert!(
        features
            .0
            .iter()
            .all(|f| f.keypoints.len() > 50 && f.descriptors.len() == 128 * f.keypoints.len())
    );
    let pairs = world.resource::<PairMatches>();
    assert_eq!(pairs.pairs.len(), 190, "every unordered pair once");
    assert!(pairs.pairs.iter().all(|p| p.i < p.j));
    let frame = world.resource::<ReferenceFrame>();
    assert!(frame.0.uncovered.is_empty(), "{:?}", frame.0);
    eprintln!(
        "fern_small: reference {} with scores {:?}",
        frame.0.reference,
        frame.0.candidates[frame.index()]
    );

    let log = world.resource::<McapLog>();
    let record = read_stage(
        log.memory_file(Stage::SiftTriplets).unwrap(),
        Path::new("m"),
        Stage::SiftTriplets,
        None,
    )
    .unwrap();
    let restored = sift_triplets::restore(&record, Path::new("m"), 20).unwrap();
    assert_eq!(&restored.features, features);
    assert_eq!(&restored.pairs, pairs);
    assert_eq!(&restored.triplets, world.resource::<Triplets>());
    let record = read_stage(
        log.memory_file(Stage::ReferenceFrame).unwrap(),
        Path::new("m"),
        Stage::ReferenceFrame,
        None,
    )
    .unwrap();
    assert_eq!(
        &reference_frame::restore(&record, Path::new("m")).unwrap(),
        frame
    );
}

#[test]
fn counts_are_identical_from_run_to_run_and_across_thread_counts() {
    let images = ingest_scene(&scene()).images;
    let images = Images(images.0[..8].to_vec());
    let cfg = SiftTripletsConfig::default();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| sift_triplets::sift_triplets(&images, None, &cfg, &|| {}).unwrap())
    };
    let a = run(1);
    let b = run(2);
    let c = run(2);
    assert_eq!(a, b, "1 thread and 2 threads differ");
    assert_eq!(b, c, "two runs differ");
}

#[test]
fn a_textureless_image_has_no_features_and_a_clear_coverage_error() {
    let mut images = ingest_scene(&scene()).images;
    images.0.truncate(6);
    let (w, h) = (images.0[0].width, images.0[0].height);
    images.0[3] = TrainImage {
        width: w,
        height: h,
        rgb: vec![128; (w * h * 3) as usize],
    };
    let out = sift_triplets::sift_triplets(&images, None, &SiftTripletsConfig::default(), &|| {})
        .unwrap();
    assert!(out.features.0[3].keypoints.is_empty());
    let dup = duplicates(&images);
    let err = select_reference_frame(
        6,
        &out.pairs,
        &out.triplets,
        &dup,
        &ReferenceFrameConfig::default(),
    )
    .unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("[3]") && msg.contains("not covered"), "{msg}");
}

#[test]
fn duplicated_images_are_handled_and_reported() {
    let mut images = ingest_scene(&scene()).images;
    images.0.truncate(6);
    images.0[4] = images.0[1].clone();
    let out = sift_triplets::sift_triplets(&images, None, &SiftTripletsConfig::default(), &|| {})
        .unwrap();
    let dup = duplicates(&images);
    assert_eq!(dup[4], Some(1));
    let pair = out.pairs.get(1, 4).unwrap();
    assert!(
        !pair.matches.is_empty() && pair.inliers() == 0,
        "the duplicate pair must not be verified"
    );
    let frame = select_reference_frame(
        6,
        &out.pairs,
        &out.triplets,
        &dup,
        &ReferenceFrameConfig::default(),
    )
    .unwrap();
    assert_eq!(frame.0.duplicate_of, vec![-1, -1, -1, -1, 1, -1]);
}

/// Median symmetric epipolar distance of the verified matches under the reference poses.
/// The stage at its defaults on an ingested scene, its pairs verified with the lenses modelled.
fn sift_with_lenses(out: &IngestOutput) -> sift_triplets::SiftOutput {
    sift_triplets::sift_triplets(
        &out.images,
        Some(&out.intrinsics),
        &SiftTripletsConfig::default(),
        &|| {},
    )
    .unwrap()
}

fn epipolar_median(out: &IngestOutput, pairs: &PairMatches, features: &Features) -> (f64, usize) {
    let mut d = Vec::new();
    for p in &pairs.pairs {
        let (i, j) = (p.i as usize, p.j as usize);
        let (Some(pi), Some(pj)) = (out.reference.poses[i], out.reference.poses[j]) else {
            continue;
        };
        let f = fundamental_from_poses(&out.intrinsics.0[i], &pi, &out.intrinsics.0[j], &pj);
        for (m, &ok) in p.matches.iter().zip(&p.inlier) {
            if ok {
                // The reference poses hold for the pixels with the lens distortion undone.
                let at = |k: usize, kp: sanerf::stages::sift_triplets::Keypoint| {
                    let p = out.intrinsics.0[k].undistorted_pixel(f64::from(kp.x), f64::from(kp.y));
                    [p.x, p.y]
                };
                let a = features.0[i].keypoints[m[0] as usize];
                let b = features.0[j].keypoints[m[1] as usize];
                d.push(symmetric_epipolar_distance(&f, at(i, a), at(j, b)));
            }
        }
    }
    d.sort_by(f64::total_cmp);
    (d.get(d.len() / 2).copied().unwrap_or(f64::NAN), d.len())
}

#[test]
#[ignore = "needs ../shared/data"]
fn shared_scenes_epipolar_accuracy() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    let mut failures = Vec::new();
    eprintln!(
        "| scene | images | verified matches | median sym. epipolar px | reference | covered |"
    );
    for (scene, must) in [
        ("fern", true),
        ("flower", true),
        ("Herz-Jesu-P8", true),
        ("fountain-P11", true),
        ("dtu_scan24", false),
        ("templeRing", false),
    ] {
        let out = ingest_scene(&root.join(scene));
        let sift = sift_with_lenses(&out);
        let (median, count) = epipolar_median(&out, &sift.pairs, &sift.features);
        let n = out.images.0.len();
        let cfg = ReferenceFrameConfig {
            allow_uncovered: true,
            ..ReferenceFrameConfig::default()
        };
        let frame = select_reference_frame(
            n,
            &sift.pairs,
            &sift.triplets,
            &duplicates(&out.images),
            &cfg,
        );
        let (reference, covered) = frame.map_or(("none".into(), 0), |f| {
            (f.0.reference.to_string(), n - f.0.uncovered.len())
        });
        eprintln!("| {scene} | {n} | {count} | {median:.3} | {reference} | {covered}/{n} |");
        if must && median.partial_cmp(&1.0) != Some(std::cmp::Ordering::Less) {
            failures.push(format!("{scene}: {median:.3} px"));
        }
    }
    assert!(
        failures.is_empty(),
        "median epipolar distance above 1 px: {failures:?}"
    );
}

/// The generated scene's images agree with its poses: SIFT matches between its views satisfy
/// the epipolar geometry of the written poses and intrinsics to well under a pixel, and every
/// view is covered. This checks the generator (and its conventions) that training tests use.
#[test]
fn generated_scene_matches_satisfy_its_exact_epipolar_geometry() {
    let dir = std::env::temp_dir().join(format!("sanerf-synth-{}", std::process::id()));
    let scene = sanerf::synth::Scene::new(sanerf::synth::SceneSpec::default());
    scene.write(&dir).unwrap();
    let out = ingest_scene(&dir);
    assert_eq!(out.images.0.len(), 8);
    let sift = sift_with_lenses(&out);
    let (median, count) = epipolar_median(&out, &sift.pairs, &sift.features);
    eprintln!(
        "generated scene: {count} verified matches, median symmetric epipolar distance {median:.3} px"
    );
    assert!(count > 100, "only {count} verified matches");
    assert!(
        median < 0.5,
        "median symmetric epipolar distance {median:.3} px"
    );
    let frame = select_reference_frame(
        8,
        &sift.pairs,
        &sift.triplets,
        &duplicates(&out.images),
        &ReferenceFrameConfig::default(),
    )
    .unwrap();
    assert!(frame.0.uncovered.is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}
