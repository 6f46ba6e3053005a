//! `sanerf-bench`: throughput of the differentiable core, printed as one JSON object whose keys
//! mean what those of `shared/baselines/nerf_torch_bench.py` and `posenet_bench.py` mean, so that
//! the two can be run side by side and compared line by line.
//!
//! - `train-step`: one training step on B rays from random cameras and pixels at 504x378
//!   (focal 407, LLFF fern at 1/8), each camera a learnable pose (Euler angles + translation);
//!   NDC, `n_coarse` stratified plus `n_fine` importance samples (the fine pass evaluates both),
//!   loss MSE(coarse) + MSE(fine) + beta L_3D over ray triplets, backward to the fields and
//!   the poses, one Adam step. `--render` also times render-only passes. `--proposal` puts a
//!   proposal field on the coarse samples (`render.proposal`).
//! - `pose-net`: the pose net's forward and a training step (forward, backward, Adam) on a
//!   triplet stack of 9 x H x W; `--layers` also times each convolution alone, and
//!   `SANERF_SCALAR=1` runs every layer as im2col + GEMM instead of the direct kernels.
//! - `hash-grid`: the hash encoding's kernels alone, forward and fused backward, on points
//!   along rays; `SANERF_SCALAR=1` runs the scalar kernels instead of the SIMD ones.
//! - `empty-space RUN`: how much of a trained run's coarse sampling lies in empty or hidden
//!   space, per sample and in occupancy grids of the field's density (what a grid that skips
//!   empty cells could save).

use std::time::Instant;

use clap::{Parser, Subcommand};
use glam::{Affine3A, Vec3};
use sanerf::geom::Pinhole;
use sanerf::geom::pose::{Pose6, compose, rays_backward};
use sanerf::geom::rays::{Ray, ndc_ray, ndc_ray_backward, ray_from_pixel};
use sanerf::nn::adam::{Adam, AdamConfig};
use sanerf::nn::field::{Field, FieldConfig, FieldKind};
use sanerf::nn::hash_grid::{HashGrid, HashGridConfig};
use sanerf::nn::layers::relu;
use sanerf::nn::pose_net::PoseNet;
use sanerf::render::batch::{Fields, Sampling, render, render_backward, render_for_backward};
use sanerf::render::occupancy::{OccupancyGrid, Sparsity, sparsity};
use sanerf::rng::SplitMix64;
use sanerf::runner::load_run;
use sanerf::stages::render::RenderConfig;
use sanerf::train::loss::{LossWeights, sanerf_loss};
use sanerf::train::state::{current_poses, pose_net_params};

const W: u32 = 504;
const H: u32 = 378;
const FOCAL: f64 = 407.0;

/// Benchmarks of sanerf's differentiable core (one JSON object per run on stdout).
#[derive(Parser, Debug)]
#[command(version)]
struct Args {
    #[command(subcommand)]
    bench: Bench,
}

