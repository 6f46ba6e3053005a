//! `sanerf-eval RUN [--reference PATH] [--refine ITERS] [--json]`: compares a run's poses
//! (the newest checkpoint's pose net) and test-view renders with reference poses, and
//! prints a table, or JSON.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context as _, bail};
use clap::Parser;
use glam::{Affine3A, DAffine3, DVec3};
use sanerf::formats::export::{TumPose, parse_tum};
use sanerf::formats::{SceneFormat, read_scene};
use sanerf::geom::affine_f64;
use sanerf::geom::code_ate::ate_sanerf_code;
use sanerf::geom::sim3::{anchored_rotation_error, path_extent, pose_errors};
use sanerf::metrics::{ImageF, psnr, ssim};
use sanerf::runner::{LoadedRun, load_run, progress_bar, tool_main};
use sanerf::stages::ingest::ReferencePoses;
use sanerf::train::eval::render_view;
use sanerf::train::refine::{RefineConfig, refine_pose};
use sanerf::train::register::{poses_with_registration, register_logged};
use sanerf::train::state::mean_predictions;

/// Evaluates a run against reference poses.
///
/// Pose errors follow DESIGN.md §4: the estimated camera centres of the training views are
/// aligned to the reference by a Umeyama Sim(3); ATE is the RMSE (and mean) of their aligned
/// centres' distances, rotation errors are angles after the alignment's rotation, RPE
/// compares consecutive training cameras' relative motions. The test views, whose poses come
/// from the pose net or a registration, are measured under the same alignment ("test pos",
/// "test rot") and do not move it. "ATE code" is the paper
/// code's own procedure (a scale and an offset fitted per camera), for comparison with the
/// paper only. Test views are rendered
/// at their pose-net poses and compared with their images (PSNR, SSIM); with --refine,
/// each test pose is then refined against the frozen field (BARF's protocol) and a second
/// row reports the refined poses. Nothing is written into the run folder.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    /// The run folder (runs/<id>).
    run: PathBuf,
    /// Reference poses: a scene folder (poses.json, transforms.json, poses_bounds.npy or a
    /// COLMAP model, matched to the run's images by file name), one of those files, or a
    /// TUM trajectory (each line's timestamp is its camera's index, as `sanerf-export --format
    /// tum` writes it). Default: the scene's own reference poses.
    #[arg(long)]
    reference: Option<PathBuf>,
    /// Test-time refinement: Adam iterations per test view (0: none).
    #[arg(long, default_value_t = 0)]
    refine: usize,
    /// Random pixels per refinement iteration.
    #[arg(long, default_value_t = 512)]
    refine_rays: usize,
    /// Learning rate of the refinement (translation and Euler angles).
    #[arg(long, default_value_t = 1e-3)]
    refine_lr: f32,
    /// Also register the test views by PnP against the field, as a run with per-frame poses
    /// does (`train::register`), in place of the pose net's predictions, and report those poses
    /// in a row of their own (a pose-net run only; per-frame runs register them anyway).
    #[arg(long)]
    register: bool,
    /// Also predict each test view's pose as the mean of the pose net's predictions from every
    /// triplet that holds it (`train::state::mean_predictions`; ours), where the first row takes
    /// one triplet's, and report those poses in a row of their own (a pose-net run only).
    #[arg(long)]
    mean_triplets: bool,
    /// Skip rendering the test views (pose errors only).
    #[arg(long)]
    no_render: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

fn main() -> ExitCode {
    tool_main(eval, |args: &Args, report: Report| {
        let text = if args.json {
            serde_json::to_string_pretty(&report).unwrap_or_default()
        } else {
            table(&report)
        };
        #[expect(clippy::print_stdout, reason = "the report is the program's output")]
        {
            println!("{text}");
        }
    })
}

/// One set of poses, evaluated.
#[derive(serde::Serialize, Debug, Default)]
struct Row {
    poses: String,
    ate_rmse: Option<f64>,
    ate_mean: Option<f64>,
    rot_err_mean_deg: Option<f64>,
    rot_err_median_deg: Option<f64>,
    /// The training cameras' rotation error with no alignment, both sides in the run's
    /// reference camera's frame (`geom::sim3::anchored_rotation_error`).
    rot_err_anchored_deg: Option<f64>,
    test_pos_err_mean: Option<f64>,
    test_rot_err_mean_deg: Option<f64>,
    rpe_t_rmse: Option<f64>,
    rpe_rot_mean_deg: Option<f64>,
    /// The paper code's ATE (`geom::code_ate`), labelled as such.
    ate_sanerf_code: Option<f64>,
    test_psnr: Option<f64>,
    test_ssim: Option<f64>,
}

