//! sanerf-replay: one Rerun recording of a whole sanerf run.
//!
//! The only crate of the workspace that depends on `rerun`. It adds to Rerun's
//! native MCAP mapping (`log_file_from_path`) what MCAP cannot carry natively:
//!
//! | topic / schema | Rerun entity | archetype |
//! |---|---|---|
//! | every stage file | its topics, as Rerun's MCAP importer maps them | Image, Pinhole, ... |
//! | `/render/keypoints3d`, `/render/camNN/rgb`, `/pose_net/trajectory`, `/metrics/poses`, `/pipeline/log` | their topics (the importer's) | `Points3D`, `Image`, `InstancePoses3D`, `InstancePoses3D`, `TextLog` |
//! | `sanerf.Scalar` on `/<stage>/<name>` | `scalars/<stage>/<name>` | `Scalars`, on the `step` timeline |
//! | `/ingest/camNN/image` + `calibration` | `world/reference/camNN` (+ `/image`) | `Transform3D` (reference pose), `Pinhole`, `Image` |
//! | `/sift_triplets/camNN/features` | `world/reference/camNN/image/keypoints` | `Points2D` (radius = scale) |
//! | `/sift_triplets/pairs` | `world/reference/camII/image/matches/camJJ` | `LineStrips2D`: each verified match from its point in image i to its point in image j, drawn over image i |
//! | `/sift_triplets/triplets` | `world/reference/camRR/image/triplets/camII_camJJ` | `LineStrips2D`: for each triplet anchored at the reference frame R, each correspondence as the strip R -> I -> J of its points |
//! | `/sift_triplets/pairs` | `sift_triplets/pair_matrix` | `Image` (L16): verified matches of each pair |
//! | `/reference_frame/selection` | `reference_frame/hops` | `Scalars` per frame index, on the `frame` timeline |
//!
//! A training segment is read up to its last checkpoint mark; crashed (truncated) stage files
//! up to their first damaged record.

use std::path::{Path, PathBuf};

use prost::Message as _;
use sanerf::channels::proto::{
    ImageManifest, PairMatches, ReferenceSelection, Scalar, SiftFeatures, TripletMatches,
};
use sanerf::channels::{OwnedMessage, Scan, scan, scan_marks};

/// What a replay logged, for the report and the tests.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Summary {
    /// Stage files merged.
    pub files: usize,
    /// Files that ended in damage (a crashed writer).
    pub damaged: usize,
    /// Scalar samples logged.
    pub scalars: usize,
    /// Camera images logged under their cameras.
    pub images: usize,
    /// Pinholes logged.
    pub pinholes: usize,
    /// Keypoint sets logged.
    pub keypoint_sets: usize,
    /// Pair match-line sets logged.
    pub match_sets: usize,
    /// Triplet line sets logged (those anchored at the reference frame).
    pub triplet_sets: usize,
}

/// The stage files of a run folder, in stage order (checkpoints excluded).
///
/// # Errors
/// When the folder cannot be listed.
pub fn stage_files(run_dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(run_dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().is_some_and(|e| e == "mcap"))
        .collect();
    files.sort();
    Ok(files)
}

/// Logs every stage file of `run_dir` into `rec`.
///
/// # Errors
/// When a file cannot be read or Rerun refuses a log call.
pub fn replay(
    rec: &rerun::RecordingStream,
    run_dir: &Path,
    native: bool,
) -> anyhow::Result<Summary> {
    let mut summary = Summary::default();
    let mut scans = Vec::new();
    for path in stage_files(run_dir)? {
        let bytes = std::fs::read(&path)?;
        if native {
            rec.log_file_from_path(&path, None, false)?;
        }
        scans.push(read(&bytes));
    }
    // The reference frame (a later file) picks the triplets to draw.
    let reference = scans
        .iter()
        .flat_map(|s| &s.messages)
        .find(|m| m.schema == "sanerf.ReferenceSelection")
        .and_then(|m| ReferenceSelection::decode(m.data.as_slice()).ok())
        .map(|s| s.reference);
    for s in &scans {
        summary.files += 1;
        if s.end.is_none() {
            summary.damaged += 1;
        }
        log_messages(rec, &s.messages, reference, &mut summary)?;
    }
    Ok(summary)
}

/// A stage file's messages: a training segment's up to its last checkpoint mark (it holds one
/// at every checkpoint), else up to the first StageEnd or, without one, every message read.
fn read(bytes: &[u8]) -> Scan {
    let marked = scan_marks(bytes);
    if marked.end.is_some() {
        marked
    } else {
        scan(bytes)
    }
}

