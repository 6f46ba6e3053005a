//! Rendering a batch of rays through fields, coarse then fine (nerf-pytorch's
//! `render_rays`, without view directions), and its backward pass to the fields' parameters
//! and to every ray's origin and direction.
//!
//! - Coarse: `coarse` stratified samples in `[near, far]`, jittered when `perturb`.
//! - Fine: `fine` more samples drawn from the coarse weights ([`sample_pdf`], no gradient),
//!   merged with the coarse ones and sorted, rendered through the fine field. When one field
//!   serves both passes, only the new samples go through it: the coarse samples' values are
//!   the same, so they are merged in, and in the backward pass each of them takes the sum of
//!   its two passes' gradients (a third less field work at 64 + 64 samples).
//! - Proposal ([`Fields::with_proposal`]): a small proposal field renders the coarse samples,
//!   and the field only the fine ones, unmerged; the proposal pass's only gradient is the
//!   interlevel loss's ([`super::proposal`]) with respect to its weights, and it stops at the
//!   proposal field's parameters.
//! - `delta_i = (t_{i+1} - t_i) |d|`, the last `1e10 |d|` (a far wall): the direction's length
//!   is folded in, as nerf-pytorch does, so that opacity is per unit of length along every ray.
//!   (Without it, opacity was per unit of `t`, whose length differs from camera to camera in
//!   NDC: started at the true poses of the generated scene, 1000 steps turned them by 0.58
//!   degrees, against 0.22 with it.)
//!
//! Rays go in fixed chunks of [`CHUNK_RAYS`], in parallel; gradients are summed chunk by chunk
//! in order, and the jitter is a hash of `(seed, ray, sample)`, so results are bit-identical
//! for any thread count.

use glam::Vec3;
use rayon::prelude::*;

use super::volume::{
    RayOutput, RayOutputGrad, composite, composite_backward, expected_point,
    expected_point_backward, weights_backward,
};
use crate::geom::rays::{Ray, sample_pdf, stratified};
use crate::nn::field::{BatchGrad, Field, Wanted};
use crate::rng::hash_unit;

/// Rays per parallel chunk.
pub const CHUNK_RAYS: usize = 64;
const FAR_DELTA: f32 = 1e10;

/// How rays are sampled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sampling {
    /// Coarse samples per ray.
    pub coarse: usize,
    /// Fine samples per ray (0: coarse only).
    pub fine: usize,
    /// Near bound of `t`.
    pub near: f32,
    /// Far bound of `t`.
    pub far: f32,
    /// Jitter the samples (training) or not (evaluation).
    pub perturb: bool,
}

/// The coarse and fine fields; the same field may serve both.
#[derive(Debug, Clone, Copy)]
pub struct Fields<'a> {
    /// Renders the coarse samples.
    pub coarse: &'a Field,
    /// Renders the fine samples.
    pub fine: &'a Field,
    /// Whether `fine` is `coarse` (their gradients are then summed).
    pub shared: bool,
    /// Whether `coarse` is a proposal field ([`super::proposal`]): the fine pass then renders
    /// only the samples drawn from its weights, and the coarse pass's gradient comes from
    /// [`RayGrad::proposal`] alone and stops at its field, short of the rays.
    pub proposal: bool,
}

impl<'a> Fields<'a> {
    /// `coarse` for the coarse pass, and `fine` for the fine pass when given; without it,
    /// `coarse` serves both (shared).
    pub fn new(coarse: &'a Field, fine: Option<&'a Field>) -> Self {
        Self {
            coarse,
            fine: fine.unwrap_or(coarse),
            shared: fine.is_none(),
            proposal: false,
        }
    }

    /// A proposal field for the coarse samples and `main` for the fine ones.
    pub fn with_proposal(proposal: &'a Field, main: &'a Field) -> Self {
        Self {
            coarse: proposal,
            fine: main,
            shared: false,
            proposal: true,
        }
    }
}

/// One pass of one ray: its samples, the field's values and the composite.
#[derive(Debug, Clone, PartialEq)]
pub struct Pass {
    /// Sample distances.
    pub t: Vec<f32>,
    /// Interval lengths.
    pub delta: Vec<f32>,
    /// Densities.
    pub sigma: Vec<f32>,
    /// Colours.
    pub rgb: Vec<Vec3>,
    /// The composite.
    pub out: RayOutput,
    /// The expected point `o + d * depth / opacity`, `None` when masked.
    pub point: Option<Vec3>,
    /// Per sample, whether its value is the coarse pass's (a fine pass through a shared
    /// field); empty when the pass evaluated every sample itself.
    pub reused: Vec<bool>,
    /// What the field kept of the forward pass at the samples that this pass evaluated, a row
    /// a sample in order ([`Field::forward_encoded`]: the hash encoding, or the MLP's
    /// activations), when rendered by [`render_for_backward`]; empty otherwise.
    pub enc: Vec<f32>,
}

/// A ray's coarse and (optional) fine pass.
#[derive(Debug, Clone, PartialEq)]
pub struct RayRender {
    /// Coarse pass.
    pub coarse: Pass,
    /// Fine pass.
    pub fine: Option<Pass>,
}

impl RayRender {
    /// The fine pass if any, else the coarse one.
    pub fn last(&self) -> &Pass {
        self.fine.as_ref().unwrap_or(&self.coarse)
    }
}

/// The loss's gradient with respect to one pass of a ray.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PassGrad {
    /// Colour, depth and opacity.
    pub out: RayOutputGrad,
    /// The expected point.
    pub point: Vec3,
}