#[derive(serde::Serialize, Debug)]
struct Camera {
    index: usize,
    name: String,
    is_test: bool,
    pos_err: Option<f64>,
    rot_err_deg: Option<f64>,
}

#[derive(serde::Serialize, Debug)]
struct Report {
    run: String,
    checkpoint: String,
    step: u64,
    reference: String,
    matched: usize,
    cameras: usize,
    path_extent: Option<f64>,
    /// The reference's smallest near bound, which sets the unit of `ate_sanerf_code`.
    reference_near: Option<f64>,
    rows: Vec<Row>,
    per_camera: Vec<Camera>,
}

fn basename(s: &str) -> String {
    Path::new(s)
        .file_name()
        .map_or_else(|| s.to_owned(), |n| n.to_string_lossy().into_owned())
}

/// The reference pose of each of the run's cameras, where one is known, the reference's
/// near bound, and its label.
fn reference_poses(
    run: &LoadedRun,
    path: Option<&Path>,
) -> anyhow::Result<(ReferencePoses, String)> {
    let Some(path) = path else {
        let refs = run
            .world
            .get_resource::<ReferencePoses>()
            .context("the run's scene has no reference poses; pass --reference")?;
        return Ok((refs.clone(), "the scene's own".into()));
    };
    let label = path.display().to_string();
    let scene_of = |root: &Path, format: SceneFormat| -> anyhow::Result<ReferencePoses> {
        let scene = read_scene(root, format, None)?;
        let by_name: std::collections::BTreeMap<String, DAffine3> = scene
            .frames
            .iter()
            .filter_map(|f| Some((basename(&f.path.to_string_lossy()), f.world_from_camera?)))
            .collect();
        Ok(ReferencePoses::new(
            run.names
                .iter()
                .map(|n| by_name.get(&basename(n)).copied())
                .collect(),
            scene.frames.iter().map(|f| f.near),
        ))
    };
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned());
    let parent = path.parent().unwrap_or(Path::new("."));
    let refs = if path.is_dir() {
        scene_of(path, SceneFormat::Auto)?
    } else {
        match name.as_deref() {
            Some("poses.json") => scene_of(parent, SceneFormat::PosesJson)?,
            Some("transforms.json") => scene_of(parent, SceneFormat::Transforms)?,
            Some("poses_bounds.npy") => scene_of(parent, SceneFormat::Llff)?,
            _ => {
                let text = std::fs::read_to_string(path).with_context(|| label.clone())?;
                let poses = parse_tum(&text).map_err(|(line, why)| {
                    anyhow::anyhow!("{label}: line {line}: {why} (read as a TUM trajectory)")
                })?;
                ReferencePoses::new(tum_by_index(&poses, run.names.len(), &label)?, [])
            }
        }
    };
    Ok((refs, label))
}

/// A TUM reference's poses per camera: each line's timestamp is its camera's index (as
/// `sanerf-export --format tum` writes it); a camera with no line has no reference pose.
fn tum_by_index(
    poses: &[TumPose],
    cameras: usize,
    label: &str,
) -> anyhow::Result<Vec<Option<DAffine3>>> {
    let mut out = vec![None; cameras];
    for p in poses {
        let (line, time) = (p.line, p.time);
        let k = time as usize;
        if time.fract() != 0.0 || time < 0.0 || k >= cameras {
            bail!(
                "{label}: line {line}: timestamp {time} is not a camera index of the run \
                 (0..{cameras}); a TUM reference is matched by its timestamp as the camera index"
            );
        }
        if out[k].replace(p.pose).is_some() {
            let first = poses.iter().find(|q| q.time == time).map_or(0, |q| q.line);
            bail!(
                "{label}: line {line}: camera {k} has a pose already, on line {first} (a TUM \
                 reference's timestamp is the camera index)"
            );
        }
    }
    Ok(out)
}

