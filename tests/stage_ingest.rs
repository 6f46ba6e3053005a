//! Stage `ingest`: the system on a World with an in-memory log, and every scene
//! format against a synthetic scene whose poses and intrinsics are known exactly.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

mod common;

use bevy_ecs::world::World;
use common::{Synthetic, temp_dir};
use sanerf::app::{Preprocess, preprocess_schedule};
use sanerf::channels::{LogTarget, McapLog, RunMetadata, read_stage};
use sanerf::formats::SceneFormat;
use sanerf::stages::ingest::{self, Images, IngestConfig, Intrinsics, ReferencePoses, Split};
use sanerf::stages::{RunPlan, RunStatus, Stage};

fn config(path: &std::path::Path) -> IngestConfig {
    IngestConfig {
        path: path.to_owned(),
        ..IngestConfig::default()
    }
}

/// Runs only the ingest set, on a world holding only its inputs.
fn run_stage(cfg: IngestConfig) -> World {
    let mut world = World::new();
    world.insert_resource(cfg);
    world.insert_resource(McapLog::new(LogTarget::Memory, RunMetadata::default()));
    world.insert_resource(RunPlan {
        first: Stage::Ingest,
        last: Stage::Ingest,
    });
    world.insert_resource(RunStatus::default());
    world.add_schedule(preprocess_schedule());
    world.run_schedule(Preprocess);
    if let Some((stage, e)) = &world.resource::<RunStatus>().failure {
        panic!("stage {stage} failed: {e}");
    }
    world
}

#[test]
fn ingest_system_writes_resources_and_messages() {
    let truth = Synthetic::new(9, 40, 30);
    let dir = temp_dir("stage_ingest_system");
    truth.write_poses_json(&dir);
    let world = run_stage(IngestConfig {
        width: Some(20),
        ..config(&dir)
    });

    let images = world.resource::<Images>();
    assert_eq!(images.0.len(), 9);
    assert!(
        images
            .0
            .iter()
            .all(|i| i.width == 20 && i.height == 15 && i.rgb.len() == 20 * 15 * 3)
    );
    let k = &world.resource::<Intrinsics>().0[0];
    assert!((k.fx - truth.camera.fx / 2.0).abs() < 1e-9, "{k:?}");
    assert!(
        (k.cx - ((truth.camera.cx + 0.5) / 2.0 - 0.5)).abs() < 1e-9,
        "{k:?}"
    );
    assert_eq!(world.resource::<Split>().test(), vec![0, 8]);
    let reference = &world.resource::<ReferencePoses>().poses;
    assert!(
        reference
            .iter()
            .zip(&truth.poses)
            .all(|(r, t)| r.is_some_and(|r| r.abs_diff_eq(*t, 1e-12)))
    );

    // The stage file: 9 images + 9 calibrations + manifest, then StageEnd; it restores exactly.
    let log = world.resource::<McapLog>();
    let bytes = log.memory_file(Stage::Ingest).expect("no ingest file");
    let record = read_stage(bytes, std::path::Path::new("mem"), Stage::Ingest, None).unwrap();
    assert_eq!(record.on("/ingest/cam03/image").count(), 1);
    assert_eq!(record.on("/ingest/manifest").count(), 1);
    assert_eq!(record.end.stage, "ingest");
    let restored = ingest::restore(&record, std::path::Path::new("mem")).unwrap();
    assert_eq!(&restored.images, images);
    assert_eq!(&restored.intrinsics, world.resource::<Intrinsics>());
    assert_eq!(&restored.split, world.resource::<Split>());
    assert_eq!(&restored.reference, world.resource::<ReferencePoses>());
}

#[test]
fn every_format_reads_the_same_cameras() {
    let truth = Synthetic::new(6, 32, 24);
    type Writer = fn(&Synthetic, &std::path::Path);
    let formats: [(&str, SceneFormat, Writer); 5] = [
        (
            "poses_json",
            SceneFormat::PosesJson,
            Synthetic::write_poses_json,
        ),
        (
            "transforms",
            SceneFormat::Transforms,
            Synthetic::write_transforms,
        ),
        ("llff", SceneFormat::Llff, Synthetic::write_llff),
        (
            "colmap_txt",
            SceneFormat::Colmap,
            Synthetic::write_colmap_txt,
        ),
        (
            "colmap_bin",
            SceneFormat::Colmap,
            Synthetic::write_colmap_bin,
        ),
    ];
    for (name, format, write) in formats {
        let dir = temp_dir(&format!("format_{name}"));
        write(&truth, &dir);
        assert_eq!(
            sanerf::formats::detect(&dir),
            format,
            "{name}: detected format"
        );
        let out = ingest::ingest(&config(&dir), &|| {}).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(out.images.0.len(), 6, "{name}");
        for (i, (pose, want)) in out.reference.poses.iter().zip(&truth.poses).enumerate() {
            let pose = pose.unwrap_or_else(|| panic!("{name}: cam {i} has no pose"));
            assert!(
                pose.abs_diff_eq(*want, 1e-9),
                "{name}: cam {i}: {pose:?} != {want:?}"
            );
        }
        let k = &out.intrinsics.0[0];
        let want = &truth.camera;
        // LLFF stores one focal length and a centred principal point.
        let (cx, cy) = if format == SceneFormat::Llff {
            (15.5, 11.5)
        } else {
            (want.cx, want.cy)
        };
        for (got, exp, what) in [
            (k.fx, want.fx, "fx"),
            (k.fy, want.fy, "fy"),
            (k.cx, cx, "cx"),
            (k.cy, cy, "cy"),
        ] {
            assert!((got - exp).abs() < 1e-9, "{name}: {what} {got} != {exp}");
        }
        assert_eq!(
            out.images.0[2].rgb,
            truth.image(2).into_raw(),
            "{name}: pixels"
        );
    }
}