/// The loss's gradient with respect to a ray's passes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RayGrad {
    /// Coarse pass.
    pub coarse: PassGrad,
    /// Fine pass.
    pub fine: PassGrad,
    /// With a proposal field, the gradient with respect to the coarse pass's weights (the
    /// interlevel loss's), which is all that reaches that field; empty otherwise.
    pub proposal: Vec<f32>,
    /// The gradient with respect to the last pass's weights (the distortion loss's), added to
    /// what its colour and expected point give them; empty: none.
    pub weights: Vec<f32>,
}

/// Gradients of a batch.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RenderGrad {
    /// The coarse field's tensors (with the fine field's added when shared).
    pub coarse: Vec<Vec<f32>>,
    /// The fine field's tensors (empty when shared or without fine samples).
    pub fine: Vec<Vec<f32>>,
    /// Per ray, with respect to the origin.
    pub d_origin: Vec<Vec3>,
    /// Per ray, with respect to the direction.
    pub d_direction: Vec<Vec3>,
}

/// The intervals of samples `t` along a ray whose direction is `length` long.
fn deltas(t: &[f32], length: f32) -> Vec<f32> {
    let mut d: Vec<f32> = t.windows(2).map(|w| (w[1] - w[0]) * length).collect();
    d.push(FAR_DELTA * length);
    d
}

fn points(rays: &[Ray], ts: &[Vec<f32>]) -> Vec<Vec3> {
    rays.iter()
        .zip(ts)
        .flat_map(|(r, t)| t.iter().map(move |ti| r.origin + *ti * r.direction))
        .collect()
}

/// A pass from its samples and their values.
fn pass(r: &Ray, t: Vec<f32>, v: Values, reused: Vec<bool>) -> Pass {
    let Values { sigma, rgb, enc } = v;
    let delta = deltas(&t, r.direction.length());
    let o = composite(&sigma, &rgb, &t, &delta);
    Pass {
        point: expected_point(r.origin, r.direction, &o),
        t,
        delta,
        sigma,
        rgb,
        out: o,
        reused,
        enc,
    }
}

/// A ray's samples' values: densities, colours and (kept or empty) encoding.
struct Values {
    sigma: Vec<f32>,
    rgb: Vec<Vec3>,
    enc: Vec<f32>,
}

/// Evaluates `field` at every ray's samples `ts`: per ray, its values, with the encoding
/// when `keep`.
fn evaluate(field: &Field, rays: &[Ray], ts: &[Vec<f32>], keep: bool) -> Vec<Values> {
    let (out, enc) = field.forward_encoded(&points(rays, ts), keep);
    let width = enc.len() / out.sigma.len().max(1);
    let mut k = 0;
    ts.iter()
        .map(|t| {
            let n = t.len();
            let v = Values {
                sigma: out.sigma[k..k + n].to_vec(),
                rgb: out.rgb[k..k + n].to_vec(),
                enc: enc[k * width..(k + n) * width].to_vec(),
            };
            k += n;
            v
        })
        .collect()
}

fn shade(field: &Field, rays: &[Ray], ts: Vec<Vec<f32>>, keep: bool) -> Vec<Pass> {
    let values = evaluate(field, rays, &ts, keep);
    rays.iter()
        .zip(ts)
        .zip(values)
        .map(|((r, t), v)| pass(r, t, v, Vec::new()))
        .collect()
}

/// The fine pass through the coarse pass's own field: `new_t` (sorted, per ray) is evaluated
/// and merged with the coarse samples, in the order that a stable sort of `[new, coarse]`
/// gives.
fn shade_reusing(
    field: &Field,
    rays: &[Ray],
    coarse: &[Pass],
    new_t: Vec<Vec<f32>>,
    keep: bool,
) -> Vec<Pass> {
    let values = evaluate(field, rays, &new_t, keep);
    rays.iter()
        .zip(coarse)
        .zip(new_t.iter().zip(values))
        .map(|((r, c), (nt, new))| {
            let (ns, nc) = (&new.sigma, &new.rgb);
            let n = c.t.len() + nt.len();
            let (mut t, mut sigma, mut rgb) = (
                Vec::with_capacity(n),
                Vec::with_capacity(n),
                Vec::with_capacity(n),
            );
            let mut reused = Vec::with_capacity(n);
            let (mut i, mut j) = (0, 0);
            while i < nt.len() || j < c.t.len() {
                let take_new = j == c.t.len() || (i < nt.len() && nt[i] <= c.t[j]);
                if take_new {
                    t.push(nt[i]);
                    sigma.push(ns[i]);
                    rgb.push(nc[i]);
                    i += 1;
                } else {
                    t.push(c.t[j]);
                    sigma.push(c.sigma[j]);
                    rgb.push(c.rgb[j]);
                    j += 1;
                }
                reused.push(!take_new);
            }
            let v = Values {
                sigma,
                rgb,
                enc: new.enc,
            };
            pass(r, t, v, reused)
        })
        .collect()
}

