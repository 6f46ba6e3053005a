//! Stage `sift_triplets`: OpenCV SIFT per image, every unordered pair matched
//! **once** (kNN ratio test, optional mutual check, fundamental-matrix or
//! homography RANSAC), and triplets: the anchor's keypoints matched into both
//! other images (paper §3.1, DESIGN.md §5).
//!
//! - Reads: [`Images`], the `[sift_triplets]` config.
//! - Writes: [`Features`], [`PairMatches`], [`Triplets`].
//! - Topics: `/sift_triplets/camNN/features` (sanerf.SiftFeatures), `/sift_triplets/pairs`
//!   (sanerf.PairMatches), `/sift_triplets/triplets` (sanerf.TripletMatches).
//! - Invariants: detection runs at the training resolution; output order is
//!   deterministic (images, then pairs (i, j) with i < j, then triplets by anchor, i, j)
//!   whatever the thread count; all views take part, and training drops the test
//!   views' triplets so that test pixels never enter the loss.

use std::collections::BTreeMap;
use std::path::Path;

use bevy_ecs::prelude::{
    Commands, IntoScheduleConfigs, IntoSystem, Res, ResMut, Resource, not, resource_exists,
};
use bevy_ecs::schedule::Schedule;
use opencv::core::{KeyPoint, Mat, Point2f, Vector};
use opencv::prelude::*;
use prost::Message as _;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::ingest::{Images, Intrinsics, TrainImage};
use super::{PipelineError, Stage, record_outcome, stage_enabled};
use crate::channels::proto;
use crate::channels::{McapLog, StageRecord, StageWriter, camera_topic};
use crate::config::{Bound, check};
use crate::geom::Pinhole;

/// Length of a SIFT descriptor.
pub const DESCRIPTOR_LEN: usize = 128;
/// The pairs topic.
pub const PAIRS_TOPIC: &str = "/sift_triplets/pairs";
/// The triplets topic.
pub const TRIPLETS_TOPIC: &str = "/sift_triplets/triplets";

/// Geometric verification of a pair's matches.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Verification {
    /// Fundamental-matrix RANSAC (the `clean` default).
    #[default]
    Fundamental,
    /// Homography RANSAC at 0.4 % of the image size (the paper's code, `fidelity`).
    Homography,
    /// Keep every ratio-test match.
    None,
}

impl Verification {
    fn name(self) -> &'static str {
        match self {
            Self::Fundamental => "fundamental",
            Self::Homography => "homography",
            Self::None => "none",
        }
    }
}

/// Config of `[sift_triplets]`. Defaults are OpenCV's `SIFT_create` and the paper code's matching.
#[derive(Resource, Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SiftTripletsConfig {
    /// Keypoints kept per image, best first; 0 keeps all (OpenCV's default).
    pub max_features: i32,
    /// Layers per octave (OpenCV: 3).
    pub octave_layers: i32,
    /// Contrast threshold (OpenCV: 0.04).
    pub contrast_threshold: f64,
    /// Edge threshold (OpenCV: 10).
    pub edge_threshold: f64,
    /// Gaussian sigma of the first octave (OpenCV: 1.6).
    pub sigma: f64,
    /// Lowe ratio: best / second-best distance below this (paper code: 0.75; 0.65 for LLFF).
    pub ratio: f64,
    /// Keep only matches that are also each other's best match in the other direction.
    pub mutual: bool,
    /// Drop matches whose distance exceeds this factor times `max(the pair's smallest match
    /// distance, 10)`; 0 disables it (the paper's code: 5).
    pub max_distance_factor: f64,
    /// Geometric verification.
    pub verification: Verification,
    /// RANSAC threshold for the fundamental matrix, pixels.
    pub ransac_px: f64,
    /// RANSAC confidence.
    pub ransac_confidence: f64,
    /// A pair is verified only with more than this many ratio-test matches (paper code: 10).
    pub min_pair_matches: usize,
}

impl Default for SiftTripletsConfig {
    fn default() -> Self {
        Self {
            max_features: 0,
            octave_layers: 3,
            contrast_threshold: 0.04,
            edge_threshold: 10.0,
            sigma: 1.6,
            ratio: 0.75,
            mutual: false,
            max_distance_factor: 0.0,
            verification: Verification::Fundamental,
            ransac_px: 1.0,
            ransac_confidence: 0.999,
            min_pair_matches: 10,
        }
    }
}