#[derive(Subcommand, Debug)]
enum Bench {
    /// A NeRF training step with learnable poses (and, with --render, render-only passes).
    TrainStep {
        /// `mlp` (the paper code's two 8x256 MLPs) or `hashgrid` (the CPU default).
        #[arg(long, default_value = "hashgrid")]
        field: String,
        /// Rays per step.
        #[arg(long, default_value_t = 1024)]
        batch: usize,
        /// Threads (rayon).
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Measured steps (after one warm-up step); the median is reported.
        #[arg(long, default_value_t = 3)]
        steps: usize,
        /// Coarse samples per ray.
        #[arg(long, default_value_t = 64)]
        n_coarse: usize,
        /// Fine samples per ray.
        #[arg(long, default_value_t = 64)]
        n_fine: usize,
        /// Weight of L_3D.
        #[arg(long, default_value_t = 0.1)]
        beta: f32,
        /// Also time render-only passes of the same batch.
        #[arg(long)]
        render: bool,
        /// Hash-table entries per level, as a power of two (instant-ngp and the PyTorch
        /// reference: 19).
        #[arg(long, default_value_t = 19)]
        log2_table: u32,
        /// A proposal field (`render.proposal`'s default shape) renders the `n_coarse`
        /// samples and the field only the `n_fine` drawn from its weights; the loss adds the
        /// interlevel term (weight 1) and drops the coarse pass's L_pr and L_3D.
        #[arg(long)]
        proposal: bool,
    },
    /// The pose net's forward pass and training step on a 9 x H x W triplet.
    PoseNet {
        /// Threads (rayon).
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Measured repetitions, after three warm-up passes; the median is reported.
        #[arg(long, default_value_t = 5)]
        reps: usize,
        /// Input height.
        #[arg(long, default_value_t = 378)]
        height: usize,
        /// Input width.
        #[arg(long, default_value_t = 504)]
        width: usize,
        /// Also time each convolution alone, forward and backward (`layers` in the output).
        #[arg(long)]
        layers: bool,
    },
    /// The hash encoding's forward and fused backward (point and table gradients), one thread.
    HashGrid {
        /// Rays; each gives `samples` points, sorted along it.
        #[arg(long, default_value_t = 1024)]
        rays: usize,
        /// Points per ray.
        #[arg(long, default_value_t = 128)]
        samples: usize,
        /// Entries per level, as a power of two.
        #[arg(long, default_value_t = 19)]
        log2_table: u32,
        /// Measured repetitions; the median is reported.
        #[arg(long, default_value_t = 5)]
        reps: usize,
    },
    /// The share of a trained run's coarse samples in empty or hidden space: per sample (its
    /// opacity, the transmittance before it) and per cell of occupancy grids of the field's
    /// density, on the rays of every `--views-every`-th training view (newest checkpoint).
    EmptySpace {
        /// The run folder.
        run: std::path::PathBuf,
        /// Every this many pixels in x and y.
        #[arg(long, default_value_t = 6)]
        stride: usize,
        /// Every this many views.
        #[arg(long, default_value_t = 4)]
        views_every: usize,
        /// A sample is empty below this opacity, hidden below this transmittance; a grid's
        /// cell is empty where its density gives less opacity over the median coarse interval.
        #[arg(long, default_value_t = 1e-3)]
        threshold: f32,
        /// Probe points per grid cell (the cell's density is their largest).
        #[arg(long, default_value_t = 4)]
        probes: usize,
    },
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Process CPU seconds, every thread's user and system time, to the nanosecond
/// (`CLOCK_PROCESS_CPUTIME_ID`; /proc/self/stat counts 10 ms ticks, which put a 0.1 s step at
/// 0.10 or 0.11 s).
#[expect(unsafe_code, reason = "clock_gettime through libc")]
fn cpu_seconds() -> f64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `t` is a valid timespec that the call writes; the clock id is a constant.
    if unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &raw mut t) } != 0 {
        return f64::NAN;
    }
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}

fn round(v: f64, digits: i32) -> f64 {
    let s = 10f64.powi(digits);
    (v * s).round() / s
}

struct Model {
    coarse: Field,
    fine: Option<Field>,
    coarse_adam: Vec<Adam>,
    fine_adam: Vec<Adam>,
    poses: Vec<Pose6>,
    proposal: bool,
}

impl Model {
    fn fields(&self) -> Fields<'_> {
        match &self.fine {
            Some(main) if self.proposal => Fields::with_proposal(&self.coarse, main),
            fine => Fields::new(&self.coarse, fine.as_ref()),
        }
    }
}