fn render_chunk(
    fields: Fields<'_>,
    rays: &[Ray],
    first: usize,
    s: Sampling,
    seed: u64,
    keep: bool,
) -> Vec<RayRender> {
    let jitter = |ray: usize, k: usize, salt: u64| {
        if s.perturb {
            hash_unit(seed ^ salt, (first + ray) as u64, k as u64)
        } else {
            0.5
        }
    };
    let coarse_t: Vec<Vec<f32>> = (0..rays.len())
        .map(|r| {
            let u: Vec<f32> = (0..s.coarse).map(|k| jitter(r, k, 0)).collect();
            stratified(s.near, s.far, s.coarse, &u)
        })
        .collect();
    let coarse = shade(fields.coarse, rays, coarse_t, keep);
    if s.fine == 0 {
        return coarse
            .into_iter()
            .map(|c| RayRender {
                coarse: c,
                fine: None,
            })
            .collect();
    }
    let fine_t: Vec<Vec<f32>> = coarse
        .iter()
        .enumerate()
        .map(|(r, c)| {
            let n = c.t.len();
            // Bins between consecutive coarse samples; the end samples' weights are dropped,
            // as nerf-pytorch does.
            let edges: Vec<f32> = c.t.windows(2).map(|w| 0.5 * (w[0] + w[1])).collect();
            let w = &c.out.weights[1..n - 1];
            let u: Vec<f32> = (0..s.fine)
                .map(|k| {
                    if s.perturb {
                        jitter(r, k, 0x5eed)
                    } else {
                        (k as f32 + 0.5) / s.fine as f32
                    }
                })
                .collect();
            let mut u = u;
            u.sort_by(f32::total_cmp);
            let mut t = sample_pdf(&edges, w, &u);
            // A shared field merges the new samples into the coarse ones, which needs them
            // sorted (sample_pdf keeps them so; this makes sure); a field of its own takes both,
            // unless the coarse field is a proposal field.
            if !fields.shared && !fields.proposal {
                t.extend_from_slice(&c.t);
            }
            t.sort_by(f32::total_cmp);
            t
        })
        .collect();
    let fine = if fields.shared {
        shade_reusing(fields.coarse, rays, &coarse, fine_t, keep)
    } else {
        shade(fields.fine, rays, fine_t, keep)
    };
    coarse
        .into_iter()
        .zip(fine)
        .map(|(c, f)| RayRender {
            coarse: c,
            fine: Some(f),
        })
        .collect()
}

/// Renders `rays` (coarse, then fine when `s.fine > 0`).
///
/// # Panics
/// When `s.coarse < 3` with fine samples (the importance bins need them).
pub fn render(fields: Fields<'_>, rays: &[Ray], s: Sampling, seed: u64) -> Vec<RayRender> {
    render_keeping(fields, rays, s, seed, false)
}

/// As [`render`], keeping what each pass's field keeps of its forward pass (`Pass::enc`), so
/// that [`render_backward`] and [`render_ray_backward`] need not recompute it: for batches
/// that a backward pass follows (128 bytes a sample for the hash grid at 16 levels; 8.7 kB
/// for the paper's MLP, about 1.7 GB for a batch of 1024 rays at 64 + 128 samples).
///
/// # Panics
/// As [`render`].
pub fn render_for_backward(
    fields: Fields<'_>,
    rays: &[Ray],
    s: Sampling,
    seed: u64,
) -> Vec<RayRender> {
    render_keeping(fields, rays, s, seed, true)
}

fn render_keeping(
    fields: Fields<'_>,
    rays: &[Ray],
    s: Sampling,
    seed: u64,
    keep: bool,
) -> Vec<RayRender> {
    assert!(
        s.fine == 0 || s.coarse >= 3,
        "fine sampling needs 3 coarse samples"
    );
    rays.par_chunks(CHUNK_RAYS)
        .enumerate()
        .flat_map_iter(|(c, chunk)| render_chunk(fields, chunk, c * CHUNK_RAYS, s, seed, keep))
        .collect()
}

/// Per-sample gradients of one pass and its ray's origin/direction gradient from the point
/// and from the intervals' length.
fn pass_backward(
    ray: &Ray,
    p: &Pass,
    g: &PassGrad,
    d_weights: &[f32],
) -> (Vec<f32>, Vec<Vec3>, Vec3, Vec3) {
    let (d_o, mut d_d, mut d_w) = expected_point_backward(ray.direction, &p.out, &p.t, g.point);
    for (a, b) in d_w.iter_mut().zip(d_weights) {
        *a += b;
    }
    let (d_sigma, d_rgb) = composite_backward(&p.out, &p.rgb, &p.t, &p.delta, g.out, Some(&d_w));
    // Opacity depends on sigma_i delta_i with delta_i proportional to |d|, so
    // dL/d|d| = sum_i sigma_i dL/dsigma_i / |d|, and d|d|/dd = d / |d|.
    let length2 = ray.direction.length_squared();
    if length2 > 0.0 {
        let s: f32 = p.sigma.iter().zip(&d_sigma).map(|(s, g)| s * g).sum();
        d_d += ray.direction * (s / length2);
    }
    (d_sigma, d_rgb, d_o, d_d)
}

/// One field's backward pass over a chunk's rays.
struct FieldGrad {
    /// Its samples, ray by ray: distances, then points.
    ts: Vec<Vec<f32>>,
    points: Vec<Vec3>,
    grad: BatchGrad,
}

struct ChunkGrad {
    /// The coarse field's (with the fine pass's, when the field is shared).
    coarse: FieldGrad,
    /// The fine field's, when it is a field of its own.
    fine: Option<FieldGrad>,
    d_origin: Vec<Vec3>,
    d_direction: Vec<Vec3>,
}

/// Per ray, a pass's samples' gradients (densities, colours), with `d_weights[k]` (when
/// given) added to ray `k`'s weights' gradient; the rays' own gradients, from the expected
/// point and the intervals, are added to `d_origin` and `d_direction`.
fn sample_grads(
    rays: &[Ray],
    passes: &[&Pass],
    grads: &[PassGrad],
    d_weights: Option<&[RayGrad]>,
    d_origin: &mut [Vec3],
    d_direction: &mut [Vec3],
) -> Vec<(Vec<f32>, Vec<Vec3>)> {
    (0..rays.len())
        .map(|k| {
            let extra = d_weights.map_or(&[][..], |g| g[k].weights.as_slice());
            let (ds, dc, d_o, d_d) = pass_backward(&rays[k], passes[k], &grads[k], extra);
            d_origin[k] += d_o;
            d_direction[k] += d_d;
            (ds, dc)
        })
        .collect()
}

