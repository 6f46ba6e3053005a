//! Bad input gives a one-line error that names the file or key, a non-zero exit,
//! no panic, and leaves earlier runs' files untouched.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

mod common;

use std::path::{Path, PathBuf};

use common::{Synthetic, pipeline, run, run_ok, temp_dir};

struct Case {
    name: &'static str,
    /// Text that the error must contain (the file or the key).
    names: String,
    args: Vec<String>,
}

/// Every file under `dir` with its bytes.
fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.is_dir() {
            out.extend(snapshot(&p));
        } else {
            out.push((p.clone(), std::fs::read(&p).unwrap()));
        }
    }
    out.sort();
    out
}

#[test]
fn bad_inputs_fail_cleanly() {
    let dir = temp_dir("bad_inputs");
    let runs = dir.join("runs");
    let good_scene = dir.join("good");
    Synthetic::new(3, 16, 12).write_poses_json(&good_scene);
    // An earlier, good run whose files must stay untouched.
    let good = pipeline(&dir, &good_scene, "");
    let earlier = runs.join("earlier");
    run_ok(&[
        good.to_str().unwrap(),
        "--run-dir",
        earlier.to_str().unwrap(),
    ]);
    let before = snapshot(&runs);

    let scene_with = |name: &str, file: &str, bytes: &[u8]| -> PathBuf {
        let s = dir.join(name);
        Synthetic::new(3, 16, 12).write_poses_json(&s);
        std::fs::write(s.join("images").join(file), bytes).unwrap();
        s
    };
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new(&mut jpeg)
        .encode_image(&Synthetic::new(1, 16, 12).image(0))
        .unwrap();
    jpeg.truncate(jpeg.len() / 2);
    let corrupt_jpeg = dir.join("corrupt_jpeg");
    std::fs::create_dir_all(&corrupt_jpeg).unwrap();
    std::fs::write(corrupt_jpeg.join("a.jpg"), &jpeg).unwrap();
    std::fs::write(corrupt_jpeg.join("b.jpg"), &jpeg).unwrap();
    let zero = scene_with("zero_byte", "001.png", b"");
    let text = scene_with("text_png", "002.png", b"this is not a png\n");
    let mixed = dir.join("mixed");
    Synthetic::new(3, 16, 12).write_poses_json(&mixed);
    Synthetic::new(1, 20, 12)
        .image(0)
        .save(mixed.join("images/001.png"))
        .unwrap();
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();

    let p = |name: &str, scene: &Path, extra: &str| -> String {
        let d = dir.join("pipes").join(name);
        std::fs::create_dir_all(&d).unwrap();
        pipeline(&d, scene, extra).display().to_string()
    };
    let args = |pipe: String, more: &[&str]| -> Vec<String> {
        let mut v = vec![
            pipe,
            "--run-dir".to_owned(),
            runs.join("new").display().to_string(),
        ];
        v.extend(more.iter().map(|s| (*s).to_owned()));
        v
    };
    let cases = vec![
        Case {
            name: "corrupt jpeg",
            names: "a.jpg".into(),
            args: args(p("cj", &corrupt_jpeg, "fx = 10.0"), &[]),
        },
        Case {
            name: "zero-byte file",
            names: "001.png".into(),
            args: args(p("zb", &zero, ""), &[]),
        },
        Case {
            name: "text named .png",
            names: "002.png".into(),
            args: args(p("tp", &text, ""), &[]),
        },
        Case {
            name: "mixed sizes",
            names: "001.png".into(),
            args: args(p("mx", &mixed, ""), &[]),
        },
        Case {
            name: "missing folder",
            names: "ingest.path".into(),
            args: args(p("mf", &dir.join("nope"), ""), &[]),
        },
        Case {
            name: "empty folder",
            names: "empty".into(),
            args: args(p("ef", &empty, ""), &[]),
        },
        Case {
            name: "unknown key",
            names: "widht".into(),
            args: args(p("uk", &good_scene, "widht = 3"), &[]),
        },
        Case {
            name: "zero resolution",
            names: "ingest.width".into(),
            args: args(p("zr", &good_scene, "width = 0"), &[]),
        },
        Case {
            name: "negative resolution",
            names: "ingest.height".into(),
            args: args(p("nr", &good_scene, "height = -4"), &[]),
        },
        Case {
            name: "negative field learning rate",
            names: "loss.lr".into(),
            args: args(p("c0", &good_scene, "\n[loss]\nlr = -1.0"), &[]),
        },
        Case {
            name: "zero pose-net learning rate",
            names: "pose_net.lr".into(),
            args: args(p("c1", &good_scene, "\n[pose_net]\nlr = 0.0"), &[]),
        },
        Case {
            name: "no rays per image",
            names: "ray_batch.rays_per_image".into(),
            args: args(
                p("c2", &good_scene, "\n[ray_batch]\nrays_per_image = 0"),
                &[],
            ),
        },
        Case {
            name: "too few coarse samples",
            names: "render.coarse_samples".into(),
            args: args(p("c3", &good_scene, "\n[render]\ncoarse_samples = 2"), &[]),
        },
        Case {
            name: "inverted scene box",
            names: "render.box_max".into(),
            args: args(
                p(
                    "c4",
                    &good_scene,
                    "\n[render]\nbox_min = [1.0, 1.0, 1.0]\nbox_max = [0.0, 0.0, 0.0]",
                ),
                &[],
            ),
        },
        Case {
            name: "huge hash table",
            names: "render.hash".into(),
            args: args(
                p(
                    "c5",
                    &good_scene,
                    "\n[render.hash]\nlevels = 16\nlog2_table = 30\nbase_resolution = 16\nmax_resolution = 2048",
                ),
                &[],
            ),
        },
        Case {
            name: "zero time budget",
            names: "run.max_minutes".into(),
            args: args(good.display().to_string(), &["--set", "run.max_minutes=0"]),
        },
        Case {
            name: "unknown field kind",
            names: "voxels".into(),
            args: args(p("c7", &good_scene, "\n[render]\nfield = \"voxels\""), &[]),
        },
        Case {
            name: "string for a number",
            names: "alpha".into(),
            args: args(p("c8", &good_scene, "\n[loss]\nalpha = \"one\""), &[]),
        },
        Case {
            name: "misspelt render key",
            names: "fine_sampels".into(),
            args: args(p("c9", &good_scene, "\n[render]\nfine_sampels = 3"), &[]),
        },
        Case {
            name: "unknown section",
            names: "trainer".into(),
            args: args(p("c10", &good_scene, "\n[trainer]\nsteps = 3"), &[]),
        },
        Case {
            name: "metric far before near",
            names: "ray_batch.far".into(),
            args: args(
                p(
                    "c11",
                    &good_scene,
                    "\n[ray_batch]\nndc = false\nnear = 2.0\nfar = 1.0",
                ),
                &[],
            ),
        },
        Case {
            name: "zero decay rate",
            names: "loss.decay_rate".into(),
            args: args(p("c12", &good_scene, "\n[loss]\ndecay_rate = 0.0"), &[]),
        },
        Case {
            name: "unknown --set key",
            names: "ingest.nope".into(),
            args: args(good.display().to_string(), &["--set", "ingest.nope=1"]),
        },
        Case {
            name: "run folder of an earlier run",
            names: "earlier".into(),
            args: vec![
                good.display().to_string(),
                "--run-dir".into(),
                earlier.display().to_string(),
            ],
        },
    ];
    for case in &cases {
        let a: Vec<&str> = case.args.iter().map(String::as_str).collect();
        let out = run(&a);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(
            out.status.code(),
            Some(1),
            "{}: exit {:?}: {stderr}",
            case.name,
            out.status.code()
        );
        assert!(
            !stderr.contains("panicked"),
            "{}: panic: {stderr}",
            case.name
        );
        let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
        assert_eq!(lines.len(), 1, "{}: not one line: {stderr}", case.name);
        assert!(
            stderr.contains(&case.names),
            "{}: the error does not name `{}`: {stderr}",
            case.name,
            case.names
        );
        eprintln!("{}: {}", case.name, stderr.trim());
        let _ = std::fs::remove_dir_all(runs.join("new"));
        assert_eq!(
            snapshot(&runs),
            before,
            "{}: an earlier run's files changed",
            case.name
        );
    }
}