fn train_step(
    m: &mut Model,
    cam: &Pinhole,
    s: Sampling,
    batch: usize,
    beta: f32,
    rng: &mut SplitMix64,
) -> f32 {
    let n_cams = m.poses.len();
    let mut world = Vec::with_capacity(batch);
    let mut who = Vec::with_capacity(batch);
    let mut d_cam = Vec::with_capacity(batch);
    for _ in 0..batch {
        let c = rng.below(n_cams);
        let (x, y) = (rng.unit() * W as f32, rng.unit() * H as f32);
        let pose = compose(&Affine3A::IDENTITY, m.poses[c]);
        world.push(ray_from_pixel(cam, &pose, x, y));
        who.push(c);
        d_cam.push(Vec3::new(
            (x - cam.cx as f32) / cam.fx as f32,
            (y - cam.cy as f32) / cam.fy as f32,
            1.0,
        ));
    }
    let (fx, fy) = (cam.fx as f32, cam.fy as f32);
    let rays: Vec<Ray> = world
        .iter()
        .map(|r| ndc_ray(*r, fx, fy, W as f32, H as f32, 1.0))
        .collect();
    let target: Vec<Vec3> = (0..batch)
        .map(|_| Vec3::new(rng.unit(), rng.unit(), rng.unit()))
        .collect();
    let keypoints: Vec<[usize; 3]> = (0..batch / 3)
        .map(|k| [3 * k, 3 * k + 1, 3 * k + 2])
        .collect();
    let fields = m.fields();
    let seed = rng.next_u64();
    let renders = render_for_backward(fields, &rays, s, seed);
    let (terms, grads) = sanerf_loss(
        &renders,
        &target,
        &keypoints,
        LossWeights {
            alpha: 1.0,
            beta,
            proposal: m.proposal.then_some(1.0),
            l3d_cauchy: None,
            distortion: None,
        },
    );
    let g = render_backward(fields, &rays, &renders, &grads);
    // Poses: NDC back to world rays, then each camera's six parameters.
    let mut per_cam: Vec<(Vec<Vec3>, Vec<Vec3>, Vec<Vec3>)> = vec![Default::default(); n_cams];
    for k in 0..batch {
        let (go, gd) = ndc_ray_backward(
            world[k],
            fx,
            fy,
            W as f32,
            H as f32,
            1.0,
            g.d_origin[k],
            g.d_direction[k],
        );
        let e = &mut per_cam[who[k]];
        e.0.push(d_cam[k]);
        e.1.push(go);
        e.2.push(gd);
    }
    for (c, (dc, go, gd)) in per_cam.iter().enumerate() {
        let p = rays_backward(&Affine3A::IDENTITY, m.poses[c], dc, go, gd).to_array();
        let mut v = m.poses[c].to_array();
        v.iter_mut().zip(p).for_each(|(a, b)| *a -= 1e-3 * b);
        m.poses[c] = Pose6::from_slice(&v);
    }
    for ((p, a), gr) in m
        .coarse
        .params_mut()
        .into_iter()
        .zip(&mut m.coarse_adam)
        .zip(&g.coarse)
    {
        a.step(p, gr);
    }
    if let Some(f) = &mut m.fine {
        for ((p, a), gr) in f
            .params_mut()
            .into_iter()
            .zip(&mut m.fine_adam)
            .zip(&g.fine)
        {
            a.step(p, gr);
        }
    }
    terms.total
}

