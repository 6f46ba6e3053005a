//! `sanerf-render RUN [--views test|train|all|none] [--path none|spiral|interpolate]
//! [-o DIR]`: renders a run's views at their predicted poses, and a camera path built from
//! the predicted poses, to PNG files, and logs the frames to `DIR/render.mcap` for Rerun.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context as _;
use clap::{Parser, ValueEnum};
use glam::{Affine3A, Vec3};
use sanerf::channels::messages::{rgb8_image, to_rgb8};
use sanerf::channels::{LogTarget, McapLog, RunMetadata, camera_topic};
use sanerf::geom::path::{interpolate, spiral};
use sanerf::metrics::{ImageF, psnr};
use sanerf::runner::{load_run, progress_bar, tool_main};
use sanerf::stages::Stage;
use sanerf::stages::metrics::poses_in_frame;
use sanerf::train::eval::render_view;
use sanerf::train::register::poses_with_registration;

/// Which of the run's own views to render.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum Views {
    /// The held-out test views.
    Test,
    /// The training views.
    Train,
    /// Every view.
    All,
    /// None.
    None,
}

/// The novel-view camera path.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum PathKind {
    /// No path.
    None,
    /// An ellipse around the mean predicted camera, looking at a point in front of it.
    Spiral,
    /// Through the predicted poses in camera order (slerp and lerp between them).
    Interpolate,
}

/// Renders a run's views at their predicted poses, and a camera path built from the
/// predicted poses (never the reference poses), with the newest checkpoint's field.
///
/// Views go to DIR/views/NNN_<image>.png (their PSNR against the image is printed), path
/// frames to DIR/path/frame_NNNN.png with the reference camera's intrinsics. Every frame is
/// also logged to DIR/render.mcap (/render/camNN/image, /render/path/image as
/// foxglove.RawImage, /render/path/poses as foxglove.PosesInFrame) for the Rerun viewer.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    /// The run folder (runs/<id>).
    run: PathBuf,
    /// Which of the run's views to render.
    #[arg(long, value_enum, default_value_t = Views::Test)]
    views: Views,
    /// The camera path to render.
    #[arg(long, value_enum, default_value_t = PathKind::Spiral)]
    path: PathKind,
    /// Frames of the path.
    #[arg(long, default_value_t = 60)]
    frames: usize,
    /// Depth of the spiral's focus point in front of the mean camera (scene units; the
    /// default is LLFF's: 1 / (0.25 / near + 0.75 / far) of the run's ray bounds).
    #[arg(long)]
    focus: Option<f32>,
    /// Output folder (default: RUN/render).
    #[arg(short, long)]
    output: Option<PathBuf>,
}

fn main() -> ExitCode {
    tool_main(render, |_, dir: PathBuf| {
        eprintln!("wrote {}", dir.display());
    })
}

fn save_png(path: &Path, rgb: &[Vec3], w: u32, h: u32) -> anyhow::Result<()> {
    let img = image::RgbImage::from_raw(w, h, to_rgb8(rgb)).context("image size")?;
    img.save(path).with_context(|| path.display().to_string())
}

fn render(args: &Args) -> anyhow::Result<PathBuf> {
    let run = load_run(&args.run)?;
    let s = &run.setup.setup;
    let out = args
        .output
        .clone()
        .unwrap_or_else(|| args.run.join("render"));
    std::fs::create_dir_all(&out).with_context(|| out.display().to_string())?;
    let f = &run.pipeline.file;
    let sampling = f.render.sampling(run.setup.t_range, false);
    let field = run.pipeline.file.render.fields(&run.state);
    let poses = poses_with_registration(&run.state, field, s, sampling);
    let meta = RunMetadata {
        config_toml: run.pipeline.to_toml(),
        config_hash: run.pipeline.hash(),
        stage_hashes: run.pipeline.stage_hashes(),
    };
    let mut log = McapLog::new(LogTarget::Dir(out.clone()), meta);
    let mut w = log.begin_file(Stage::Render, "render.mcap")?;

    let views: Vec<usize> = (0..s.images.len())
        .filter(|&k| match args.views {
            Views::Test => s.is_test[k],
            Views::Train => !s.is_test[k],
            Views::All => true,
            Views::None => false,
        })
        .filter(|&k| poses[k].is_some())
        .collect();
    if !views.is_empty() {
        let dir = out.join("views");
        std::fs::create_dir_all(&dir).with_context(|| dir.display().to_string())?;
        let bar = progress_bar("views", Some(views.len() as u64));
        for &k in &views {
            let Some(pose) = poses[k] else { continue };
            let cam = &s.cameras[k];
            let rgb = render_view(field, cam, &pose, &s.space, sampling);
            let stem = Path::new(&run.names[k])
                .file_stem()
                .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
            save_png(
                &dir.join(format!("{k:03}_{stem}.png")),
                &rgb,
                cam.width,
                cam.height,
            )?;
            let img = &s.images[k];
            let p = psnr(
                &ImageF::from_rgb(img.width, img.height, &rgb).data,
                &ImageF::from_rgb(img.width, img.height, &img.rgb).data,
            );
            bar.suspend(|| {
                eprintln!(
                    "view {k:3} ({}{}): PSNR {p:.2} dB",
                    run.names[k],
                    if s.is_test[k] { ", test" } else { "" }
                );
            });
            w.write(
                &camera_topic("render", k, "image"),
                &rgb8_image(&rgb, cam.width, cam.height, format!("cam{k:02}")),
            )?;
            bar.inc(1);
        }
        bar.finish_and_clear();
    }

    let keys: Vec<Affine3A> = poses.iter().flatten().copied().collect();
    let near = f.ray_batch.near;
    let far = f.ray_batch.far;
    let focus = args
        .focus
        .unwrap_or_else(|| 1.0 / (0.25 / near + 0.75 / far));
    let path = match args.path {
        PathKind::None => Vec::new(),
        PathKind::Spiral => spiral(&keys, focus, args.frames),
        PathKind::Interpolate => interpolate(&keys, args.frames),
    };
    if !path.is_empty() {
        let dir = out.join("path");
        std::fs::create_dir_all(&dir).with_context(|| dir.display().to_string())?;
        let cam = &s.cameras[s.reference];
        let bar = progress_bar("path", Some(path.len() as u64));
        for (i, pose) in path.iter().enumerate() {
            let rgb = render_view(field, cam, pose, &s.space, sampling);
            save_png(
                &dir.join(format!("frame_{i:04}.png")),
                &rgb,
                cam.width,
                cam.height,
            )?;
            w.write(
                "/render/path/image",
                &rgb8_image(&rgb, cam.width, cam.height, "path".into()),
            )?;
            bar.inc(1);
        }
        bar.finish_and_clear();
        let all: Vec<Option<Affine3A>> = path.iter().copied().map(Some).collect();
        w.write("/render/path/poses", &poses_in_frame(&all))?;
    }
    log.end(w, &run.checkpoint.display().to_string(), run.state.step)?;
    Ok(out)
}