impl SiftTripletsConfig {
    /// Checks ranges.
    ///
    /// # Errors
    /// `(key, problem)` for the first invalid value.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let bad = |k: &str, why: String| Err((format!("sift_triplets.{k}"), why));
        if self.max_features < 0 {
            return bad(
                "max_features",
                format!("must be >= 0, got {}", self.max_features),
            );
        }
        if !(1..=10).contains(&self.octave_layers) {
            return bad(
                "octave_layers",
                format!("must be in 1..=10, got {}", self.octave_layers),
            );
        }
        for (k, v, bound) in [
            ("ratio", self.ratio, Bound::Fraction),
            (
                "max_distance_factor",
                self.max_distance_factor,
                Bound::NonNegative,
            ),
            ("ransac_px", self.ransac_px, Bound::Positive),
            ("ransac_confidence", self.ransac_confidence, Bound::Open),
            (
                "contrast_threshold",
                self.contrast_threshold,
                Bound::Positive,
            ),
            ("edge_threshold", self.edge_threshold, Bound::Positive),
            ("sigma", self.sigma, Bound::Positive),
        ] {
            check(&format!("sift_triplets.{k}"), v, bound)?;
        }
        Ok(())
    }
}

/// Errors of the stage.
#[derive(Debug, thiserror::Error)]
pub enum SiftError {
    /// OpenCV failed.
    #[error("OpenCV, {what}: {source}")]
    OpenCv {
        /// What was being done.
        what: String,
        /// OpenCV's error.
        source: opencv::Error,
    },
}

fn cv(what: impl Fn() -> String) -> impl FnOnce(opencv::Error) -> SiftError {
    move |source| SiftError::OpenCv {
        what: what(),
        source,
    }
}

/// One SIFT keypoint (OpenCV `KeyPoint`), pixels at the training resolution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    /// Position x, pixels.
    pub x: f32,
    /// Position y, pixels.
    pub y: f32,
    /// Diameter, pixels.
    pub size: f32,
    /// Orientation, degrees.
    pub angle_deg: f32,
    /// Detector response.
    pub response: f32,
    /// Packed octave, as OpenCV stores it.
    pub octave: i32,
}

/// The features of one image.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ImageFeatures {
    /// Keypoints.
    pub keypoints: Vec<Keypoint>,
    /// `keypoints.len() * 128` descriptor values, row-major.
    pub descriptors: Vec<f32>,
}

/// Per-image features, in camera order.
#[derive(Resource, Debug, Clone, PartialEq, Default)]
pub struct Features(pub Vec<ImageFeatures>);

/// The matches of one unordered pair.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct PairMatch {
    /// First image (i < j).
    pub i: u32,
    /// Second image.
    pub j: u32,
    /// `(keypoint in i, keypoint in j)` of each ratio-test match.
    pub matches: Vec<[u32; 2]>,
    /// Whether each match survived verification.
    pub inlier: Vec<bool>,
}

impl PairMatch {
    /// Number of verified matches.
    pub fn inliers(&self) -> usize {
        self.inlier.iter().filter(|&&b| b).count()
    }
}

/// Every pair (i < j), in order (0,1), (0,2), ..., (n-2, n-1).
#[derive(Resource, Debug, Clone, PartialEq, Eq, Default)]
pub struct PairMatches {
    /// The verification used.
    pub verification: String,
    /// The pairs.
    pub pairs: Vec<PairMatch>,
}

impl PairMatches {
    /// The pair of images `a` and `b`, in either order.
    pub fn get(&self, a: usize, b: usize) -> Option<&PairMatch> {
        let (i, j) = (a.min(b) as u32, a.max(b) as u32);
        self.pairs.iter().find(|p| p.i == i && p.j == j)
    }
}

/// One triplet: the anchor's keypoints verified-matched into both `i` and `j`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Triplet {
    /// The anchor image.
    pub anchor: u32,
    /// First other image (i < j).
    pub i: u32,
    /// Second other image.
    pub j: u32,
    /// `(keypoint in anchor, in i, in j)`.
    pub correspondences: Vec<[u32; 3]>,
}