/// Pose errors of `poses` against `refs` (row fields and per-camera errors); `anchor` is the
/// run's reference camera.
fn pose_row(
    label: &str,
    poses: &[Option<Affine3A>],
    refs: &ReferencePoses,
    anchor: usize,
    is_test: &[bool],
) -> (Row, Vec<(usize, f64, f64)>) {
    let estimate: Vec<Option<DAffine3>> =
        poses.iter().map(|p| p.as_ref().map(affine_f64)).collect();
    let mut row = Row {
        poses: label.to_owned(),
        ate_sanerf_code: ate_sanerf_code(&refs.poses, &estimate, anchor, refs.near),
        rot_err_anchored_deg: anchored_rotation_error(&refs.poses, &estimate, anchor, is_test),
        ..Row::default()
    };
    let mut per = Vec::new();
    let Some(pe) = pose_errors(&refs.poses, &estimate, is_test) else {
        return (row, per);
    };
    let te = &pe.trajectory;
    row.ate_rmse = Some(te.ate_rmse);
    row.ate_mean = Some(te.ate_mean);
    let mut rots = te.rotation_error_deg.clone();
    row.rot_err_mean_deg = Some(rots.iter().sum::<f64>() / rots.len().max(1) as f64);
    rots.sort_by(f64::total_cmp);
    row.rot_err_median_deg = rots.get(rots.len() / 2).copied();
    let (mut tp, mut tr, mut n) = (0.0, 0.0, 0);
    for (i, k) in pe.cameras.iter().enumerate() {
        let (pos, rot) = (pe.position_error[i], pe.rotation_error_deg[i]);
        per.push((*k, pos, rot));
        if is_test[*k] {
            tp += pos;
            tr += rot;
            n += 1;
        }
    }
    if n > 0 {
        row.test_pos_err_mean = Some(tp / f64::from(n));
        row.test_rot_err_mean_deg = Some(tr / f64::from(n));
    }
    if let Some(rpe) = &pe.relative {
        row.rpe_t_rmse = Some(rpe.translation_rmse);
        row.rpe_rot_mean_deg = Some(rpe.rotation_mean_deg);
    }
    (row, per)
}

fn eval(args: &Args) -> anyhow::Result<Report> {
    let run = load_run(&args.run)?;
    let (refs, reference) = reference_poses(&run, args.reference.as_deref())?;
    let s = &run.setup.setup;
    let sampling = run.pipeline.file.render.sampling(run.setup.t_range, false);
    let field = run.pipeline.file.render.fields(&run.state);
    let poses = poses_with_registration(&run.state, field, s, sampling);
    let matched = poses
        .iter()
        .zip(&refs.poses)
        .filter(|(p, r)| p.is_some() && r.is_some())
        .count();
    if matched < 3 {
        bail!(
            "only {matched} of the run's cameras have both a pose and a reference pose (3 are needed)"
        );
    }
    let centres: Vec<DVec3> = refs.poses.iter().flatten().map(|p| p.translation).collect();
    let path_extent = path_extent(&centres);
    let test: Vec<usize> = (0..s.images.len())
        .filter(|&k| s.is_test[k] && poses[k].is_some())
        .collect();
    let render_metrics = |poses: &[Option<Affine3A>]| -> (Option<f64>, Option<f64>) {
        if args.no_render || test.is_empty() {
            return (None, None);
        }
        let (mut p, mut q, mut n) = (0.0, 0.0, 0usize);
        let bar = progress_bar("render", Some(test.len() as u64));
        for &k in &test {
            let Some(pose) = poses[k] else {
                log::warn!("test view {k} has no pose in this row; its PSNR and SSIM leave it out");
                continue;
            };
            let img = &s.images[k];
            let rgb = render_view(field, &s.cameras[k], &pose, &s.space, sampling);
            let pred = ImageF::from_rgb(img.width, img.height, &rgb);
            let truth = ImageF::from_rgb(img.width, img.height, &img.rgb);
            p += psnr(&pred.data, &truth.data);
            q += ssim(&pred, &truth);
            n += 1;
            bar.inc(1);
        }
        bar.finish_and_clear();
        if n == 0 {
            return (None, None);
        }
        (Some(p / n as f64), Some(q / n as f64))
    };
    let trained = if run.state.frame_poses.is_some() {
        "per-frame (test views by PnP)"
    } else {
        "pose net"
    };
    // A row: the poses' errors, and the test views rendered at them.
    let row = |label: &str, poses: &[Option<Affine3A>]| {
        let (mut row, per) = pose_row(label, poses, &refs, s.reference, &s.is_test);
        (row.test_psnr, row.test_ssim) = render_metrics(poses);
        (row, per)
    };
    let (first, per) = row(trained, &poses);
    let mut rows = vec![first];
    if args.refine > 0 {
        let cfg = RefineConfig {
            iters: args.refine,
            rays: args.refine_rays,
            lr: args.refine_lr,
            seed: run.pipeline.file.run.seed,
        };
        let bar = progress_bar("refine", Some(test.len() as u64));
        let mut refined = poses.clone();
        for &k in &test {
            let Some(init) = poses[k] else { continue };
            let r = refine_pose(
                field,
                &s.cameras[k],
                &s.images[k],
                &init,
                &s.space,
                sampling,
                &cfg,
            );
            refined[k] = Some(r.pose);
            bar.inc(1);
        }
        bar.finish_and_clear();
        rows.push(row(&format!("refined ({} iters)", args.refine), &refined).0);
    }
    if args.register && run.state.frame_poses.is_none() {
        let mut registered: Vec<Option<Affine3A>> = poses
            .iter()
            .zip(&s.is_test)
            .map(|(p, test)| if *test { None } else { *p })
            .collect();
        register_logged(field, s, sampling, &mut registered);
        rows.push(row("pose net (test views by PnP)", &registered).0);
    }
    if args.mean_triplets && run.state.frame_poses.is_none() {
        let mut mean = poses.clone();
        let means = mean_predictions(&run.state, s, &test, &poses);
        for &k in &test {
            mean[k] = means[k].map(|(p, n)| {
                log::info!("test view {k}: the mean of {n} predictions");
                p
            });
        }
        rows.push(row("pose net (test views, mean)", &mean).0);
    }
    let per_camera = (0..s.images.len())
        .map(|k| {
            let e = per.iter().find(|(i, _, _)| *i == k);
            Camera {
                index: k,
                name: run.names[k].clone(),
                is_test: s.is_test[k],
                pos_err: e.map(|e| e.1),
                rot_err_deg: e.map(|e| e.2),
            }
        })
        .collect();
    Ok(Report {
        run: args.run.display().to_string(),
        checkpoint: run.checkpoint.display().to_string(),
        step: run.state.step,
        reference,
        matched,
        cameras: s.images.len(),
        path_extent: Some(path_extent),
        reference_near: refs.near,
        rows,
        per_camera,
    })
}