#[expect(clippy::too_many_arguments, reason = "the command's options")]
fn bench_train_step(
    field: &str,
    batch: usize,
    threads: usize,
    steps: usize,
    (n_coarse, n_fine): (usize, usize),
    beta: f32,
    with_render: bool,
    log2_table: u32,
    proposal: bool,
) -> Result<serde_json::Value, String> {
    let kind = match field {
        "mlp" => FieldKind::Mlp,
        "hashgrid" | "hash" => FieldKind::Hashgrid,
        other => return Err(format!("--field {other}: expected mlp or hashgrid")),
    };
    let mut cfg = match kind {
        FieldKind::Mlp => FieldConfig::mlp(),
        FieldKind::Hashgrid => FieldConfig::hashgrid(),
    };
    cfg.hash.log2_table = log2_table;
    let mut rng = SplitMix64::new(1);
    let mut uniform = || rng.unit();
    let first = if proposal {
        RenderConfig {
            proposal: true,
            ..RenderConfig::default()
        }
        .proposal_config()
    } else {
        cfg
    };
    let mut coarse = Field::new(first, &mut uniform);
    let mut fine = (kind == FieldKind::Mlp || proposal).then(|| Field::new(cfg, &mut uniform));
    let adam = AdamConfig::default();
    let coarse_adam = coarse
        .params_mut()
        .iter()
        .map(|p| Adam::new(adam, p.len()))
        .collect();
    let fine_adam = fine.as_mut().map_or_else(Vec::new, |f| {
        f.params_mut()
            .iter()
            .map(|p| Adam::new(adam, p.len()))
            .collect()
    });
    let mut prng = SplitMix64::new(2);
    let poses = (0..20)
        .map(|_| Pose6 {
            t: Vec3::new(prng.unit() - 0.5, prng.unit() - 0.5, 0.0) * 0.2,
            euler: Vec3::new(prng.unit() - 0.5, prng.unit() - 0.5, prng.unit() - 0.5) * 0.05,
        })
        .collect();
    let mut m = Model {
        coarse,
        fine,
        coarse_adam,
        fine_adam,
        poses,
        proposal,
    };
    let cam = Pinhole::centred(FOCAL, W, H);
    let s = Sampling {
        coarse: n_coarse,
        fine: n_fine,
        near: 0.0,
        far: 1.0,
        perturb: true,
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| e.to_string())?;
    let mut rng = SplitMix64::new(3);
    let (times, cpus, losses) = pool.install(|| {
        let mut times = Vec::new();
        let mut cpus = Vec::new();
        let mut losses = Vec::new();
        for i in 0..=steps {
            let (t0, c0) = (Instant::now(), cpu_seconds());
            losses.push(train_step(&mut m, &cam, s, batch, beta, &mut rng));
            if i > 0 {
                times.push(t0.elapsed().as_secs_f64());
                cpus.push(cpu_seconds() - c0);
            }
        }
        (times, cpus, losses)
    });
    let med = median(times.clone());
    let mut out = serde_json::json!({
        "field": field,
        "log2_table": log2_table,
        "batch": batch,
        "threads": threads,
        "n_coarse": n_coarse,
        "n_fine_evaluated": if proposal { n_fine } else { n_coarse + n_fine },
        // A shared field (hashgrid) reuses the coarse samples' values in the fine pass; with
        // a proposal field, the field evaluates the fine samples alone.
        "field_evaluations_per_ray": match (m.fine.is_none(), proposal) {
            (true, _) => n_coarse + n_fine,
            (false, true) => n_fine,
            (false, false) => 2 * n_coarse + n_fine,
        },
        "proposal": proposal,
        "steps": steps,
        "step_s_median": round(med, 4),
        "step_s_min": round(times.iter().copied().fold(f64::INFINITY, f64::min), 4),
        "step_s_max": round(times.iter().copied().fold(0.0, f64::max), 4),
        "train_rays_per_s": round(batch as f64 / med, 1),
        "step_cpu_s_median": round(median(cpus.clone()), 4),
        "train_rays_per_cpu_s": round(batch as f64 / median(cpus), 1),
        "loss_first_last": [losses.first(), losses.last()],
    });
    if with_render {
        let mut rtimes = Vec::new();
        let mut rcpus = Vec::new();
        let fields = m.fields();
        let mut r = SplitMix64::new(4);
        let rays: Vec<Ray> = (0..batch)
            .map(|_| {
                let c = compose(&Affine3A::IDENTITY, m.poses[r.below(m.poses.len())]);
                let ray = ray_from_pixel(&cam, &c, r.unit() * W as f32, r.unit() * H as f32);
                ndc_ray(ray, cam.fx as f32, cam.fy as f32, W as f32, H as f32, 1.0)
            })
            .collect();
        let eval = Sampling {
            perturb: false,
            ..s
        };
        pool.install(|| {
            for i in 0..=steps {
                let (t0, c0) = (Instant::now(), cpu_seconds());
                std::hint::black_box(render(fields, &rays, eval, 0));
                if i > 0 {
                    rtimes.push(t0.elapsed().as_secs_f64());
                    rcpus.push(cpu_seconds() - c0);
                }
            }
        });
        let rm = median(rtimes);
        out["render_rays"] = batch.into();
        out["render_rays_per_s"] = round(batch as f64 / rm, 1).into();
        out["render_s_per_504x378_image"] = round(f64::from(W * H) / (batch as f64 / rm), 1).into();
        out["render_rays_per_cpu_s"] = round(batch as f64 / median(rcpus), 1).into();
    }
    Ok(out)
}