/// Every triplet with at least one correspondence, by (anchor, i, j).
#[derive(Resource, Debug, Clone, PartialEq, Eq, Default)]
pub struct Triplets(pub Vec<Triplet>);

/// Everything the stage produces.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SiftOutput {
    /// Features.
    pub features: Features,
    /// Pair matches.
    pub pairs: PairMatches,
    /// Triplets.
    pub triplets: Triplets,
}

/// Grey levels of an RGB8 image with OpenCV's weights (0.299, 0.587, 0.114).
fn grey(img: &TrainImage) -> Vec<u8> {
    img.rgb
        .chunks_exact(3)
        .map(|p| {
            let v = 0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2]);
            v.round().clamp(0.0, 255.0) as u8
        })
        .collect()
}

/// SIFT keypoints and descriptors of one image.
///
/// # Errors
/// When OpenCV fails.
pub fn detect(img: &TrainImage, cfg: &SiftTripletsConfig) -> Result<ImageFeatures, SiftError> {
    let what = || format!("SIFT on a {}x{} image", img.width, img.height);
    let pixels = grey(img);
    let mat = Mat::new_rows_cols_with_data(img.height as i32, img.width as i32, &pixels)
        .map_err(cv(what))?;
    let mut sift = opencv::features2d::SIFT::create(
        cfg.max_features,
        cfg.octave_layers,
        cfg.contrast_threshold,
        cfg.edge_threshold,
        cfg.sigma,
    )
    .map_err(cv(what))?;
    let mut kps: Vector<KeyPoint> = Vector::new();
    let mut desc = Mat::default();
    sift.detect_and_compute(&mat, &opencv::core::no_array(), &mut kps, &mut desc, false)
        .map_err(cv(what))?;
    let keypoints: Vec<Keypoint> = kps
        .iter()
        .map(|k| Keypoint {
            x: k.pt().x,
            y: k.pt().y,
            size: k.size(),
            angle_deg: k.angle(),
            response: k.response(),
            octave: k.octave(),
        })
        .collect();
    let descriptors = if keypoints.is_empty() {
        Vec::new()
    } else {
        desc.data_typed::<f32>().map_err(cv(what))?.to_vec()
    };
    Ok(ImageFeatures {
        keypoints,
        descriptors,
    })
}

/// Rows of query descriptors per GEMM block (bounds the distance block's memory).
const KNN_BLOCK_ROWS: usize = 256;

/// The two nearest train descriptors of each query (L2), and each train's nearest query.
#[derive(Debug, Clone, PartialEq)]
struct Knn2 {
    /// Per query: index of the nearest train descriptor, its distance, the second distance
    /// (infinite when `train` has one descriptor).
    best: Vec<(u32, f32, f32)>,
    /// Per train descriptor: index of its nearest query.
    reverse: Vec<u32>,
}

/// Brute-force L2 2-NN by GEMM: `|q - t|^2 = |q|^2 + |t|^2 - 2 q.t`, exact up to rounding,
/// ties to the lower index. As `BFMatcher(NORM_L2).knnMatch(k = 2)`, about 5x faster.
fn knn2(query: &ImageFeatures, train: &ImageFeatures) -> Knn2 {
    let (n, m, k) = (query.keypoints.len(), train.keypoints.len(), DESCRIPTOR_LEN);
    let norms = |d: &[f32]| -> Vec<f32> {
        d.chunks_exact(k)
            .map(|r| r.iter().map(|v| v * v).sum())
            .collect()
    };
    let (nq, nt) = (norms(&query.descriptors), norms(&train.descriptors));
    let mut best = Vec::with_capacity(n);
    let mut reverse = vec![(f32::INFINITY, 0u32); m];
    let mut dots = vec![0.0f32; KNN_BLOCK_ROWS.min(n.max(1)) * m];
    for start in (0..n).step_by(KNN_BLOCK_ROWS) {
        let rows = KNN_BLOCK_ROWS.min(n - start);
        let block = &mut dots[..rows * m];
        crate::nn::gemm::matmul_abt(
            &query.descriptors[start * k..(start + rows) * k],
            &train.descriptors,
            rows,
            m,
            k,
            block,
        );
        for (r, row) in block.chunks_exact(m).enumerate() {
            let q = start + r;
            let (mut d1, mut i1, mut d2) = (f32::INFINITY, 0u32, f32::INFINITY);
            for (c, &dot) in row.iter().enumerate() {
                let d = (nq[q] + nt[c] - 2.0 * dot).max(0.0);
                if d < d1 {
                    d2 = d1;
                    d1 = d;
                    i1 = c as u32;
                } else if d < d2 {
                    d2 = d;
                }
                if d < reverse[c].0 {
                    reverse[c] = (d, q as u32);
                }
            }
            best.push((i1, d1.sqrt(), d2.sqrt()));
        }
    }
    Knn2 {
        best,
        reverse: reverse.into_iter().map(|(_, q)| q).collect(),
    }
}