/// Per ray, a proposal pass's samples' gradients (densities; colours zero) from the
/// gradient with respect to its weights (none: zero); nothing reaches the rays.
fn proposal_grads(passes: &[&Pass], grads: &[RayGrad]) -> Vec<(Vec<f32>, Vec<Vec3>)> {
    passes
        .iter()
        .zip(grads)
        .map(|(p, g)| {
            let n = p.t.len();
            let d_sigma = if g.proposal.len() == n {
                weights_backward(&p.out, &p.delta, &g.proposal)
            } else {
                vec![0.0; n]
            };
            (d_sigma, vec![Vec3::ZERO; n])
        })
        .collect()
}

/// The backward pass of `field` at each ray's samples `ts`, whose gradients are `g`; the
/// points' gradients, when `wanted` forms them here, are carried onto the rays.
#[expect(
    clippy::too_many_arguments,
    reason = "the pieces of one chunk's backward pass"
)]
fn field_backward(
    field: &Field,
    rays: &[Ray],
    ts: &[Vec<f32>],
    enc: Vec<f32>,
    g: &[(Vec<f32>, Vec<Vec3>)],
    d_origin: &mut [Vec3],
    d_direction: &mut [Vec3],
    wanted: Wanted,
) -> FieldGrad {
    let d_sigma: Vec<f32> = g.iter().flat_map(|x| x.0.iter().copied()).collect();
    let d_rgb: Vec<Vec3> = g.iter().flat_map(|x| x.1.iter().copied()).collect();
    let pts = points(rays, ts);
    let bg = field.backward_encoded(&pts, enc, &d_sigma, &d_rgb, wanted);
    add_point_grads(ts, &bg.d_points, d_origin, d_direction);
    FieldGrad {
        ts: ts.to_vec(),
        points: pts,
        grad: bg,
    }
}

/// Carries the samples' point gradients `d_points` (ray by ray, at distances `ts`; none when
/// empty) onto the rays: `x = o + t d`, so `dL/do = sum dL/dx` and `dL/dd = sum t dL/dx`.
fn add_point_grads(
    ts: &[Vec<f32>],
    d_points: &[Vec3],
    d_origin: &mut [Vec3],
    d_direction: &mut [Vec3],
) {
    if d_points.is_empty() {
        return;
    }
    let mut i = 0;
    for (k, t) in ts.iter().enumerate() {
        for t in t {
            d_origin[k] += d_points[i];
            d_direction[k] += *t * d_points[i];
            i += 1;
        }
    }
}

/// A shared field's samples of one ray, each once: the coarse ones, whose gradients gain
/// those of their reuse in the fine pass, then the fine pass's new ones.
fn merge_reused(
    coarse: &Pass,
    fine: &Pass,
    (mut ds, mut dc): (Vec<f32>, Vec<Vec3>),
    (fs, fc): (Vec<f32>, Vec<Vec3>),
) -> (Vec<f32>, (Vec<f32>, Vec<Vec3>)) {
    let mut t = coarse.t.clone();
    let mut j = 0;
    for (i, &ti) in fine.t.iter().enumerate() {
        if fine.reused.get(i).copied().unwrap_or(false) {
            ds[j] += fs[i];
            dc[j] += fc[i];
            j += 1;
        } else {
            t.push(ti);
            ds.push(fs[i]);
            dc.push(fc[i]);
        }
    }
    (t, (ds, dc))
}

/// The passes' kept encodings in evaluation order; empty unless every pass kept its own.
fn encodings(passes: &[&Pass]) -> Vec<f32> {
    if passes.iter().any(|p| p.enc.is_empty()) {
        return Vec::new();
    }
    passes.iter().flat_map(|p| p.enc.iter().copied()).collect()
}

/// Each chunk's gradients, as `wanted` says.
fn chunk_grads(
    fields: Fields<'_>,
    rays: &[Ray],
    renders: &[RayRender],
    grads: &[RayGrad],
    wanted: Wanted,
) -> Vec<ChunkGrad> {
    rays.par_chunks(CHUNK_RAYS)
        .zip(renders.par_chunks(CHUNK_RAYS))
        .zip(grads.par_chunks(CHUNK_RAYS))
        .map(|((rays, renders), grads)| {
            let n = rays.len();
            let mut d_origin = vec![Vec3::ZERO; n];
            let mut d_direction = vec![Vec3::ZERO; n];
            let coarse: Vec<&Pass> = renders.iter().map(|r| &r.coarse).collect();
            let gc: Vec<PassGrad> = grads.iter().map(|g| g.coarse).collect();
            let mut ts: Vec<Vec<f32>> = coarse.iter().map(|p| p.t.clone()).collect();
            let mut enc = encodings(&coarse);
            let fine: Option<Vec<&Pass>> = renders.iter().map(|r| r.fine.as_ref()).collect();
            // The weights' own gradients are the last pass's.
            let (last_c, last_f) = match fine {
                Some(_) => (None, Some(grads)),
                None => (Some(grads), None),
            };
            let mut g = if fields.proposal {
                proposal_grads(&coarse, grads)
            } else {
                sample_grads(rays, &coarse, &gc, last_c, &mut d_origin, &mut d_direction)
            };
            let mut own_fine = None;
            if let Some(fine) = fine {
                let gf: Vec<PassGrad> = grads.iter().map(|g| g.fine).collect();
                let g_fine =
                    sample_grads(rays, &fine, &gf, last_f, &mut d_origin, &mut d_direction);
                if fields.shared {
                    // merge_reused's order: per ray, the coarse samples, then the new ones.
                    let both: Vec<&Pass> = coarse
                        .iter()
                        .zip(&fine)
                        .flat_map(|(c, f)| [*c, *f])
                        .collect();
                    enc = encodings(&both);
                    (ts, g) = coarse
                        .iter()
                        .zip(&fine)
                        .zip(g.into_iter().zip(g_fine))
                        .map(|((c, f), (gc, gf))| merge_reused(c, f, gc, gf))
                        .unzip();
                } else {
                    let tf: Vec<Vec<f32>> = fine.iter().map(|p| p.t.clone()).collect();
                    own_fine = Some(field_backward(
                        fields.fine,
                        rays,
                        &tf,
                        encodings(&fine),
                        &g_fine,
                        &mut d_origin,
                        &mut d_direction,
                        wanted,
                    ));
                }
            }
            // A proposal field's gradient stops at its parameters; refinement needs none.
            let coarse_wanted = match (fields.proposal, wanted) {
                (false, w) => Some(w),
                (true, Wanted::Points) => None,
                (true, _) => Some(Wanted::Params),
            };
            let c = match coarse_wanted {
                Some(w) => field_backward(
                    fields.coarse,
                    rays,
                    &ts,
                    enc,
                    &g,
                    &mut d_origin,
                    &mut d_direction,
                    w,
                ),
                None => FieldGrad {
                    ts,
                    points: Vec::new(),
                    grad: BatchGrad::default(),
                },
            };
            ChunkGrad {
                coarse: c,
                fine: own_fine,
                d_origin,
                d_direction,
            }
        })
        .collect()
}

