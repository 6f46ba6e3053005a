//! sanerf-replay: one Rerun recording of a whole sanerf run.
//!
//! The only crate of the workspace that depends on `rerun`. It adds to Rerun's
//! native MCAP mapping (`log_file_from_path`) what MCAP cannot carry natively:
//!
//! | topic / schema | Rerun entity | archetype |
//! |---|---|---|
//! | every stage file | its topics, as Rerun's MCAP importer maps them | Image, Pinhole, ... |
//! | `sanerf.Scalar` on `/<stage>/<name>` | `scalars/<stage>/<name>` | `Scalars`, on the `step` timeline |
//! | `/ingest/camNN/image` + `calibration` | `world/reference/camNN` (+ `/image`) | `Transform3D` (reference pose), `Pinhole`, `Image` |
//!
//! Crashed (truncated) stage files are read up to their first damaged record.

use std::path::{Path, PathBuf};

use prost::Message as _;
use sanerf::channels::proto::{ImageManifest, Scalar};
use sanerf::channels::{OwnedMessage, scan};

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
    for path in stage_files(run_dir)? {
        let bytes = std::fs::read(&path)?;
        if native {
            rec.log_file_from_path(&path, None, false)?;
        }
        let s = scan(&bytes);
        summary.files += 1;
        if s.end.is_none() {
            summary.damaged += 1;
        }
        log_messages(rec, &s.messages, &mut summary)?;
    }
    Ok(summary)
}

fn log_messages(
    rec: &rerun::RecordingStream,
    messages: &[OwnedMessage],
    summary: &mut Summary,
) -> anyhow::Result<()> {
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
            "foxglove.RawImage" => {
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
            _ => {}
        }
    }
    Ok(())
}