/// Ratio-test matches `[query index, train index]`.
fn ratio_matches(knn: &Knn2, ratio: f64) -> Vec<[u32; 2]> {
    knn.best
        .iter()
        .enumerate()
        .filter(|(_, (_, d1, d2))| d2.is_infinite() || f64::from(*d1) < ratio * f64::from(*d2))
        .map(|(q, (t, _, _))| [q as u32, *t])
        .collect()
}

/// Matches images `i` and `j` once: ratio test, optional mutual check, verification.
///
/// # Errors
/// When OpenCV fails.
pub fn match_pair(
    i: usize,
    j: usize,
    [a, b]: [&ImageFeatures; 2],
    lenses: Option<[&Pinhole; 2]>,
    image_size: (u32, u32),
    duplicate: bool,
    cfg: &SiftTripletsConfig,
) -> Result<PairMatch, SiftError> {
    let mut pair = PairMatch {
        i: i as u32,
        j: j as u32,
        ..PairMatch::default()
    };
    if a.keypoints.len() < 2 || b.keypoints.len() < 2 {
        return Ok(pair);
    }
    let knn = knn2(a, b);
    let mut matches = ratio_matches(&knn, cfg.ratio);
    if cfg.mutual {
        matches.retain(|[qa, tb]| knn.reverse.get(*tb as usize) == Some(qa));
    }
    if cfg.max_distance_factor > 0.0 {
        // The paper code's cap: factor * max(smallest distance, 10).
        let distance = |m: &[u32; 2]| knn.best[m[0] as usize].1;
        let smallest = matches.iter().map(distance).fold(f32::INFINITY, f32::min);
        let cap = cfg.max_distance_factor as f32 * smallest.max(10.0);
        matches.retain(|m| distance(m) <= cap);
    }
    let mut inlier = vec![false; matches.len()];
    // A duplicate pair has no epipolar geometry: keep its matches, verify none.
    if !duplicate && matches.len() > cfg.min_pair_matches {
        if cfg.verification == Verification::None {
            inlier.fill(true);
        } else {
            let point = |f: &ImageFeatures, k: u32, lens: Option<&Pinhole>| {
                let p = f.keypoints[k as usize];
                match lens.filter(|l| l.is_distorted()) {
                    Some(l) => {
                        let q = l.undistorted_pixel(f64::from(p.x), f64::from(p.y));
                        Point2f::new(q.x as f32, q.y as f32)
                    }
                    None => Point2f::new(p.x, p.y),
                }
            };
            let pa: Vector<Point2f> = matches
                .iter()
                .map(|m| point(a, m[0], lenses.map(|l| l[0])))
                .collect();
            let pb: Vector<Point2f> = matches
                .iter()
                .map(|m| point(b, m[1], lenses.map(|l| l[1])))
                .collect();
            let mut mask = Mat::default();
            let what = || format!("verifying pair ({i}, {j})");
            let model = if cfg.verification == Verification::Fundamental {
                opencv::calib3d::find_fundamental_mat(
                    &pa,
                    &pb,
                    opencv::calib3d::FM_RANSAC,
                    cfg.ransac_px,
                    cfg.ransac_confidence,
                    1000,
                    &mut mask,
                )
            } else {
                let threshold = 0.004 * f64::from(image_size.0.max(image_size.1));
                opencv::calib3d::find_homography(
                    &pa,
                    &pb,
                    &mut mask,
                    opencv::calib3d::RANSAC,
                    threshold,
                )
            }
            .map_err(cv(what))?;
            if !model.empty() && mask.total() == matches.len() {
                let flags = mask.data_typed::<u8>().map_err(cv(what))?;
                for (dst, &f) in inlier.iter_mut().zip(flags) {
                    *dst = f != 0;
                }
            }
        }
    }
    pair.matches = matches;
    pair.inlier = inlier;
    Ok(pair)
}