fn bench_pose_net(
    threads: usize,
    reps: usize,
    height: usize,
    width: usize,
    layers: bool,
) -> Result<serde_json::Value, String> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| e.to_string())?;
    let mut net = PoseNet::new(1);
    let mut adam: Vec<Adam> = pose_net_params(&mut net)
        .iter()
        .map(|p| Adam::new(AdamConfig::default(), p.len()))
        .collect();
    let mut r = SplitMix64::new(5);
    let x: Vec<f32> = (0..9 * height * width)
        .map(|_| r.unit() * 2.0 - 1.0)
        .collect();
    // Passes before the timed ones: PyTorch's script runs three before its timed forward
    // passes (two counting FLOPs, one warm-up); here the first three passes on two threads
    // ran up to 3x slower while the allocator's per-thread heaps grew.
    const WARM_UP: usize = 3;
    let mut time = |train: bool, net: &mut PoseNet| {
        let (mut ws, mut cs) = (Vec::new(), Vec::new());
        for i in 0..reps + WARM_UP {
            // The input is built outside the timing, as PyTorch's bench builds its tensor.
            let input = x.clone();
            let (t0, c0) = (Instant::now(), cpu_seconds());
            pool.install(|| {
                let (out, cache) = net.forward(input, height, width);
                if train {
                    let d = out.map(|v| 2.0 * v);
                    let g = net.backward(&cache, &d);
                    let grads = g.into_tensors();
                    for ((p, a), gr) in pose_net_params(net).into_iter().zip(&mut adam).zip(&grads)
                    {
                        a.step(p, gr);
                    }
                }
            });
            if i >= WARM_UP {
                ws.push(t0.elapsed().as_secs_f64());
                cs.push(cpu_seconds() - c0);
            }
        }
        serde_json::json!({
            "wall_ms_median": round(1e3 * median(ws), 2),
            "cpu_ms_median": round(1e3 * median(cs), 2),
        })
    };
    let forward = time(false, &mut net);
    let train = time(true, &mut net);
    let params: usize = net
        .layers
        .iter()
        .map(|l| l.weight.len() + l.bias.len())
        .sum();
    let mut out = serde_json::json!({
        "threads": threads,
        "input": [1, 9, height, width],
        "params": params,
        "forward": forward,
        "train_step": train,
    });
    if layers {
        out["layers"] = pool.install(|| pose_net_layers(&net, x, (height, width), reps));
    }
    Ok(out)
}

/// Each convolution of `net` alone on the activations of a forward pass from `x`: median wall
/// milliseconds of its forward pass and of its backward pass (with the input gradient but for
/// the first layer's), and the forward's GFLOP/s.
fn pose_net_layers(
    net: &PoseNet,
    mut x: Vec<f32>,
    (mut h, mut w): (usize, usize),
    reps: usize,
) -> serde_json::Value {
    let mut rows = Vec::new();
    for (i, layer) in net.layers.iter().enumerate() {
        let (oh, ow) = layer.output_size(h, w);
        let dy: Vec<f32> = (0..layer.outputs * oh * ow)
            .map(|j| (j % 7) as f32 * 0.1 - 0.3)
            .collect();
        let (mut fs, mut bs) = (Vec::new(), Vec::new());
        let mut y = Vec::new();
        for rep in 0..=reps {
            let t0 = Instant::now();
            y = layer.forward(&x, h, w);
            let t1 = Instant::now();
            std::hint::black_box(layer.backward(&x, h, w, &dy, i > 0));
            if rep > 0 {
                fs.push((t1 - t0).as_secs_f64());
                bs.push(t1.elapsed().as_secs_f64());
            }
        }
        let flop = 2.0 * (layer.weight.len() * oh * ow) as f64;
        let forward = median(fs);
        rows.push(serde_json::json!({
            "layer": i,
            "inputs": layer.inputs,
            "outputs": [layer.outputs, oh, ow],
            "kernel": layer.kernel,
            "forward_ms": round(1e3 * forward, 3),
            "backward_ms": round(1e3 * median(bs), 3),
            "forward_gflop_per_s": round(flop / forward / 1e9, 1),
        }));
        x = relu(&y);
        (h, w) = (oh, ow);
    }
    rows.into()
}

