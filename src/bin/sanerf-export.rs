//! `sanerf-export RUN --format colmap|llff|transforms|tum [-o PATH] [--aligned]`: writes a
//! run's optimised poses (every camera's current pose from the newest checkpoint's pose net)
//! and intrinsics in a common format, with the alignment used recorded beside them.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context as _;
use clap::{Parser, ValueEnum};
use glam::{DAffine3, DVec3};
use sanerf::formats::export::{View, colmap_text, llff_poses_bounds, transforms_json, tum};
use sanerf::geom::sim3::umeyama;
use sanerf::runner::load_run;
use sanerf::stages::ingest::ReferencePoses;
use sanerf::train::register::poses_with_registration;

/// Export formats.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
enum Format {
    /// COLMAP text model: cameras.txt, images.txt, points3D.txt (empty) in the folder PATH.
    Colmap,
    /// LLFF poses_bounds.npy.
    Llff,
    /// nerfstudio / instant-ngp transforms.json.
    Transforms,
    /// TUM trajectory (timestamp = camera index).
    Tum,
}

/// Writes a run's optimised camera poses and intrinsics.
///
/// Poses are world_from_camera in the reference camera's frame (the run's world), or, with
/// --aligned, mapped by the Sim(3) that best aligns their centres to the scene's reference
/// poses (which the scene must have). The alignment is written to `<PATH>.alignment.json`
/// (or `alignment.json` inside a COLMAP folder).
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    /// The run folder (runs/<id>).
    run: PathBuf,
    /// Output format.
    #[arg(long, value_enum)]
    format: Format,
    /// Output path (a folder for colmap); default inside the run folder: export_colmap/,
    /// poses_bounds.npy, transforms.json or trajectory.tum.
    #[arg(short, long)]
    output: Option<PathBuf>,
    /// Align the poses to the scene's reference poses with a Sim(3) (Umeyama on the centres).
    #[arg(long)]
    aligned: bool,
}

fn main() -> ExitCode {
    sanerf::runner::tool_main(export, |_, path: PathBuf| {
        eprintln!("wrote {}", path.display());
    })
}

fn write(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| dir.display().to_string())?;
    }
    std::fs::write(path, bytes).with_context(|| path.display().to_string())
}

fn export(args: &Args) -> anyhow::Result<PathBuf> {
    let run = load_run(&args.run)?;
    let sampling = run.pipeline.file.render.sampling(run.setup.t_range, false);
    let poses = poses_with_registration(
        &run.state,
        run.pipeline.file.render.fields(&run.state),
        &run.setup.setup,
        sampling,
    );
    let cams = &run.setup.setup.cameras;
    let mut views: Vec<View> = Vec::new();
    for (k, p) in poses.iter().enumerate() {
        let Some(p) = p else {
            eprintln!(
                "warning: camera {k} ({}) has no pose (no triplet covers it, or PnP could not register the test view); skipped",
                run.names[k]
            );
            continue;
        };
        views.push(View {
            index: k,
            name: run.names[k].clone(),
            camera: cams[k].clone(),
            world_from_camera: sanerf::geom::affine_f64(p),
        });
    }
    let mut alignment = serde_json::json!({
        "frame": "the reference camera's frame (camera of image {reference}), the run's world",
        "reference_camera": run.setup.setup.reference,
        "checkpoint": run.checkpoint.display().to_string(),
        "step": run.state.step,
        "sim3": null,
    });
    if args.aligned {
        let refs = run
            .world
            .get_resource::<ReferencePoses>()
            .context("--aligned: the scene has no reference poses")?;
        let pairs: Vec<(DVec3, DVec3)> = views
            .iter()
            .filter_map(|v| {
                Some((
                    v.world_from_camera.translation,
                    refs.poses.get(v.index).copied().flatten()?.translation,
                ))
            })
            .collect();
        let (src, dst): (Vec<DVec3>, Vec<DVec3>) = pairs.into_iter().unzip();
        let sim = umeyama(&src, &dst).context(
            "--aligned: cannot align (fewer than 3 cameras with reference poses, or no spread)",
        )?;
        for v in &mut views {
            let p = v.world_from_camera;
            v.world_from_camera = DAffine3::from_mat3_translation(
                sim.rotation * p.matrix3,
                sim.transform_point(p.translation),
            );
        }
        alignment["frame"] =
            "the scene's reference frame, after a Sim(3) alignment of the camera centres".into();
        alignment["sim3"] = serde_json::json!({
            "scale": sim.scale,
            "rotation_rows": [sim.rotation.row(0).to_array(), sim.rotation.row(1).to_array(), sim.rotation.row(2).to_array()],
            "translation": sim.translation.to_array(),
            "applied_as": "x_aligned = scale * rotation * x + translation; R_aligned = rotation * R",
        });
    }
    let out = args.output.clone().unwrap_or_else(|| {
        args.run.join(match args.format {
            Format::Colmap => "export_colmap",
            Format::Llff => "poses_bounds.npy",
            Format::Transforms => "transforms.json",
            Format::Tum => "trajectory.tum",
        })
    });
    let sidecar = match args.format {
        Format::Colmap => {
            let m = colmap_text(&views);
            write(&out.join("cameras.txt"), m.cameras.as_bytes())?;
            write(&out.join("images.txt"), m.images.as_bytes())?;
            write(&out.join("points3D.txt"), m.points3d.as_bytes())?;
            out.join("alignment.json")
        }
        Format::Llff => {
            // sanerf has no depth bounds of its own; write the NDC near plane and 100x it.
            let near = f64::from(run.pipeline.file.ray_batch.near);
            write(&out, &llff_poses_bounds(&views, near, 100.0 * near))?;
            PathBuf::from(format!("{}.alignment.json", out.display()))
        }
        Format::Transforms => {
            let json = transforms_json(&views, "");
            write(&out, serde_json::to_string_pretty(&json)?.as_bytes())?;
            PathBuf::from(format!("{}.alignment.json", out.display()))
        }
        Format::Tum => {
            write(&out, tum(&views).as_bytes())?;
            PathBuf::from(format!("{}.alignment.json", out.display()))
        }
    };
    write(
        &sidecar,
        serde_json::to_string_pretty(&alignment)?.as_bytes(),
    )?;
    Ok(out)
}