/// For each earlier image that image `k` repeats pixel for pixel, its index; else `None`.
pub fn duplicates(images: &Images) -> Vec<Option<usize>> {
    let mut seen: BTreeMap<(u32, u32, &[u8]), usize> = BTreeMap::new();
    images
        .0
        .iter()
        .enumerate()
        .map(|(k, img)| {
            let key = (img.width, img.height, img.rgb.as_slice());
            match seen.get(&key) {
                Some(&first) => Some(first),
                None => {
                    seen.insert(key, k);
                    None
                }
            }
        })
        .collect()
}

/// Triplets from verified pair matches: for each anchor and pair (i, j) of other images,
/// the anchor keypoints verified-matched into both.
pub fn triplets(features: &Features, pairs: &PairMatches) -> Triplets {
    let n = features.0.len();
    // to[a][b][kp of a] = verified match of that keypoint in b, or u32::MAX.
    let maps: Vec<Vec<Vec<u32>>> = (0..n)
        .into_par_iter()
        .map(|a| {
            (0..n)
                .map(|b| {
                    let mut map = vec![u32::MAX; features.0[a].keypoints.len()];
                    if let Some(p) = pairs.get(a, b).filter(|_| a != b) {
                        for (m, &ok) in p.matches.iter().zip(&p.inlier) {
                            let (ka, kb) = if p.i as usize == a {
                                (m[0], m[1])
                            } else {
                                (m[1], m[0])
                            };
                            if ok && let Some(slot) = map.get_mut(ka as usize) {
                                *slot = kb;
                            }
                        }
                    }
                    map
                })
                .collect()
        })
        .collect();
    let per_anchor: Vec<Vec<Triplet>> = (0..n)
        .into_par_iter()
        .map(|a| {
            let mut out = Vec::new();
            for i in (0..n).filter(|&i| i != a) {
                for j in (i + 1..n).filter(|&j| j != a) {
                    let correspondences: Vec<[u32; 3]> = maps[a][i]
                        .iter()
                        .zip(&maps[a][j])
                        .enumerate()
                        .filter(|(_, (ki, kj))| **ki != u32::MAX && **kj != u32::MAX)
                        .map(|(ka, (ki, kj))| [ka as u32, *ki, *kj])
                        .collect();
                    if !correspondences.is_empty() {
                        out.push(Triplet {
                            anchor: a as u32,
                            i: i as u32,
                            j: j as u32,
                            correspondences,
                        });
                    }
                }
            }
            out
        })
        .collect();
    Triplets(per_anchor.into_iter().flatten().collect())
}

