//! Every channel's schema resolves in the embedded descriptors, every `.proto`
//! message is used, one message per channel round-trips through an MCAP file and
//! decodes dynamically from the schema stored in that file (as Rerun and Foxglove
//! do), and field numbers never change (the committed snapshot).
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

use std::collections::BTreeSet;

use prost_reflect::{DescriptorPool, DynamicMessage, Value};
use sanerf::channels::proto::{self, ImageEntry, ImageManifest, StageEnd};
use sanerf::channels::{
    ALL, LogTarget, McapLog, RunMetadata, SANERF_DESCRIPTOR_SET, STAGE_END_TOPIC, schema_data,
};
use sanerf::stages::Stage;

#[test]
fn every_channel_resolves_and_every_message_is_used() {
    let ours = DescriptorPool::decode(SANERF_DESCRIPTOR_SET).unwrap();
    let mut used = BTreeSet::new();
    for spec in ALL {
        let data = schema_data(spec.schema)
            .unwrap_or_else(|| panic!("{}: no schema data for {}", spec.topic, spec.schema));
        let pool = DescriptorPool::decode(data.as_ref())
            .unwrap_or_else(|e| panic!("{}: {e}", spec.schema));
        let msg = pool
            .get_message_by_name(spec.schema)
            .unwrap_or_else(|| panic!("{}: {} not in its schema", spec.topic, spec.schema));
        // A used message uses its message-typed fields too.
        let mut stack = vec![msg];
        while let Some(m) = stack.pop() {
            if used.insert(m.full_name().to_owned()) {
                stack.extend(m.fields().filter_map(|f| f.kind().as_message().cloned()));
            }
        }
    }
    for m in ours.all_messages() {
        assert!(
            used.contains(m.full_name()),
            "{} is defined in schemas/sanerf but no channel uses it",
            m.full_name()
        );
    }
}