/// Points along `rays` random rays across the unit cube (near z = 0 to far z = 1, as the NDC
/// box maps them), `samples` each at sorted random depths: a training batch's coherence.
fn ray_points(rays: usize, samples: usize, rng: &mut SplitMix64) -> Vec<Vec3> {
    let mut out = Vec::with_capacity(rays * samples);
    for _ in 0..rays {
        let a = Vec3::new(rng.unit(), rng.unit(), 0.0) * 0.6 + Vec3::new(0.2, 0.2, 0.0);
        let b = a + Vec3::new(rng.unit() - 0.5, rng.unit() - 0.5, 5.0) * 0.2;
        let mut t: Vec<f32> = (0..samples).map(|_| rng.unit()).collect();
        t.sort_by(f32::total_cmp);
        out.extend(t.iter().map(|t| a + (b - a) * *t));
    }
    out
}

fn bench_empty_space(
    run_dir: &std::path::Path,
    stride: usize,
    views_every: usize,
    threshold: f32,
    probes: usize,
) -> Result<serde_json::Value, String> {
    if !(threshold > 0.0 && threshold < 1.0) {
        return Err(format!("--threshold {threshold}: not in (0, 1)"));
    }
    let run = load_run(run_dir).map_err(|e| sanerf::runner::error_chain(&e))?;
    let s = &run.setup.setup;
    let sampling = run.pipeline.file.render.sampling(run.setup.t_range, false);
    let field = run.pipeline.file.render.fields(&run.state);
    let poses = current_poses(&run.state, s);
    let mut total = Sparsity::default();
    let (mut points, mut deltas) = (Vec::new(), Vec::new());
    let views: Vec<usize> = (0..s.images.len())
        .filter(|&k| !s.is_test[k] && poses[k].is_some())
        .step_by(views_every)
        .collect();
    for &k in &views {
        let (cam, pose) = (&s.cameras[k], poses[k].unwrap_or_default());
        let pixels: Vec<[f32; 2]> = (0..cam.height as usize)
            .step_by(stride)
            .flat_map(|y| {
                (0..cam.width as usize)
                    .step_by(stride)
                    .map(move |x| [x as f32, y as f32])
            })
            .collect();
        let rays: Vec<Ray> = pixels
            .iter()
            .map(|p| s.space.warp(ray_from_pixel(cam, &pose, p[0], p[1])))
            .collect();
        let unjittered = Sampling {
            perturb: false,
            ..sampling
        };
        for (r, ray) in render(field, &rays, unjittered, 0).iter().zip(&rays) {
            total += sparsity(&r.coarse, threshold, threshold);
            points.extend(r.coarse.t.iter().map(|t| ray.origin + ray.direction * *t));
            deltas.extend_from_slice(&r.coarse.delta);
        }
    }
    if points.is_empty() {
        return Err(format!(
            "{}: no training view with a pose",
            run_dir.display()
        ));
    }
    let lo = points.iter().fold(Vec3::splat(f32::MAX), |a, p| a.min(*p));
    let hi = points.iter().fold(Vec3::splat(f32::MIN), |a, p| a.max(*p));
    let sigma =
        -(1.0 - threshold).ln() / median(deltas.iter().map(|d| f64::from(*d)).collect()) as f32;
    let share = |n: usize| round(n as f64 / total.samples as f64, 4);
    let grids: Vec<serde_json::Value> = [32, 64, 128]
        .into_iter()
        .map(|res| {
            let grid = OccupancyGrid::from_field(field.coarse, (lo, hi), res, probes, 0);
            let inside = points.iter().filter(|p| grid.occupied(**p, sigma)).count();
            serde_json::json!({
                "res": res,
                "cells_occupied": round(grid.occupied_fraction(sigma), 4),
                "samples_in_occupied_cells": share(inside),
            })
        })
        .collect();
    Ok(serde_json::json!({
        "bench": "empty_space",
        "run": run_dir.display().to_string(),
        "step": run.state.step,
        "views": views.len(),
        "coarse_samples": total.samples,
        "transparent": share(total.transparent),
        "occluded": share(total.occluded),
        "transparent_or_occluded": share(total.either),
        "grid_sigma_threshold": round(f64::from(sigma), 4),
        "box": [lo.to_array(), hi.to_array()],
        "grids": grids,
    }))
}

