//! `sanerf-synth DIR`: writes a synthetic scene with exactly known poses (images and
//! `poses.json`), for exact-answer tests and quick experiments.

use std::path::PathBuf;

use clap::Parser;
use sanerf::synth::{Scene, SceneSpec};

/// Writes a ray-traced synthetic scene (a textured wall and spheres, forward-facing cameras)
/// with its exact poses in the poses.json layout.
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    /// Output folder (images/ and poses.json are written into it).
    dir: PathBuf,
    /// Number of views.
    #[arg(long, default_value_t = 8)]
    views: usize,
    /// Image width in pixels.
    #[arg(long, default_value_t = 96)]
    width: u32,
    /// Image height in pixels.
    #[arg(long, default_value_t = 72)]
    height: u32,
    /// Half the camera path's extent along x, in scene units.
    #[arg(long, default_value_t = 0.4)]
    baseline: f64,
    /// Largest camera rotation about each axis, degrees.
    #[arg(long, default_value_t = 2.0)]
    max_turn_deg: f64,
    /// Depth of the nearest sphere's centre (the others follow 0.4 apart; the wall is at 6).
    #[arg(long, default_value_t = 3.2)]
    sphere_depth: f64,
    /// Camera offsets along the viewing axis, uniform in +-this (scene units).
    #[arg(long, default_value_t = 0.0)]
    depth_jitter: f64,
    /// The lens's radial distortion, COLMAP's SIMPLE_RADIAL k1 (0: a pinhole; LLFF's fern has
    /// 0.020, flower 0.025).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    k1: f64,
    /// Seed of the textures.
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

fn main() -> std::process::ExitCode {
    sanerf::retain_freed_memory();
    let a = Args::parse();
    let scene = Scene::new(SceneSpec {
        views: a.views,
        width: a.width,
        height: a.height,
        baseline: a.baseline,
        max_turn_deg: a.max_turn_deg,
        sphere_depth: a.sphere_depth,
        depth_jitter: a.depth_jitter,
        k1: a.k1,
        seed: a.seed,
    });
    match scene.write(&a.dir) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}: {e}", a.dir.display());
            std::process::ExitCode::FAILURE
        }
    }
}