#[test]
fn one_message_per_channel_round_trips_and_decodes_dynamically() {
    let mut log = McapLog::new(LogTarget::Memory, RunMetadata::default());
    let mut w = log.begin(Stage::Ingest).unwrap();
    let raw = foxglove::messages::RawImage {
        frame_id: "cam00".into(),
        width: 2,
        height: 1,
        encoding: "rgb8".into(),
        step: 6,
        data: vec![1, 2, 3, 4, 5, 6].into(),
        ..Default::default()
    };
    w.write("/ingest/cam00/image", &raw).unwrap();
    let cal = foxglove::messages::CameraCalibration {
        frame_id: "cam00".into(),
        width: 2,
        height: 1,
        k: vec![10.0, 0.0, 0.5, 0.0, 10.0, 0.0, 0.0, 0.0, 1.0],
        ..Default::default()
    };
    w.write("/ingest/cam00/calibration", &cal).unwrap();
    let manifest = ImageManifest {
        scene: "s".into(),
        images: vec![ImageEntry {
            index: 0,
            file: "a.png".into(),
            split: "test".into(),
            ..Default::default()
        }],
        ..Default::default()
    };
    w.write("/ingest/manifest", &manifest).unwrap();
    let features = proto::SiftFeatures {
        camera: 0,
        x: vec![1.5],
        y: vec![2.5],
        size: vec![3.0],
        angle: vec![90.0],
        response: vec![0.1],
        octave: vec![1],
        descriptors: vec![0; 512],
        ..Default::default()
    };
    w.write("/sift_triplets/cam00/features", &features).unwrap();
    let pairs = proto::PairMatches {
        verification: "fundamental".into(),
        pairs: vec![proto::PairMatch {
            i: 0,
            j: 1,
            kp_i: vec![4],
            kp_j: vec![5],
            inlier: vec![true],
        }],
        ..Default::default()
    };
    w.write("/sift_triplets/pairs", &pairs).unwrap();
    let triplets = proto::TripletMatches {
        triplets: vec![proto::Triplet {
            anchor: 2,
            i: 0,
            j: 1,
            kp_anchor: vec![7],
            kp_i: vec![4],
            kp_j: vec![5],
        }],
        ..Default::default()
    };
    w.write("/sift_triplets/triplets", &triplets).unwrap();
    let selection = proto::ReferenceSelection {
        reference: 2,
        hops: vec![1, 1, 0],
        duplicate_of: vec![-1; 3],
        ..Default::default()
    };
    w.write("/reference_frame/selection", &selection).unwrap();
    let tf = foxglove::messages::FrameTransforms {
        transforms: vec![foxglove::messages::FrameTransform {
            parent_frame_id: "reference".into(),
            child_frame_id: "cam01".into(),
            ..Default::default()
        }],
    };
    w.write("/pose_net/tf", &tf).unwrap();
    w.write("/metrics/aligned_tf", &tf).unwrap();
    let stats = proto::RayBatchStats {
        step: 3,
        frames: vec![2, 0, 1],
        pixel_rays: 768,
        correspondences: 20,
    };
    w.write("/ray_batch/stats", &stats).unwrap();
    for topic in [
        "/loss/total",
        "/loss/pr",
        "/loss/l3d",
        "/loss/lr",
        "/loss/interlevel",
        "/loss/distortion",
        "/metrics/train_psnr",
        "/metrics/rays_per_s",
        "/metrics/test_psnr",
        "/metrics/test_ssim",
        "/metrics/ate",
        "/metrics/ate_sanerf_code",
        "/metrics/rot_err_deg",
        "/metrics/rpe_t",
        "/metrics/rpe_rot_deg",
    ] {
        w.write(
            topic,
            &proto::Scalar {
                step: 3,
                value: 0.5,
            },
        )
        .unwrap();
    }
    let errors = proto::CameraErrors {
        step: 3,
        is_test: vec![true, false],
        position_error: vec![0.1, 0.2],
        rotation_error_deg: vec![1.0, 2.0],
    };
    w.write("/metrics/cameras", &errors).unwrap();
    let poses = foxglove::messages::PosesInFrame {
        frame_id: "reference".into(),
        poses: vec![foxglove::messages::Pose::default(); 2],
        ..Default::default()
    };
    w.write("/metrics/poses", &poses).unwrap();
    w.write("/pose_net/trajectory", &poses).unwrap();
    let line = foxglove::messages::Log {
        level: foxglove::messages::log::Level::Info as i32,
        message: "step 3: loss 0.5".into(),
        name: "sanerf".into(),
        ..Default::default()
    };
    w.write("/pipeline/log", &line).unwrap();
    let cloud = sanerf::channels::messages::point_cloud(
        &[glam::Vec3::new(0.5, -1.0, 2.0)],
        &[glam::Vec3::new(1.0, 0.0, 0.5)],
        "reference",
    );
    w.write("/render/keypoints3d", &cloud).unwrap();
    // sanerf-render's file.
    w.write("/render/path/poses", &poses).unwrap();
    let frame = foxglove::messages::RawImage {
        width: 1,
        height: 1,
        encoding: "rgb8".into(),
        step: 3,
        data: vec![1, 2, 3].into(),
        ..Default::default()
    };
    w.write("/render/cam00/image", &frame).unwrap();
    w.write("/render/cam00/rgb", &frame).unwrap();
    w.write("/render/path/image", &frame).unwrap();
    log.end(w, "", 0).unwrap();
    let bytes = log.memory_file(Stage::Ingest).unwrap();

    let summary = mcap::Summary::read(bytes)
        .unwrap()
        .expect("the file has a summary");
    let topics: BTreeSet<&str> = summary
        .channels
        .values()
        .map(|c| c.topic.as_str())
        .collect();
    let written: BTreeSet<&str> = ALL.iter().map(|c| c.topic).collect();
    let normalised: BTreeSet<String> = topics.iter().map(|t| t.replace("cam00", "camNN")).collect();
    assert_eq!(
        normalised,
        written.iter().map(|t| (*t).to_owned()).collect(),
        "one message per channel"
    );

    let mut checked = 0;
    for msg in mcap::MessageStream::new(bytes).unwrap() {
        let msg = msg.unwrap();
        let schema = msg.channel.schema.as_ref().unwrap();
        assert_eq!(schema.encoding, "protobuf");
        assert_eq!(msg.channel.message_encoding, "protobuf");
        let pool = DescriptorPool::decode(schema.data.as_ref()).unwrap();
        let desc = pool.get_message_by_name(&schema.name).unwrap();
        let dynamic = DynamicMessage::decode(desc, msg.data.as_ref()).unwrap();
        let field = |name: &str| dynamic.get_field_by_name(name).map(|v| v.into_owned());
        match msg.channel.topic.as_str() {
            "/ingest/cam00/image"
            | "/render/cam00/image"
            | "/render/cam00/rgb"
            | "/render/path/image" => {
                assert_eq!(field("encoding"), Some(Value::String("rgb8".into())));
            }
            "/ingest/cam00/calibration" => assert_eq!(field("width"), Some(Value::U32(2))),
            "/ingest/manifest" => {
                let Some(Value::List(images)) = field("images") else {
                    panic!("no images field")
                };
                let Value::Message(entry) = &images[0] else {
                    panic!("not a message")
                };
                assert_eq!(
                    entry.get_field_by_name("split").map(|v| v.into_owned()),
                    Some(Value::String("test".into()))
                );
            }
            "/sift_triplets/cam00/features" => {
                assert_eq!(field("x"), Some(Value::List(vec![Value::F32(1.5)])));
            }
            "/sift_triplets/pairs" => assert_eq!(
                field("verification"),
                Some(Value::String("fundamental".into()))
            ),
            "/sift_triplets/triplets" => {
                let Some(Value::List(t)) = field("triplets") else {
                    panic!("no triplets")
                };
                let Value::Message(t) = &t[0] else {
                    panic!("not a message")
                };
                assert_eq!(
                    t.get_field_by_name("anchor").map(|v| v.into_owned()),
                    Some(Value::U32(2))
                );
            }
            "/reference_frame/selection" => assert_eq!(
                field("hops"),
                Some(Value::List(vec![
                    Value::I32(1),
                    Value::I32(1),
                    Value::I32(0)
                ]))
            ),
            "/pipeline/stage_secs" => {
                // Written by `end`: the stage's wall time.
                let Some(Value::F64(secs)) = field("value") else {
                    panic!("no value")
                };
                assert!(secs.is_finite() && secs >= 0.0, "{secs}");
            }
            STAGE_END_TOPIC => {
                assert_eq!(field("stage"), Some(Value::String("ingest".into())));
                assert_eq!(field("message_count"), Some(Value::U64(35)));
            }
            "/pose_net/tf" | "/metrics/aligned_tf" => {
                let Some(Value::List(t)) = field("transforms") else {
                    panic!("no transforms")
                };
                assert_eq!(t.len(), 1);
            }
            "/ray_batch/stats" => assert_eq!(field("pixel_rays"), Some(Value::U32(768))),
            "/metrics/cameras" => assert_eq!(
                field("rotation_error_deg"),
                Some(Value::List(vec![Value::F64(1.0), Value::F64(2.0)]))
            ),
            "/pipeline/log" => {
                assert_eq!(
                    field("message"),
                    Some(Value::String("step 3: loss 0.5".into()))
                );
            }
            "/render/keypoints3d" => {
                assert_eq!(field("point_stride"), Some(Value::U32(16)));
                let Some(Value::List(f)) = field("fields") else {
                    panic!("no fields")
                };
                assert_eq!(f.len(), 7, "x y z red green blue alpha");
            }
            "/metrics/poses" | "/render/path/poses" | "/pose_net/trajectory" => {
                let Some(Value::List(p)) = field("poses") else {
                    panic!("no poses")
                };
                assert_eq!(p.len(), 2);
            }
            t if t.starts_with("/loss/") || t.starts_with("/metrics/") => {
                assert_eq!(field("value"), Some(Value::F64(0.5)), "{t}");
            }
            other => panic!("unexpected topic {other}"),
        }
        checked += 1;
    }
    assert_eq!(checked, 36);
    // The header profile and the config metadata are there too.
    let _ = StageEnd::default();
    assert!(
        summary
            .metadata_indexes
            .iter()
            .any(|m| m.name == "sanerf.config")
    );
    assert!(
        summary
            .metadata_indexes
            .iter()
            .any(|m| m.name == "sanerf.stage_end.ingest")
    );
}