#[test]
fn a_locked_run_folder_is_refused() {
    let dir = temp_dir("locked");
    let scene = dir.join("scene");
    Synthetic::new(2, 16, 12).write_poses_json(&scene);
    let pipe = pipeline(&dir, &scene, "");
    let run_dir = dir.join("run");
    std::fs::create_dir_all(&run_dir).unwrap();
    let lock = std::fs::File::create(run_dir.join(sanerf::runner::LOCK_FILE)).unwrap();
    lock.try_lock().unwrap();
    let out = run(&[
        pipe.to_str().unwrap(),
        "--run-dir",
        run_dir.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("locked") && stderr.contains("run.lock"),
        "{stderr}"
    );
    assert!(
        !run_dir.join("00_ingest.mcap").exists(),
        "a locked folder was written"
    );
    drop(lock);
    assert!(
        run(&[
            pipe.to_str().unwrap(),
            "--run-dir",
            run_dir.to_str().unwrap()
        ])
        .status
        .success()
    );
}

#[test]
fn usage_errors_exit_2_and_help_lists_every_option() {
    assert_eq!(run(&["--bogus"]).status.code(), Some(2));
    assert_eq!(run(&[]).status.code(), Some(2));
    let help = run(&["--help"]);
    assert_eq!(help.status.code(), Some(0));
    let text = String::from_utf8_lossy(&help.stdout);
    for opt in [
        "--run-dir",
        "--resume",
        "--from",
        "--until",
        "--only",
        "--set",
        "Exit codes",
    ] {
        assert!(text.contains(opt), "--help does not explain {opt}:\n{text}");
    }
}