fn bench_hash_grid(
    rays: usize,
    samples: usize,
    log2_table: u32,
    reps: usize,
) -> Result<serde_json::Value, String> {
    let mut rng = SplitMix64::new(5);
    let config = HashGridConfig {
        log2_table,
        ..HashGridConfig::default()
    };
    let grid = HashGrid::new(config, &mut || rng.unit());
    let points = ray_points(rays, samples, &mut rng);
    let d_enc: Vec<f32> = (0..points.len() * grid.width())
        .map(|_| rng.unit() - 0.5)
        .collect();
    let mut grad = vec![0.0; grid.table.len()];
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .map_err(|e| e.to_string())?;
    let (mut fwd, mut bwd) = (Vec::new(), Vec::new());
    let mut check = 0.0f64;
    pool.install(|| {
        for _ in 0..=reps {
            let t = Instant::now();
            let enc = grid.forward(&points);
            fwd.push(t.elapsed().as_secs_f64());
            check += f64::from(enc[enc.len() / 2]);
            let t = Instant::now();
            let d = grid.backward(&[(&points, &d_enc)], &mut grad);
            bwd.push(t.elapsed().as_secs_f64());
            check += f64::from(d[0][0].x);
        }
    });
    // The first repetition warms the caches and faults the buffers in.
    let (f, b) = (median(fwd[1..].to_vec()), median(bwd[1..].to_vec()));
    let lookups = (points.len() * grid.resolutions.len()) as f64;
    Ok(serde_json::json!({
        "points": points.len(),
        "levels": grid.resolutions.len(),
        "log2_table": log2_table,
        "kernel": if std::env::var("SANERF_SCALAR").is_ok_and(|v| v == "1") { "scalar" } else { "simd where the CPU has it" },
        "forward_points_per_s": round(points.len() as f64 / f, 0),
        "backward_points_per_s": round(points.len() as f64 / b, 0),
        "forward_ns_per_point_level": round(f / lookups * 1e9, 2),
        "backward_ns_per_point_level": round(b / lookups * 1e9, 2),
        "checksum": check,
    }))
}

fn main() -> std::process::ExitCode {
    sanerf::retain_freed_memory();
    let args = Args::parse();
    let result = match args.bench {
        Bench::TrainStep {
            field,
            batch,
            threads,
            steps,
            n_coarse,
            n_fine,
            beta,
            render,
            log2_table,
            proposal,
        } => bench_train_step(
            &field,
            batch,
            threads,
            steps.max(1),
            (n_coarse, n_fine),
            beta,
            render,
            log2_table,
            proposal,
        ),
        Bench::PoseNet {
            threads,
            reps,
            height,
            width,
            layers,
        } => bench_pose_net(threads, reps.max(1), height, width, layers),
        Bench::HashGrid {
            rays,
            samples,
            log2_table,
            reps,
        } => bench_hash_grid(rays, samples, log2_table, reps.max(1)),
        Bench::EmptySpace {
            run,
            stride,
            views_every,
            threshold,
            probes,
        } => bench_empty_space(
            &run,
            stride.max(1),
            views_every.max(1),
            threshold,
            probes.max(1),
        ),
    };
    match result {
        Ok(v) => {
            #[expect(
                clippy::print_stdout,
                reason = "the benchmark's output is its JSON line"
            )]
            {
                println!("{v}");
            }
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::from(2)
        }
    }
}