fn log_messages(
    rec: &rerun::RecordingStream,
    messages: &[OwnedMessage],
    reference: Option<u32>,
    summary: &mut Summary,
) -> anyhow::Result<()> {
    // Keypoints per camera, for the match lines (the features precede the pairs in the file).
    let mut keypoints: Vec<Vec<[f32; 2]>> = Vec::new();
    let manifest = messages
        .iter()
        .find(|m| m.schema == "sanerf.ImageManifest")
        .and_then(|m| ImageManifest::decode(m.data.as_slice()).ok());
    for m in messages {
        match m.schema.as_str() {
            "sanerf.Scalar" => {
                let s = Scalar::decode(m.data.as_slice())?;
                rec.set_time_sequence("step", i64::try_from(s.step).unwrap_or(i64::MAX));
                rec.log(
                    format!("scalars{}", m.topic),
                    &rerun::Scalars::single(s.value),
                )?;
                summary.scalars += 1;
            }
            // The photographs, under their cameras; training's renders (at the current poses,
            // smaller) stay on their own topics, as the importer maps them.
            "foxglove.RawImage" if m.topic.starts_with("/ingest/") => {
                let img = foxglove::messages::RawImage::decode(m.data.as_slice())?;
                if img.encoding != "rgb8" {
                    continue;
                }
                rec.set_time_sequence("step", 0);
                let entity = format!("world/reference/{}/image", img.frame_id);
                rec.log(
                    entity,
                    &rerun::Image::from_rgb24(img.data.to_vec(), [img.width, img.height]),
                )?;
                summary.images += 1;
            }
            "foxglove.CameraCalibration" => {
                let c = foxglove::messages::CameraCalibration::decode(m.data.as_slice())?;
                let [fx, _, cx, _, fy, cy, ..] = c.k[..] else {
                    continue;
                };
                let cam = format!("world/reference/{}", c.frame_id);
                let pinhole = rerun::Pinhole::from_focal_length_and_resolution(
                    [fx as f32, fy as f32],
                    [c.width as f32, c.height as f32],
                )
                .with_principal_point([(cx + 0.5) as f32, (cy + 0.5) as f32]);
                rec.log_static(format!("{cam}/image"), &pinhole)?;
                summary.pinholes += 1;
                let index = c.frame_id.trim_start_matches("cam").parse::<usize>().ok();
                let pose = index
                    .and_then(|i| manifest.as_ref()?.images.get(i))
                    .map(|e| &e.reference_world_from_camera);
                if let Some(r) = pose.filter(|r| r.len() == 12) {
                    let f = |v: f64| v as f32;
                    let mat = [
                        [f(r[0]), f(r[4]), f(r[8])],
                        [f(r[1]), f(r[5]), f(r[9])],
                        [f(r[2]), f(r[6]), f(r[10])],
                    ];
                    rec.log_static(
                        cam,
                        &rerun::Transform3D::from_translation_mat3x3(
                            [f(r[3]), f(r[7]), f(r[11])],
                            mat,
                        ),
                    )?;
                }
            }
            "sanerf.SiftFeatures" => {
                let f = SiftFeatures::decode(m.data.as_slice())?;
                // OpenCV pixel centres are integers; Rerun's are at +0.5.
                let xy: Vec<[f32; 2]> =
                    f.x.iter()
                        .zip(&f.y)
                        .map(|(x, y)| [x + 0.5, y + 0.5])
                        .collect();
                let radii: Vec<f32> = f.size.iter().map(|s| s / 2.0).collect();
                rec.set_time_sequence("step", 0);
                let entity = format!("world/reference/cam{:02}/image/keypoints", f.camera);
                rec.log(entity, &rerun::Points2D::new(xy.clone()).with_radii(radii))?;
                let k = f.camera as usize;
                if keypoints.len() <= k {
                    keypoints.resize(k + 1, Vec::new());
                }
                keypoints[k] = xy;
                summary.keypoint_sets += 1;
            }
            "sanerf.PairMatches" => {
                let p = PairMatches::decode(m.data.as_slice())?;
                let n = p.pairs.iter().map(|q| q.j as usize + 1).max().unwrap_or(0);
                let mut matrix = vec![0u16; n * n];
                for q in &p.pairs {
                    let (i, j) = (q.i as usize, q.j as usize);
                    let lines: Vec<[[f32; 2]; 2]> = q
                        .kp_i
                        .iter()
                        .zip(&q.kp_j)
                        .zip(&q.inlier)
                        .filter(|(_, ok)| **ok)
                        .filter_map(|((a, b), _)| {
                            Some([
                                *keypoints.get(i)?.get(*a as usize)?,
                                *keypoints.get(j)?.get(*b as usize)?,
                            ])
                        })
                        .collect();
                    let count = u16::try_from(lines.len()).unwrap_or(u16::MAX);
                    matrix[i * n + j] = count;
                    matrix[j * n + i] = count;
                    if !lines.is_empty() {
                        let entity = format!("world/reference/cam{i:02}/image/matches/cam{j:02}");
                        rec.log(entity, &rerun::LineStrips2D::new(lines))?;
                        summary.match_sets += 1;
                    }
                }
                if n > 0 {
                    let image = rerun::Image::from_elements(
                        &matrix,
                        [n as u32, n as u32],
                        rerun::ColorModel::L,
                    );
                    rec.log("sift_triplets/pair_matrix", &image)?;
                }
            }
            "sanerf.TripletMatches" => {
                let t = TripletMatches::decode(m.data.as_slice())?;
                for q in t.triplets.iter().filter(|q| Some(q.anchor) == reference) {
                    let point =
                        |k: u32, kp: u32| keypoints.get(k as usize)?.get(kp as usize).copied();
                    let strips: Vec<Vec<[f32; 2]>> = (0..q.kp_anchor.len())
                        .filter_map(|c| {
                            Some(vec![
                                point(q.anchor, q.kp_anchor[c])?,
                                point(q.i, q.kp_i[c])?,
                                point(q.j, q.kp_j[c])?,
                            ])
                        })
                        .collect();
                    let entity = format!(
                        "world/reference/cam{:02}/image/triplets/cam{:02}_cam{:02}",
                        q.anchor, q.i, q.j
                    );
                    rec.log(entity, &rerun::LineStrips2D::new(strips))?;
                    summary.triplet_sets += 1;
                }
            }
            "sanerf.ReferenceSelection" => {
                let s = ReferenceSelection::decode(m.data.as_slice())?;
                for (k, hops) in s.hops.iter().enumerate() {
                    rec.set_time_sequence("frame", k as i64);
                    rec.log(
                        "reference_frame/hops",
                        &rerun::Scalars::single(f64::from(*hops)),
                    )?;
                }
                rec.reset_time();
                summary.scalars += s.hops.len();
            }
            _ => {}
        }
    }
    Ok(())
}