#[test]
fn plain_folder_needs_intrinsics_and_takes_them_from_config() {
    let truth = Synthetic::new(3, 16, 12);
    let dir = temp_dir("plain_folder");
    truth.write_images(&dir);
    let cfg = IngestConfig {
        images_dir: Some("images".into()),
        ..config(&dir)
    };
    let Err(e) = ingest::ingest(&cfg, &|| {}) else {
        panic!("a plain folder has no intrinsics")
    };
    assert!(
        e.to_string().contains("000.png") && e.to_string().contains("intrinsics"),
        "{e}"
    );
    let cfg = IngestConfig {
        fx: Some(20.0),
        ..cfg
    };
    let out = ingest::ingest(&cfg, &|| {}).unwrap();
    assert_eq!(out.manifest.format, "images");
    assert!(out.reference.poses.iter().all(Option::is_none));
    assert_eq!(out.manifest.images[1].intrinsics_source, "config");
    assert!((out.intrinsics.0[1].cx - 7.5).abs() < 1e-12);
}

#[test]
fn exif_orientation_and_focal_are_applied() {
    // A 16x8 JPEG with EXIF orientation 6 (rotate 90° clockwise) and a 35 mm focal of 36 mm.
    let dir = temp_dir("exif");
    let img = image::RgbImage::from_fn(16, 8, |x, _| {
        if x < 8 {
            image::Rgb([250, 0, 0])
        } else {
            image::Rgb([0, 0, 250])
        }
    });
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 95)
        .encode_image(&img)
        .unwrap();
    // TIFF (little-endian) IFD0 with Orientation = 6 and a pointer to an Exif IFD with FocalLengthIn35mmFilm = 36.
    let mut tiff: Vec<u8> = b"II*\x00\x08\x00\x00\x00".to_vec();
    tiff.extend(2u16.to_le_bytes());
    tiff.extend([0x12, 0x01, 3, 0, 1, 0, 0, 0, 6, 0, 0, 0]);
    tiff.extend([0x69, 0x87, 4, 0, 1, 0, 0, 0, 38, 0, 0, 0]);
    tiff.extend(0u32.to_le_bytes());
    tiff.extend(1u16.to_le_bytes());
    tiff.extend([0x05, 0xa4, 3, 0, 1, 0, 0, 0, 36, 0, 0, 0]);
    tiff.extend(0u32.to_le_bytes());
    let mut app1 = b"Exif\x00\x00".to_vec();
    app1.extend(&tiff);
    let mut file = jpeg[..2].to_vec();
    file.extend([0xff, 0xe1]);
    file.extend(u16::try_from(app1.len() + 2).unwrap().to_be_bytes());
    file.extend(&app1);
    file.extend(&jpeg[2..]);
    // Three copies: a scene needs a triplet.
    for name in ["a.jpg", "b.jpg", "c.jpg"] {
        std::fs::write(dir.join(name), &file).unwrap();
    }
    let cfg = IngestConfig {
        intrinsics: ingest::IntrinsicsSource::Exif,
        ..config(&dir)
    };
    let out = ingest::ingest(&cfg, &|| {}).unwrap();
    let im = &out.images.0[0];
    assert_eq!(
        (im.width, im.height),
        (8, 16),
        "orientation 6 swaps the axes"
    );
    // Rotated clockwise: the red left half is now on top.
    assert!(
        im.rgb[0] > 200 && im.rgb[2] < 60,
        "top-left pixel {:?}",
        &im.rgb[..3]
    );
    // 36 mm on 36 mm film: the focal length equals the long side.
    assert!(
        (out.intrinsics.0[0].fx - 16.0).abs() < 1e-9,
        "{:?}",
        out.intrinsics.0[0]
    );
}

#[test]
#[ignore = "needs ../shared/data"]
fn shared_fern_llff_and_poses_json_agree() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/fern");
    let a = ingest::ingest(
        &IngestConfig {
            format: SceneFormat::PosesJson,
            ..config(&root)
        },
        &|| {},
    )
    .unwrap();
    let b = ingest::ingest(
        &IngestConfig {
            format: SceneFormat::Llff,
            ..config(&root)
        },
        &|| {},
    )
    .unwrap();
    for (i, (p, q)) in a.reference.poses.iter().zip(&b.reference.poses).enumerate() {
        let (p, q) = (p.unwrap(), q.unwrap());
        assert!(p.abs_diff_eq(q, 1e-6), "cam {i}: {p:?} != {q:?}");
    }
    assert!((a.intrinsics.0[0].fx - b.intrinsics.0[0].fx).abs() < 1e-3);
}
