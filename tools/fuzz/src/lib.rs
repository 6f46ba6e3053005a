//! The bodies of the fuzz targets, shared by `fuzz_targets/*.rs` (libFuzzer, nightly)
//! and `tests/fuzz_corpus.rs` of the main crate, which replays the checked-in corpus and
//! every regression input on stable in the ordinary test run. Each function takes any
//! bytes and must return without panicking.
#![allow(clippy::unwrap_used, reason = "a fuzz target's failure is a panic")]

use sanerf::channels::{read_stage, scan, scan_marks};
use sanerf::config::Pipeline;
use sanerf::formats::{SceneFormat, read_scene};
use sanerf::stages::metrics::load_checkpoint;
use sanerf::stages::{Stage, ingest, reference_frame, sift_triplets};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The pipeline config parser: any text, with an optional `--set` override on its first
/// line (`#set key=value`), must parse and validate or give an error; never panic.
pub fn config(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let (overrides, body) = match text.strip_prefix("#set ") {
        Some(rest) => {
            let (line, body) = rest.split_once('\n').unwrap_or((rest, ""));
            (vec![line.to_owned()], body)
        }
        None => (Vec::new(), text),
    };
    if let Ok(p) = Pipeline::from_toml(body, Path::new("fuzz.toml"), &overrides) {
        // What parses must round-trip through the resolved config a run logs.
        let again = Pipeline::from_toml(&p.to_toml(), Path::new("resolved.toml"), &[]);
        assert!(
            again.is_ok(),
            "the resolved config does not parse: {again:?}"
        );
        let _ = p.stage_hashes();
    }
}

/// One scene folder per process, with the good images (8x8 PNGs).
fn root() -> &'static Path {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("sanerf-fuzz-{}", std::process::id()));
        let images = dir.join("images");
        std::fs::create_dir_all(&images).expect("temp dir");
        std::fs::create_dir_all(dir.join("sparse/0")).expect("temp dir");
        // An 8x8 grey PNG.
        for name in ["000.png", "001.png", "002.png"] {
            std::fs::write(images.join(name), include_bytes!("../assets/grey_8x8.png"))
                .expect("image");
        }
        dir
    })
}

const GOOD_CAMERAS_TXT: &str = "1 PINHOLE 8 8 10 10 4 4\n";
const GOOD_IMAGES_TXT: &str = "1 1 0 0 0 0 0 0 1 000.png\n\n2 1 0 0 0 1 0 0 1 001.png\n\n";

/// The scene importers: the first byte picks a scene file (poses_bounds.npy, COLMAP
/// cameras.txt / images.txt / cameras.bin / images.bin, transforms.json, poses.json, a
/// TUM trajectory), the rest is its content. It is written into a scene folder beside
/// three good images and the other files of a good model, then read as ingest reads it.
pub fn pose_files(data: &[u8]) {
    let Some((&which, content)) = data.split_first() else {
        return;
    };
    let root = root();
    for f in [
        "poses_bounds.npy",
        "transforms.json",
        "poses.json",
        "sparse/0/cameras.txt",
        "sparse/0/images.txt",
        "sparse/0/cameras.bin",
        "sparse/0/images.bin",
    ] {
        let _ = std::fs::remove_file(root.join(f));
    }
    let write = |name: &str, bytes: &[u8]| std::fs::write(root.join(name), bytes).expect("write");
    let format = match which % 7 {
        0 => {
            write("poses_bounds.npy", content);
            SceneFormat::Llff
        }
        1 => {
            write("sparse/0/cameras.txt", content);
            write("sparse/0/images.txt", GOOD_IMAGES_TXT.as_bytes());
            SceneFormat::Colmap
        }
        2 => {
            write("sparse/0/cameras.txt", GOOD_CAMERAS_TXT.as_bytes());
            write("sparse/0/images.txt", content);
            SceneFormat::Colmap
        }
        3 => {
            // Both binary files from one input, split at its first byte's offset.
            let at = content
                .first()
                .map_or(0, |&b| usize::from(b))
                .min(content.len());
            write("sparse/0/cameras.bin", &content[..at]);
            write("sparse/0/images.bin", &content[at..]);
            SceneFormat::Colmap
        }
        4 => {
            write("transforms.json", content);
            SceneFormat::Transforms
        }
        5 => {
            write("poses.json", content);
            SceneFormat::PosesJson
        }
        _ => {
            if let Ok(text) = std::str::from_utf8(content) {
                let _ = sanerf::formats::export::parse_tum(text);
            }
            return;
        }
    };
    if let Ok(scene) = read_scene(root, format, None) {
        for frame in &scene.frames {
            if let Some(cam) = &frame.intrinsics {
                assert!(cam.fx.is_finite() && cam.fx > 0.0, "{cam:?}");
            }
            if let Some(pose) = &frame.world_from_camera {
                assert!(pose.is_finite(), "{pose:?}");
            }
        }
    }
}

fn checkpoint_path() -> &'static Path {
    static PATH: OnceLock<PathBuf> = OnceLock::new();
    PATH.get_or_init(|| {
        std::env::temp_dir().join(format!("sanerf-fuzz-ckpt-{}.mcap", std::process::id()))
    })
}

/// The resume reader: any bytes as a stage file (the first byte picks the stage) go
/// through `read_stage` and, when they read as complete, the stage's `restore`; as a
/// checkpoint they go through `load_checkpoint`; and the replay scan reads them. Each
/// must return a result or an error, never panic or run out of memory.
pub fn mcap_resume(data: &[u8]) {
    let Some((&which, bytes)) = data.split_first() else {
        return;
    };
    let path = Path::new("fuzz.mcap");
    let _ = scan(bytes);
    let _ = scan_marks(bytes);
    match which % 4 {
        0 => {
            if let Ok(record) = read_stage(bytes, path, Stage::Ingest, None) {
                let _ = ingest::restore(&record, path);
            }
        }
        1 => {
            if let Ok(record) = read_stage(bytes, path, Stage::SiftTriplets, None) {
                let _ = sift_triplets::restore(&record, path, 3);
            }
        }
        2 => {
            if let Ok(record) = read_stage(bytes, path, Stage::ReferenceFrame, None) {
                let _ = reference_frame::restore(&record, path);
            }
        }
        _ => {
            std::fs::write(checkpoint_path(), bytes).expect("write");
            let _ = load_checkpoint(checkpoint_path());
        }
    }
}