fn table(r: &Report) -> String {
    let f = |v: Option<f64>, digits: usize| {
        v.map_or_else(|| "-".to_owned(), |v| format!("{v:.digits$}"))
    };
    let mut out = format!(
        "run {} at step {} ({})\nreference: {} ({} of {} cameras matched, path extent {})\n\n",
        r.run,
        r.step,
        r.checkpoint,
        r.reference,
        r.matched,
        r.cameras,
        f(r.path_extent, 4)
    );
    out.push_str(&format!(
        "{:<30} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7}\n",
        "poses",
        "ATE rmse",
        "ATE mean",
        "ATE code",
        "rot mean",
        "rot med",
        "rot ref",
        "test pos",
        "test rot",
        "RPE t",
        "RPE rot",
        "PSNR",
        "SSIM"
    ));
    for row in &r.rows {
        out.push_str(&format!(
            "{:<30} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7}\n",
            row.poses,
            f(row.ate_rmse, 4),
            f(row.ate_mean, 4),
            f(row.ate_sanerf_code, 4),
            f(row.rot_err_mean_deg, 2),
            f(row.rot_err_median_deg, 2),
            f(row.rot_err_anchored_deg, 2),
            f(row.test_pos_err_mean, 4),
            f(row.test_rot_err_mean_deg, 2),
            f(row.rpe_t_rmse, 4),
            f(row.rpe_rot_mean_deg, 2),
            f(row.test_psnr, 2),
            f(row.test_ssim, 3),
        ));
    }
    out.push_str("\nrotation errors in degrees; ATE, positions and RPE t in the reference's units; PSNR in dB over the test views\n");
    out.push_str("ATE, rot mean and med, RPE: the training cameras, after the Sim(3) fitted to their centres; test pos and rot: the test views under it\n");
    out.push_str("rot ref: the training cameras with no alignment, both sides in the run's reference camera's frame\n");
    out.push_str(&format!(
        "ATE code: the paper code's procedure (a scale and offset fitted per camera, mean absolute residual), in {}\n",
        if r.reference_near.is_some() {
            "load_llff units (1 / (0.75 x the smallest near bound))"
        } else {
            "the reference's units (the reference gives no depth bounds)"
        }
    ));
    out
}