/// The whole stage on `images`. `progress` is called once per image and once per pair. With
/// `cameras`, each pair is verified on its keypoints with the lens distortion undone (the
/// keypoints themselves stay where SIFT found them).
///
/// # Errors
/// When OpenCV fails.
pub fn sift_triplets(
    images: &Images,
    cameras: Option<&Intrinsics>,
    cfg: &SiftTripletsConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<SiftOutput, SiftError> {
    // Parallelism is rayon's, over images and pairs; OpenCV's own threads would oversubscribe.
    opencv::core::set_num_threads(1).map_err(cv(|| "setting OpenCV's thread count".to_owned()))?;
    let features: Vec<ImageFeatures> = images
        .0
        .par_iter()
        .map(|img| {
            let f = detect(img, cfg);
            progress();
            f
        })
        .collect::<Result<_, _>>()?;
    let dup = duplicates(images);
    let n = features.len();
    let index: Vec<(usize, usize)> = (0..n)
        .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
        .collect();
    let pairs: Vec<PairMatch> = index
        .par_iter()
        .map(|&(i, j)| {
            let size = (images.0[i].width, images.0[i].height);
            let duplicate = dup[j] == Some(i) || (dup[j].is_some() && dup[j] == dup[i]);
            let lenses = cameras.map(|c| [&c.0[i], &c.0[j]]);
            let p = match_pair(
                i,
                j,
                [&features[i], &features[j]],
                lenses,
                size,
                duplicate,
                cfg,
            );
            progress();
            p
        })
        .collect::<Result<_, _>>()?;
    let features = Features(features);
    let pairs = PairMatches {
        verification: cfg.verification.name().to_owned(),
        pairs,
    };
    let triplets = triplets(&features, &pairs);
    Ok(SiftOutput {
        features,
        pairs,
        triplets,
    })
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Writes the stage's messages.
///
/// # Errors
/// When a write fails.
pub fn write_messages(out: &SiftOutput, w: &mut StageWriter) -> Result<(), PipelineError> {
    for (k, f) in out.features.0.iter().enumerate() {
        let kp = &f.keypoints;
        let msg = proto::SiftFeatures {
            step: 0,
            camera: k as u32,
            x: kp.iter().map(|p| p.x).collect(),
            y: kp.iter().map(|p| p.y).collect(),
            size: kp.iter().map(|p| p.size).collect(),
            angle: kp.iter().map(|p| p.angle_deg).collect(),
            response: kp.iter().map(|p| p.response).collect(),
            octave: kp.iter().map(|p| p.octave).collect(),
            descriptors: f32_bytes(&f.descriptors),
        };
        w.write(&camera_topic("sift_triplets", k, "features"), &msg)?;
    }
    let pairs = proto::PairMatches {
        step: 0,
        verification: out.pairs.verification.clone(),
        pairs: out
            .pairs
            .pairs
            .iter()
            .map(|p| proto::PairMatch {
                i: p.i,
                j: p.j,
                kp_i: p.matches.iter().map(|m| m[0]).collect(),
                kp_j: p.matches.iter().map(|m| m[1]).collect(),
                inlier: p.inlier.clone(),
            })
            .collect(),
    };
    w.write(PAIRS_TOPIC, &pairs)?;
    let triplets = proto::TripletMatches {
        step: 0,
        triplets: out
            .triplets
            .0
            .iter()
            .map(|t| proto::Triplet {
                anchor: t.anchor,
                i: t.i,
                j: t.j,
                kp_anchor: t.correspondences.iter().map(|c| c[0]).collect(),
                kp_i: t.correspondences.iter().map(|c| c[1]).collect(),
                kp_j: t.correspondences.iter().map(|c| c[2]).collect(),
            })
            .collect(),
    };
    w.write(TRIPLETS_TOPIC, &triplets)?;
    Ok(())
}

/// Rebuilds the stage's output from its complete stage file; `n` is the number of images.
///
/// # Errors
/// [`PipelineError::Restore`] when a message is missing or malformed.
pub fn restore(record: &StageRecord, path: &Path, n: usize) -> Result<SiftOutput, PipelineError> {
    let bad = |why: String| PipelineError::Restore {
        path: path.display().to_string(),
        stage: Stage::SiftTriplets,
        why,
    };
    let mut features = Vec::with_capacity(n);
    for k in 0..n {
        let topic = camera_topic("sift_triplets", k, "features");
        let m = record
            .on(&topic)
            .next()
            .ok_or_else(|| bad(format!("no {topic}")))?;
        let f = proto::SiftFeatures::decode(m.data.as_slice())
            .map_err(|e| bad(format!("{topic}: {e}")))?;
        let count = f.x.len();
        let lens = [
            f.y.len(),
            f.size.len(),
            f.angle.len(),
            f.response.len(),
            f.octave.len(),
        ];
        if lens.iter().any(|&l| l != count) || f.descriptors.len() != count * DESCRIPTOR_LEN * 4 {
            return Err(bad(format!("{topic}: inconsistent lengths")));
        }
        let keypoints = (0..count)
            .map(|i| Keypoint {
                x: f.x[i],
                y: f.y[i],
                size: f.size[i],
                angle_deg: f.angle[i],
                response: f.response[i],
                octave: f.octave[i],
            })
            .collect();
        let descriptors = f
            .descriptors
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        features.push(ImageFeatures {
            keypoints,
            descriptors,
        });
    }
    let m = record
        .on(PAIRS_TOPIC)
        .next()
        .ok_or_else(|| bad("no pairs".into()))?;
    let p =
        proto::PairMatches::decode(m.data.as_slice()).map_err(|e| bad(format!("pairs: {e}")))?;
    let pairs = p
        .pairs
        .into_iter()
        .map(|q| {
            if q.kp_i.len() != q.kp_j.len() || q.kp_i.len() != q.inlier.len() {
                return Err(bad(format!(
                    "pair ({}, {}): inconsistent lengths",
                    q.i, q.j
                )));
            }
            Ok(PairMatch {
                i: q.i,
                j: q.j,
                matches: q.kp_i.iter().zip(&q.kp_j).map(|(a, b)| [*a, *b]).collect(),
                inlier: q.inlier,
            })
        })
        .collect::<Result<_, _>>()?;
    let m = record
        .on(TRIPLETS_TOPIC)
        .next()
        .ok_or_else(|| bad("no triplets".into()))?;
    let t = proto::TripletMatches::decode(m.data.as_slice())
        .map_err(|e| bad(format!("triplets: {e}")))?;
    let triplets = t
        .triplets
        .into_iter()
        .map(|q| {
            if q.kp_anchor.len() != q.kp_i.len() || q.kp_i.len() != q.kp_j.len() {
                return Err(bad(format!(
                    "triplet ({}, {}, {}): inconsistent lengths",
                    q.anchor, q.i, q.j
                )));
            }
            let correspondences = (0..q.kp_i.len())
                .map(|k| [q.kp_anchor[k], q.kp_i[k], q.kp_j[k]])
                .collect();
            Ok(Triplet {
                anchor: q.anchor,
                i: q.i,
                j: q.j,
                correspondences,
            })
        })
        .collect::<Result<_, _>>()?;
    Ok(SiftOutput {
        features: Features(features),
        pairs: PairMatches {
            verification: p.verification,
            pairs,
        },
        triplets: Triplets(triplets),
    })
}

impl SiftOutput {
    /// Inserts the output resources.
    pub fn insert_into(self, world: &mut bevy_ecs::world::World) {
        world.insert_resource(self.features);
        world.insert_resource(self.pairs);
        world.insert_resource(self.triplets);
    }
}

fn sift_triplets_system(
    mut commands: Commands,
    cfg: Res<SiftTripletsConfig>,
    images: Res<Images>,
    cameras: Option<Res<Intrinsics>>,
    mut log: ResMut<McapLog>,
) -> Result<(), PipelineError> {
    // Opened first, so that the stage's time (/pipeline/stage_secs) covers its work.
    let mut w = log.begin(Stage::SiftTriplets)?;
    let n = images.0.len() as u64;
    let bar = crate::runner::progress_bar("sift_triplets", Some(n + n * n.saturating_sub(1) / 2));
    let out = sift_triplets(&images, cameras.as_deref(), &cfg, &|| bar.inc(1))
        .map_err(PipelineError::Sift)?;
    bar.finish_and_clear();
    let kps: Vec<usize> = out.features.0.iter().map(|f| f.keypoints.len()).collect();
    let verified: Vec<usize> = out.pairs.pairs.iter().map(PairMatch::inliers).collect();
    log::info!(
        "sift_triplets: {} keypoints per image (median), {} verified matches per pair (median), {} triplets",
        median(&kps),
        median(&verified),
        out.triplets.0.len()
    );
    for (k, n) in kps.iter().enumerate() {
        if *n == 0 {
            log::warn!("sift_triplets: image {k} has no SIFT features (textureless?)");
        }
    }
    write_messages(&out, &mut w)?;
    log.end(w, "", 0)?;
    commands.insert_resource(out.features);
    commands.insert_resource(out.pairs);
    commands.insert_resource(out.triplets);
    Ok(())
}

fn median(v: &[usize]) -> usize {
    let mut v = v.to_vec();
    v.sort_unstable();
    v.get(v.len() / 2).copied().unwrap_or(0)
}

/// Adds the stage's system to `schedule` (the `Preprocess` schedule).
pub fn add_to(schedule: &mut Schedule) {
    schedule.add_systems(
        sift_triplets_system
            .pipe(record_outcome(Stage::SiftTriplets))
            .in_set(Stage::SiftTriplets)
            .run_if(stage_enabled(Stage::SiftTriplets))
            .run_if(not(resource_exists::<Triplets>)),
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn features(seed: u32, n: usize) -> ImageFeatures {
        let mut state = seed;
        let mut next = || {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 24) as f32
        };
        let descriptors = (0..n * DESCRIPTOR_LEN).map(|_| next()).collect();
        let keypoints = vec![
            Keypoint {
                x: 0.0,
                y: 0.0,
                size: 1.0,
                angle_deg: 0.0,
                response: 0.0,
                octave: 0
            };
            n
        ];
        ImageFeatures {
            keypoints,
            descriptors,
        }
    }

    #[test]
    fn gemm_knn_matches_the_scalar_reference() {
        let (a, b) = (features(1, 300), features(2, 280));
        let knn = knn2(&a, &b);
        for (q, &(t, d1, d2)) in knn.best.iter().enumerate() {
            let mut d: Vec<(f32, usize)> = (0..280)
                .map(|c| {
                    let s: f32 = (0..DESCRIPTOR_LEN)
                        .map(|i| (a.descriptors[q * 128 + i] - b.descriptors[c * 128 + i]).powi(2))
                        .sum();
                    (s.sqrt(), c)
                })
                .collect();
            d.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
            assert_eq!(t as usize, d[0].1, "query {q}");
            // Tolerance: f32 rounding of |q|^2 + |t|^2 - 2 q.t at descriptor values up to 255.
            assert!(
                (d1 - d[0].0).abs() <= 1e-3 * d[0].0.max(1.0),
                "query {q}: {d1} vs {}",
                d[0].0
            );
            assert!(
                (d2 - d[1].0).abs() <= 1e-3 * d[1].0.max(1.0),
                "query {q}: {d2} vs {}",
                d[1].0
            );
        }
    }

    /// OpenCV's brute-force matcher, the reference for [`knn2`].
    fn opencv_best(query: &ImageFeatures, train: &ImageFeatures) -> Vec<i32> {
        let q = Mat::new_rows_cols_with_data(query.keypoints.len() as i32, 128, &query.descriptors)
            .unwrap();
        let t = Mat::new_rows_cols_with_data(train.keypoints.len() as i32, 128, &train.descriptors)
            .unwrap();
        let matcher = opencv::features2d::BFMatcher::new(opencv::core::NORM_L2, false).unwrap();
        let mut out: Vector<Vector<opencv::core::DMatch>> = Vector::new();
        matcher
            .knn_train_match(&q, &t, &mut out, 2, &opencv::core::no_array(), false)
            .unwrap();
        out.iter()
            .map(|p| p.get(0).map_or(-1, |m| m.train_idx))
            .collect()
    }

    #[test]
    fn distance_cap_keeps_only_close_matches() {
        let (a, b) = (features(5, 200), features(6, 200));
        let cfg = SiftTripletsConfig {
            ratio: 1.0,
            verification: Verification::None,
            min_pair_matches: 0,
            ..SiftTripletsConfig::default()
        };
        let all = match_pair(0, 1, [&a, &b], None, (64, 48), false, &cfg).unwrap();
        let capped = SiftTripletsConfig {
            max_distance_factor: 1.05,
            ..cfg
        };
        let kept = match_pair(0, 1, [&a, &b], None, (64, 48), false, &capped).unwrap();
        let knn = knn2(&a, &b);
        let smallest = knn.best.iter().map(|b| b.1).fold(f32::INFINITY, f32::min);
        assert!(
            !kept.matches.is_empty() && kept.matches.len() < all.matches.len(),
            "{} of {}",
            kept.matches.len(),
            all.matches.len()
        );
        for m in &kept.matches {
            assert!(knn.best[m[0] as usize].1 <= 1.05 * smallest.max(10.0));
        }
        assert!(
            kept.inlier.iter().all(|&ok| ok),
            "verification none keeps every match"
        );
    }

    #[test]
    fn gemm_knn_agrees_with_opencv_bfmatcher() {
        let (a, b) = (features(3, 500), features(4, 450));
        let ours: Vec<i32> = knn2(&a, &b).best.iter().map(|b| b.0 as i32).collect();
        assert_eq!(ours, opencv_best(&a, &b));
    }
}
