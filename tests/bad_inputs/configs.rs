//! Configs and run folders: wrong types, unknown keys, out-of-range values, a missing
//! data path, a run folder inside the scene or of an earlier run; a locked run folder;
//! usage errors.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

use std::path::Path;

use super::common::{Synthetic, pipeline, run, temp_dir};
use super::{Case, Fixture};

#[test]
fn bad_configs_fail_cleanly() {
    let fx = Fixture::new("bad_configs");
    let dir = &fx.dir;
    let good_scene = &fx.good_scene;
    let good = &fx.good;
    let earlier = &fx.earlier;
    let p = |name: &str, scene: &Path, extra: &str| fx.pipeline(name, scene, extra);
    let args = |pipe: String, more: &[&str]| fx.args(&pipe, more);
    let c = |name: &'static str, names: String, args: Vec<String>| {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        Case::run(name, names, &a)
    };
    let cases = vec![
        c(
            "missing folder",
            "ingest.path".into(),
            args(p("mf", &dir.join("nope"), ""), &[]),
        ),
        c(
            "unknown key",
            "widht".into(),
            args(p("uk", good_scene, "widht = 3"), &[]),
        ),
        c(
            "zero resolution",
            "ingest.width".into(),
            args(p("zr", good_scene, "width = 0"), &[]),
        ),
        c(
            "negative resolution",
            "ingest.height".into(),
            args(p("nr", good_scene, "height = -4"), &[]),
        ),
        c(
            "negative field learning rate",
            "loss.lr".into(),
            args(p("c0", good_scene, "\n[loss]\nlr = -1.0"), &[]),
        ),
        c(
            "zero pose-net learning rate",
            "pose_net.lr".into(),
            args(p("c1", good_scene, "\n[pose_net]\nlr = 0.0"), &[]),
        ),
        c(
            "unknown pose model",
            "pipeline.toml:8: unknown variant `mlp`".into(),
            args(p("c3k", good_scene, "\n[pose_net]\nkind = \"mlp\""), &[]),
        ),
        c(
            "negative per-frame spread",
            "pose_net.spread".into(),
            args(p("c4s", good_scene, "\n[pose_net]\nspread = -0.1"), &[]),
        ),
        c(
            "a reference start for the CNN",
            "pose_net.start".into(),
            args(
                p("c4r", good_scene, "\n[pose_net]\nstart = \"reference\""),
                &[],
            ),
        ),
        c(
            "known poses for the CNN",
            "pose_net.known_poses".into(),
            args(
                p("c4e", good_scene, "\n[pose_net]\nknown_poses = true"),
                &[],
            ),
        ),
        c(
            "a negative epipolar Huber threshold",
            "pose_net.epipolar_huber_px".into(),
            args(
                p(
                    "c4h",
                    good_scene,
                    "\n[pose_net]\nkind = \"per_frame\"\nepipolar_huber_px = -1.0",
                ),
                &[],
            ),
        ),
        c(
            "no rays per image",
            "ray_batch.rays_per_image".into(),
            args(
                p("c2", good_scene, "\n[ray_batch]\nrays_per_image = 0"),
                &[],
            ),
        ),
        c(
            "too few coarse samples",
            "render.coarse_samples".into(),
            args(p("c3", good_scene, "\n[render]\ncoarse_samples = 2"), &[]),
        ),
        c(
            "inverted scene box",
            "render.box_max".into(),
            args(
                p(
                    "c4",
                    good_scene,
                    "\n[render]\nbox_min = [1.0, 1.0, 1.0]\nbox_max = [0.0, 0.0, 0.0]",
                ),
                &[],
            ),
        ),
        c(
            "huge hash table",
            "render.hash".into(),
            args(
                p(
                    "c5",
                    good_scene,
                    "\n[render.hash]\nlevels = 16\nlog2_table = 30\nbase_resolution = 16\nmax_resolution = 2048",
                ),
                &[],
            ),
        ),
        c(
            "training renders too narrow to see",
            "render.image_width".into(),
            args(
                good.display().to_string(),
                &["--set", "render.image_width=2"],
            ),
        ),
        c(
            "a negative number of checkpoints to keep",
            "metrics.keep_checkpoints".into(),
            args(
                good.display().to_string(),
                &["--set", "metrics.keep_checkpoints=-1"],
            ),
        ),
        c(
            "a proposal field without fine samples to draw",
            "render.fine_samples".into(),
            args(
                good.display().to_string(),
                &[
                    "--set",
                    "render.proposal=true",
                    "--set",
                    "render.fine_samples=0",
                ],
            ),
        ),
        c(
            "zero time budget",
            "run.max_minutes".into(),
            args(good.display().to_string(), &["--set", "run.max_minutes=0"]),
        ),
        c(
            "unknown field kind",
            "voxels".into(),
            args(p("c7", good_scene, "\n[render]\nfield = \"voxels\""), &[]),
        ),
        c(
            "string for a number",
            "alpha".into(),
            args(p("c8", good_scene, "\n[loss]\nalpha = \"one\""), &[]),
        ),
        c(
            "misspelt render key",
            "fine_sampels".into(),
            args(p("c9", good_scene, "\n[render]\nfine_sampels = 3"), &[]),
        ),
        c(
            "unknown section",
            "trainer".into(),
            args(p("c10", good_scene, "\n[trainer]\nsteps = 3"), &[]),
        ),
        c(
            "metric far before near",
            "ray_batch.far".into(),
            args(
                p(
                    "c11",
                    good_scene,
                    "\n[ray_batch]\nndc = false\nnear = 2.0\nfar = 1.0",
                ),
                &[],
            ),
        ),
        c(
            "zero decay rate",
            "loss.decay_rate".into(),
            args(p("c12", good_scene, "\n[loss]\ndecay_rate = 0.0"), &[]),
        ),
        c(
            "Adam beta2 of 1",
            "loss.beta2".into(),
            args(good.display().to_string(), &["--set", "loss.beta2=1.0"]),
        ),
        c(
            "a negative near depth for the rescale",
            "pose_net.rescale_near".into(),
            args(
                good.display().to_string(),
                &["--set", "pose_net.rescale_near=-1.0"],
            ),
        ),
        c(
            "unknown --set key",
            "ingest.nope".into(),
            args(good.display().to_string(), &["--set", "ingest.nope=1"]),
        ),
        c(
            "run folder inside the scene",
            "ingest.path".into(),
            vec![
                good.display().to_string(),
                "--run-dir".into(),
                good_scene.join("images/run").display().to_string(),
            ],
        ),
        c(
            "run folder of an earlier run",
            "earlier".into(),
            vec![
                good.display().to_string(),
                "--run-dir".into(),
                earlier.display().to_string(),
            ],
        ),
    ];
    fx.check(cases);
}

#[test]
fn a_locked_run_folder_is_refused() {
    let dir = temp_dir("locked");
    let scene = dir.join("scene");
    Synthetic::new(3, 16, 12).write_poses_json(&scene);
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