/// `(message, field, number, type)` of every sanerf field: a field is never renumbered or retyped.
#[test]
fn schema_evolution_guard() {
    let pool = DescriptorPool::decode(SANERF_DESCRIPTOR_SET).unwrap();
    let mut lines = Vec::new();
    for m in pool.all_messages() {
        for f in m.fields() {
            let card = if f.is_list() { "repeated " } else { "" };
            lines.push(format!(
                "{} {} = {} {card}{:?}",
                m.full_name(),
                f.name(),
                f.number(),
                f.kind()
            ));
        }
    }
    lines.sort();
    let current = lines.join("\n") + "\n";
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("schemas/snapshot.txt");
    if std::env::var_os("UPDATE_SNAPSHOT").is_some() {
        std::fs::write(&path, &current).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    let old: BTreeSet<&str> = committed.lines().collect();
    let new: BTreeSet<&str> = current.lines().collect();
    let removed: Vec<&&str> = old.difference(&new).collect();
    assert!(
        removed.is_empty(),
        "fields renumbered, retyped or removed: {removed:?} (never renumber a field; add new ones)"
    );
    let added: Vec<&&str> = new.difference(&old).collect();
    assert!(
        added.is_empty(),
        "new fields {added:?}: run with UPDATE_SNAPSHOT=1 and commit schemas/snapshot.txt"
    );
}