/// The gradients of a loss whose gradients with respect to the rays' passes are `grads`.
pub fn render_backward(
    fields: Fields<'_>,
    rays: &[Ray],
    renders: &[RayRender],
    grads: &[RayGrad],
) -> RenderGrad {
    render_backward_as(fields, rays, renders, grads, Wanted::Deferred)
}

/// [`render_backward`] with the fields' backward passes forming what `wanted` says:
/// [`Wanted::Deferred`] (a hash grid's point gradients with its table gradient) or
/// [`Wanted::All`], which give the same gradients bit for bit.
fn render_backward_as(
    fields: Fields<'_>,
    rays: &[Ray],
    renders: &[RayRender],
    grads: &[RayGrad],
    wanted: Wanted,
) -> RenderGrad {
    let chunks = chunk_grads(fields, rays, renders, grads, wanted);
    let sum = |field: &Field, batches: &[(&[Vec3], &BatchGrad)], proposal: bool| match wanted {
        Wanted::Deferred if !proposal => field.accumulate_with_points(batches),
        _ => (field.accumulate(batches), None),
    };
    let coarse: Vec<(&[Vec3], &BatchGrad)> = chunks
        .iter()
        .map(|c| (c.coarse.points.as_slice(), &c.coarse.grad))
        .collect();
    let (tensors, coarse_points) = sum(fields.coarse, &coarse, fields.proposal);
    let mut out = RenderGrad {
        coarse: tensors,
        ..RenderGrad::default()
    };
    let fine: Vec<(&[Vec3], &BatchGrad)> = chunks
        .iter()
        .filter_map(|c| c.fine.as_ref().map(|f| (f.points.as_slice(), &f.grad)))
        .collect();
    let mut fine_points = None;
    if !fine.is_empty() {
        (out.fine, fine_points) = sum(fields.fine, &fine, false);
    }
    let mut coarse_points = coarse_points.map(Vec::into_iter);
    let mut fine_points = fine_points.map(Vec::into_iter);
    for c in chunks {
        let ChunkGrad {
            coarse,
            fine,
            mut d_origin,
            mut d_direction,
        } = c;
        // The fine field's points, then the coarse's: the order in which `chunk_grads` adds
        // them when it forms them.
        if let (Some(f), Some(d)) = (&fine, fine_points.as_mut().and_then(Iterator::next)) {
            add_point_grads(&f.ts, &d, &mut d_origin, &mut d_direction);
        }
        if let Some(d) = coarse_points.as_mut().and_then(Iterator::next) {
            add_point_grads(&coarse.ts, &d, &mut d_origin, &mut d_direction);
        }
        out.d_origin.extend(d_origin);
        out.d_direction.extend(d_direction);
    }
    out
}

/// As [`render_backward`], for the rays' gradients alone (`(d_origin, d_direction)`, equal to
/// its): the fields' parameter gradients are neither formed nor summed, as refining a pose
/// against a frozen field needs none.
pub fn render_ray_backward(
    fields: Fields<'_>,
    rays: &[Ray],
    renders: &[RayRender],
    grads: &[RayGrad],
) -> (Vec<Vec3>, Vec<Vec3>) {
    let (mut d_origin, mut d_direction) = (Vec::new(), Vec::new());
    for c in chunk_grads(fields, rays, renders, grads, Wanted::Points) {
        d_origin.extend(c.d_origin);
        d_direction.extend(c.d_direction);
    }
    (d_origin, d_direction)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::test_values;

    fn field(seed: u32) -> Field {
        let cfg = crate::nn::field::small_hash_config();
        let mut v = test_values(seed, 1 << 16).into_iter().cycle();
        let mut f = Field::new(cfg, &mut || v.next().unwrap_or(0.0) * 0.5 + 0.5);
        if let Some(g) = &mut f.grid {
            g.table
                .iter_mut()
                .zip(test_values(seed + 1, 1 << 15))
                .for_each(|(t, x)| *t = x);
        }
        f
    }

    /// 8 jittered coarse samples and 8 fine ones in [0, 1].
    const FINE: Sampling = Sampling {
        coarse: 8,
        fine: 8,
        near: 0.0,
        far: 1.0,
        perturb: true,
    };

    fn rays(n: usize) -> Vec<Ray> {
        let v = test_values(5, 6 * n);
        v.chunks_exact(6)
            .map(|c| Ray {
                origin: Vec3::new(c[0], c[1], -1.0) * 0.3,
                direction: Vec3::new(0.2 * c[3], 0.2 * c[4], 1.5),
            })
            .collect()
    }

    /// `L = sum_r w_c . rgb_fine + w_p . point_fine + 0.5 * (same on coarse)`.
    fn loss(fields: Fields<'_>, rays: &[Ray], s: Sampling, w: &[(Vec3, Vec3)]) -> f64 {
        render(fields, rays, s, 1)
            .iter()
            .zip(w)
            .map(|(r, (wc, wp))| {
                let f = r.last();
                let c = &r.coarse;
                f64::from(
                    wc.dot(f.out.rgb)
                        + wp.dot(f.point.unwrap_or(Vec3::ZERO))
                        + 0.5 * (wc.dot(c.out.rgb) + wp.dot(c.point.unwrap_or(Vec3::ZERO))),
                )
            })
            .sum()
    }

    /// Scaling a ray's direction lengthens its intervals (their length is folded into delta)
    /// and moves its samples: the gradient along the direction matches finite differences, and
    /// for some ray the intervals' share of it is large enough that leaving it out would fail.
    #[test]
    fn the_direction_length_gradient_matches_finite_differences() {
        // A smooth field (positional encoding, no hash cells), so that the finite differences
        // of moving samples see no kinks.
        let cfg = crate::nn::field::FieldConfig {
            kind: crate::nn::field::FieldKind::Mlp,
            hidden: 16,
            depth: 3,
            frequencies: 2,
            ..crate::nn::field::small_hash_config()
        };
        let mut v = test_values(4, 1 << 14).into_iter().cycle();
        let a = Field::new(cfg, &mut || v.next().unwrap_or(0.0) * 0.5 + 0.5);
        let fields = Fields::new(&a, None);
        let s = Sampling {
            coarse: 32,
            fine: 0,
            near: 0.0,
            far: 1.0,
            perturb: false,
        };
        let rs = rays(6);
        let wc = Vec3::new(0.7, -0.4, 0.9);
        let rgb_loss = |r: &[Ray]| -> f64 {
            render(fields, r, s, 1)
                .iter()
                .map(|x| f64::from(wc.dot(x.coarse.out.rgb)))
                .sum()
        };
        let renders = render(fields, &rs, s, 1);
        let g = PassGrad {
            out: RayOutputGrad {
                rgb: wc,
                ..Default::default()
            },
            point: Vec3::ZERO,
        };
        let grads = vec![
            RayGrad {
                coarse: g,
                ..RayGrad::default()
            };
            rs.len()
        ];
        let an = render_backward(fields, &rs, &renders, &grads);
        // Small steps: the ReLU layers' kinks bend the finite differences of larger ones.
        let eps = 3e-4f32;
        let mut decisive = 0.0f64;
        for k in 0..rs.len() {
            let scaled = |f: f32| {
                let mut r = rs.clone();
                r[k].direction *= f;
                rgb_loss(&r)
            };
            let fd = (scaled(1.0 + eps) - scaled(1.0 - eps)) / (2.0 * f64::from(eps));
            let analytic = f64::from(rs[k].direction.dot(an.d_direction[k]));
            // The intervals' share: sum_i sigma_i dL/dsigma_i.
            let p = &renders[k].coarse;
            let (d_sigma, _) = composite_backward(&p.out, &p.rgb, &p.t, &p.delta, g.out, None);
            let share: f64 = p
                .sigma
                .iter()
                .zip(&d_sigma)
                .map(|(a, b)| f64::from(a * b))
                .sum();
            let tol = 3e-2 * (fd.abs() + 1e-2);
            assert!(
                (fd - analytic).abs() < tol,
                "ray {k}: analytic {analytic} vs finite difference {fd} (share {share})"
            );
            decisive = decisive.max(share.abs() / tol);
        }
        assert!(
            decisive > 5.0,
            "the intervals' share is at most {decisive:.1} tolerances: too small to test"
        );
    }

    #[test]
    fn ray_gradients_match_finite_differences() {
        let (a, b) = (field(1), field(3));
        let fields = Fields::new(&a, Some(&b));
        let s = Sampling {
            coarse: 16,
            fine: 0,
            near: 0.0,
            far: 1.0,
            perturb: false,
        };
        let rs = rays(5);
        let w: Vec<(Vec3, Vec3)> = test_values(8, 6 * rs.len())
            .chunks_exact(6)
            .map(|c| {
                (
                    Vec3::new(c[0], c[1], c[2]),
                    0.1 * Vec3::new(c[3], c[4], c[5]),
                )
            })
            .collect();
        let renders = render(fields, &rs, s, 1);
        let grads: Vec<RayGrad> = w
            .iter()
            .map(|(wc, wp)| {
                let g = PassGrad {
                    out: RayOutputGrad {
                        rgb: *wc,
                        ..Default::default()
                    },
                    point: *wp,
                };
                RayGrad {
                    coarse: PassGrad {
                        out: RayOutputGrad {
                            rgb: 0.5 * *wc,
                            ..Default::default()
                        },
                        point: 0.5 * *wp,
                    },
                    fine: g,
                    ..RayGrad::default()
                }
            })
            .collect();
        // Coarse only: the fine weights of L fall on the coarse pass (`last`).
        let grads: Vec<RayGrad> = grads
            .iter()
            .map(|g| RayGrad {
                coarse: PassGrad {
                    out: RayOutputGrad {
                        rgb: g.coarse.out.rgb + g.fine.out.rgb,
                        ..Default::default()
                    },
                    point: g.coarse.point + g.fine.point,
                },
                ..RayGrad::default()
            })
            .collect();
        let an = render_backward(fields, &rs, &renders, &grads);
        let eps = 1e-3;
        for (k, _) in rs.iter().enumerate() {
            for c in 0..6 {
                let bump = |sign: f32| {
                    let mut r = rs.clone();
                    if c < 3 {
                        r[k].origin[c] += sign * eps;
                    } else {
                        r[k].direction[c - 3] += sign * eps;
                    }
                    loss(fields, &r, s, &w)
                };
                let fd = (bump(1.0) - bump(-1.0)) / (2.0 * f64::from(eps));
                let a = f64::from(if c < 3 {
                    an.d_origin[k][c]
                } else {
                    an.d_direction[k][c - 3]
                });
                assert!(
                    (fd - a).abs() < 5e-2 * (1.0 + fd.abs()),
                    "ray {k} component {c}: analytic {a} vs finite difference {fd}"
                );
            }
        }
    }

    /// A shared field's fine pass evaluates only its new samples and reuses the coarse ones:
    /// renders and gradients match those of two separate copies of the field, which evaluate
    /// every sample (the field's gradient being their sum).
    #[test]
    fn a_shared_field_reuses_the_coarse_samples_exactly() {
        let (a, b) = (field(1), field(1));
        let s = FINE;
        let rs = rays(70);
        let grads: Vec<RayGrad> = test_values(9, 12 * rs.len())
            .chunks_exact(12)
            .map(|c| RayGrad {
                coarse: PassGrad {
                    out: RayOutputGrad {
                        rgb: Vec3::new(c[0], c[1], c[2]),
                        ..Default::default()
                    },
                    point: 0.1 * Vec3::new(c[3], c[4], c[5]),
                },
                fine: PassGrad {
                    out: RayOutputGrad {
                        rgb: Vec3::new(c[6], c[7], c[8]),
                        ..Default::default()
                    },
                    point: 0.1 * Vec3::new(c[9], c[10], c[11]),
                },
                ..RayGrad::default()
            })
            .collect();
        let shared = Fields::new(&a, None);
        let copies = Fields::new(&a, Some(&b));
        let (r1, r2) = (render(shared, &rs, s, 3), render(copies, &rs, s, 3));
        let close = |x: f32, y: f32| (x - y).abs() <= 1e-5 * (1.0 + y.abs());
        for (k, (x, y)) in r1.iter().zip(&r2).enumerate() {
            let (fx, fy) = (x.last(), y.last());
            assert_eq!(fx.t, fy.t, "ray {k}: fine samples");
            assert_eq!(fx.reused.iter().filter(|r| **r).count(), s.coarse);
            assert!(fy.reused.is_empty());
            for (p, q) in fx.sigma.iter().zip(&fy.sigma) {
                assert!(close(*p, *q), "ray {k}: density {p} vs {q}");
            }
            assert!(
                (fx.out.rgb - fy.out.rgb).abs().max_element() < 1e-5,
                "ray {k}"
            );
        }
        let (g1, g2) = (
            render_backward(shared, &rs, &r1, &grads),
            render_backward(copies, &rs, &r2, &grads),
        );
        assert!(g1.fine.is_empty());
        for (t, (x, (y, z))) in g1
            .coarse
            .iter()
            .zip(g2.coarse.iter().zip(&g2.fine))
            .enumerate()
        {
            let scale = y.iter().chain(z).fold(0.0f32, |m, v| m.max(v.abs()));
            for (i, v) in x.iter().enumerate() {
                let want = y[i] + z[i];
                assert!(
                    (v - want).abs() <= 1e-4 * scale,
                    "tensor {t} entry {i}: shared {v} vs copies {want}"
                );
            }
        }
        for (k, (x, y)) in g1.d_direction.iter().zip(&g2.d_direction).enumerate() {
            assert!(
                (*x - *y).length() <= 1e-4 * (1.0 + y.length()),
                "ray {k}: {x} vs {y}"
            );
        }
        for (k, (x, y)) in g1.d_origin.iter().zip(&g2.d_origin).enumerate() {
            assert!(
                (*x - *y).length() <= 1e-4 * (1.0 + y.length()),
                "ray {k}: {x} vs {y}"
            );
        }
    }

    /// The analytic gradients `an` of `field`'s parameters against central differences of
    /// `loss` (tolerance 2 % + 1e-4): in the table, the hidden layer's weight and the head's
    /// weight, each one's two entries of the largest gradient.
    fn check_param_grads(an: &[Vec<f32>], field: &Field, loss: impl Fn(&Field) -> f64, what: &str) {
        let mut checked = 0;
        for tensor in [0, 1, an.len() - 2] {
            let an = &an[tensor];
            let mut order: Vec<usize> = (0..an.len()).collect();
            order.sort_by(|a, b| an[*b].abs().total_cmp(&an[*a].abs()));
            for &i in &order[..2] {
                let h = 1e-3f32;
                let bump = |sign: f32| {
                    let mut q = field.clone();
                    q.params_mut()[tensor][i] += sign * h;
                    loss(&q)
                };
                let fd = (bump(1.0) - bump(-1.0)) / (2.0 * f64::from(h));
                let a = f64::from(an[i]);
                assert!(
                    (fd - a).abs() < 0.02 * a.abs().max(fd.abs()) + 1e-4,
                    "{what}, tensor {tensor} entry {i}: analytic {a} vs finite difference {fd}"
                );
                checked += usize::from(a.abs() > 1e-3);
            }
        }
        assert!(
            checked >= 4,
            "{what}: too few parameters with a gradient to check"
        );
    }

    /// With a proposal field, the fine pass renders only the samples drawn from the proposal's
    /// weights, through the main field; the interlevel loss's gradient reaches the proposal
    /// field's parameters, matching central differences of that loss at the main pass's
    /// (fixed) samples and weights (tolerance 2 % + 1e-4), and neither the rays nor the main
    /// field.
    #[test]
    fn a_proposal_field_takes_the_interlevel_gradient_alone() {
        use super::super::proposal::interlevel;
        let (p, m) = (field(1), field(3));
        let fields = Fields::with_proposal(&p, &m);
        let s = FINE;
        let rs = rays(70);
        let renders = render(fields, &rs, s, 3);
        for r in &renders {
            assert_eq!((r.coarse.t.len(), r.last().t.len()), (s.coarse, s.fine));
        }
        let coarse_only = Sampling { fine: 0, ..s };
        let loss_of = |f: &Field| -> (f64, Vec<RayGrad>) {
            let mut sum = 0.0;
            let grads = render(Fields::new(f, None), &rs, coarse_only, 3)
                .iter()
                .zip(&renders)
                .map(|(c, r)| {
                    let (c, f) = (&c.coarse, r.last());
                    let (l, d) = interlevel(&c.t, &c.out.weights, &f.t, &f.out.weights);
                    sum += f64::from(l);
                    RayGrad {
                        proposal: d,
                        ..RayGrad::default()
                    }
                })
                .collect();
            (sum, grads)
        };
        let (loss, grads) = loss_of(&p);
        assert!(loss > 0.0, "the proposal bounds every ray: nothing to test");
        let g = render_backward(fields, &rs, &renders, &grads);
        assert!(
            g.d_origin
                .iter()
                .chain(&g.d_direction)
                .all(|v| *v == Vec3::ZERO)
        );
        assert!(g.fine.iter().flatten().all(|v| *v == 0.0));
        check_param_grads(&g.coarse, &p, |q| loss_of(q).0, "proposal field");
    }

    /// The gradient with respect to the last pass's weights (the distortion loss's) reaches
    /// the field that renders that pass: with one field and coarse samples alone, and with a
    /// proposal field in front of the main one (whose samples the main field's parameters do
    /// not move). Against central differences of the loss (tolerance 2 % + 1e-4).
    #[test]
    fn the_weights_gradient_reaches_the_last_pass_field() {
        use super::super::distortion::distortion;
        let (p, m) = (field(1), field(3));
        let rs = rays(70);
        fn with<'a>(p: &'a Field, f: &'a Field, proposal: bool) -> (Fields<'a>, Sampling) {
            if proposal {
                (Fields::with_proposal(p, f), FINE)
            } else {
                (Fields::new(f, None), Sampling { fine: 0, ..FINE })
            }
        }
        for proposal in [false, true] {
            let loss_of = |f: &Field| -> (f64, Vec<RayRender>, Vec<RayGrad>) {
                let (fields, s) = with(&p, f, proposal);
                let renders = render(fields, &rs, s, 3);
                let mut sum = 0.0;
                let grads = renders
                    .iter()
                    .map(|r| {
                        let (l, d) = distortion(&r.last().t, &r.last().out.weights);
                        sum += f64::from(l);
                        RayGrad {
                            weights: d,
                            ..RayGrad::default()
                        }
                    })
                    .collect();
                (sum, renders, grads)
            };
            let (loss, renders, grads) = loss_of(&m);
            assert!(loss > 0.0, "no weight on any ray: nothing to test");
            let (fields, _) = with(&p, &m, proposal);
            let g = render_backward(fields, &rs, &renders, &grads);
            let main = if proposal { &g.fine } else { &g.coarse };
            check_param_grads(main, &m, |q| loss_of(q).0, &format!("proposal {proposal}"));
        }
    }

    #[test]
    fn fine_pass_gradients_and_thread_determinism() {
        let (a, b) = (field(1), field(3));
        let fields = Fields::new(&a, Some(&b));
        let s = FINE;
        let rs = rays(150);
        let renders = render(fields, &rs, s, 1);
        assert_eq!(renders[0].last().t.len(), 16);
        let grads: Vec<RayGrad> = (0..rs.len())
            .map(|_| RayGrad {
                coarse: PassGrad {
                    out: RayOutputGrad {
                        rgb: Vec3::ONE,
                        ..Default::default()
                    },
                    point: Vec3::ZERO,
                },
                fine: PassGrad {
                    out: RayOutputGrad {
                        rgb: Vec3::new(1.0, -1.0, 0.5),
                        ..Default::default()
                    },
                    point: Vec3::new(0.0, 0.0, 1.0),
                },
                ..RayGrad::default()
            })
            .collect();
        let g2 = render_backward(fields, &rs, &renders, &grads);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let (r1, g1) = pool.install(|| {
            let r = render(fields, &rs, s, 1);
            let g = render_backward(fields, &rs, &r, &grads);
            (r, g)
        });
        assert_eq!(r1, renders, "renders differ between 1 thread and the pool");
        assert_eq!(g1, g2, "gradients differ between 1 thread and the pool");
        // Kept encodings give the gradients that recomputed ones give, bit for bit, for
        // separate fields and for a shared one.
        for f in [fields, Fields::new(&a, None)] {
            let kept = render_for_backward(f, &rs, s, 1);
            assert!(kept.iter().all(|r| !r.coarse.enc.is_empty()));
            assert_eq!(
                render_backward(f, &rs, &kept, &grads),
                render_backward(f, &rs, &render(f, &rs, s, 1), &grads),
                "shared {}",
                f.shared
            );
        }
        assert!(!g2.fine.is_empty() && g2.fine[0].iter().any(|v| *v != 0.0));
        // The rays' gradients alone are those of the full backward pass, bit for bit, for a
        // shared field as for two.
        for shared in [false, true] {
            let f = Fields::new(&a, (!shared).then_some(&b));
            let r = render(f, &rs, s, 1);
            let full = render_backward(f, &rs, &r, &grads);
            let (d_o, d_d) = render_ray_backward(f, &rs, &r, &grads);
            assert_eq!(d_o, full.d_origin, "shared {shared}");
            assert_eq!(d_d, full.d_direction, "shared {shared}");
            // The hash grid's point gradients formed with its table gradient (one lookup of
            // the corners) equal those that each chunk's backward pass forms, bit for bit.
            let each = render_backward_as(f, &rs, &r, &grads, Wanted::All);
            assert_eq!(full, each, "shared {shared}");
        }
    }
}
