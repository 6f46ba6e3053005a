//! Stage `ingest`: reads a scene (an image folder, LLFF, COLMAP, `transforms.json`
//! or `poses.json`), validates and decodes every image, resizes it to the training
//! resolution, and settles intrinsics, the train/test split and the reference poses.
//!
//! - Reads: the `[ingest]` config.
//! - Writes: [`Images`], [`Intrinsics`], [`Split`], [`ReferencePoses`].
//! - Topics: `/ingest/camNN/image` (foxglove.RawImage, rgb8), `/ingest/camNN/calibration`
//!   (foxglove.CameraCalibration), `/ingest/manifest` (sanerf.ImageManifest).
//! - Invariants: every image has the same training size; reference poses are for
//!   evaluation only and never reach training; pixels are 8-bit RGB, so a restored
//!   stage equals a computed one bit for bit.

use std::path::{Path, PathBuf};

use bevy_ecs::prelude::{
    Commands, IntoScheduleConfigs, IntoSystem, Res, ResMut, Resource, not, resource_exists,
};
use bevy_ecs::schedule::Schedule;
use glam::DAffine3;
use prost::Message as _;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::{PipelineError, Stage, record_outcome, stage_enabled};
use crate::channels::messages::rgb8_raw_image;
use crate::channels::proto::{ImageEntry, ImageManifest};
use crate::channels::{McapLog, StageRecord, StageWriter, camera_frame, camera_topic};
use crate::config::{Bound, check};
use crate::formats::image_file::{AlphaMode, decode};
use crate::formats::{FormatError, SceneFormat, read_scene};
use crate::geom::{Pinhole, affine_from_rows, rows_from_affine};

/// Default test-view interval: LLFF's `llffhold = 8` (index % 8 == 0 is a test view).
pub const DEFAULT_TEST_EVERY: u32 = 8;
/// The manifest topic.
pub const MANIFEST_TOPIC: &str = "/ingest/manifest";

/// Where the intrinsics come from.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum IntrinsicsSource {
    /// The scene file's, else EXIF, else the config's `fx`.
    #[default]
    Auto,
    /// The scene file's (as the paper's code uses COLMAP's).
    File,
    /// EXIF `FocalLengthIn35mmFilm`, principal point at the centre.
    Exif,
    /// `fx`, `fy`, `cx`, `cy` of this section.
    Config,
}

/// Config of `[ingest]`.
#[derive(Resource, Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct IngestConfig {
    /// Scene folder, relative to the pipeline file. Resolved to an absolute path.
    pub path: PathBuf,
    /// Scene format; `auto` detects it.
    pub format: SceneFormat,
    /// Image folder relative to `path`, for the formats that have one (images, llff, colmap).
    pub images_dir: Option<PathBuf>,
    /// Training width in pixels; absent keeps the source width (or follows `height`'s aspect).
    pub width: Option<i64>,
    /// Training height in pixels; absent keeps the source height (or follows `width`'s aspect).
    pub height: Option<i64>,
    /// Allow images of different sizes when no resolution is set (each keeps its size).
    pub allow_mixed_sizes: bool,
    /// Where the intrinsics come from.
    pub intrinsics: IntrinsicsSource,
    /// Focal length x, pixels of the source images (`intrinsics = "config"`).
    pub fx: Option<f64>,
    /// Focal length y, pixels of the source images; defaults to `fx`.
    pub fy: Option<f64>,
    /// Principal point x, pixels of the source images; defaults to the centre.
    pub cx: Option<f64>,
    /// Principal point y, pixels of the source images; defaults to the centre.
    pub cy: Option<f64>,
    /// Use the lens distortion that the scene file gives (`k1 k2 p1 p2 k3`; LLFF's COLMAP
    /// SIMPLE_RADIAL `k1`, which its images keep), ours: every bearing and ray then leaves its
    /// pixel through the lens model. `false` drops it, as nerf-pytorch and the paper's code do.
    pub distortion: bool,
    /// Every `test_every`-th view (index % n == 0) is a test view; 0 means none (DESIGN.md §4).
    pub test_every: u32,
    /// How an alpha channel becomes RGB.
    pub alpha: AlphaMode,
}

impl Default for IngestConfig {
    fn default() -> Self {
        Self {
            path: PathBuf::from("."),
            format: SceneFormat::Auto,
            images_dir: None,
            width: None,
            height: None,
            allow_mixed_sizes: false,
            intrinsics: IntrinsicsSource::Auto,
            fx: None,
            fy: None,
            cx: None,
            cy: None,
            distortion: true,
            test_every: DEFAULT_TEST_EVERY,
            alpha: AlphaMode::White,
        }
    }
}

impl IngestConfig {
    /// Checks ranges; `key` prefixes name each problem.
    ///
    /// # Errors
    /// `(key, problem)` for the first invalid value.
    pub fn validate(&self) -> Result<(), (String, String)> {
        for (key, v) in [("ingest.width", self.width), ("ingest.height", self.height)] {
            if let Some(v) = v
                && !(1..=65_535).contains(&v)
            {
                return Err((
                    key.into(),
                    format!("must be a number of pixels in 1..=65535, got {v}"),
                ));
            }
        }
        for (key, v, bound) in [
            ("ingest.fx", self.fx, Bound::Positive),
            ("ingest.fy", self.fy, Bound::Positive),
            ("ingest.cx", self.cx, Bound::Finite),
            ("ingest.cy", self.cy, Bound::Finite),
        ] {
            if let Some(v) = v {
                check(key, v, bound)?;
            }
        }
        if self.intrinsics == IntrinsicsSource::Config && self.fx.is_none() {
            return Err((
                "ingest.fx".into(),
                "is required when ingest.intrinsics = \"config\"".into(),
            ));
        }
        Ok(())
    }
}

/// Errors of the ingest stage. Each names the file or key and the problem.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// A scene or image file is missing or malformed.
    #[error(transparent)]
    Format(#[from] FormatError),
    /// Images differ in size and no training resolution is set.
    #[error(
        "{path}: image is {got_w}x{got_h}, the first image is {want_w}x{want_h}; set ingest.width/height to resize, or ingest.allow_mixed_sizes = true"
    )]
    MixedSizes {
        /// The odd image.
        path: PathBuf,
        /// Its width.
        got_w: u32,
        /// Its height.
        got_h: u32,
        /// The first image's width.
        want_w: u32,
        /// The first image's height.
        want_h: u32,
    },
    /// A lens distortion that folds over inside the image, so no ray leaves some pixels.
    #[error(
        "{path}: the lens distortion {coefficients:?} (from the {origin}) does not invert over \
         the image; check the coefficients, or set ingest.distortion = false"
    )]
    Distortion {
        /// The image.
        path: PathBuf,
        /// `k1 k2 p1 p2 k3`.
        coefficients: Vec<f64>,
        /// Where the intrinsics came from.
        origin: &'static str,
    },
    /// No intrinsics for an image from the configured source.
    #[error("{path}: no intrinsics: {why}")]
    NoIntrinsics {
        /// The image.
        path: PathBuf,
        /// Why.
        why: String,
    },
}

/// One training image: 8-bit RGB, row-major, at the training resolution.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TrainImage {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// `width * height * 3` bytes.
    pub rgb: Vec<u8>,
}

/// The images, in camera-index order.
#[derive(Resource, Debug, Clone, PartialEq, Eq)]
pub struct Images(pub Vec<TrainImage>);

/// Per-camera intrinsics at the training resolution.
#[derive(Resource, Debug, Clone, PartialEq)]
pub struct Intrinsics(pub Vec<Pinhole>);

/// Which views are test views (their pixels never enter the loss).
#[derive(Resource, Debug, Clone, PartialEq, Eq)]
pub struct Split {
    /// `is_test[i]` for camera i.
    pub is_test: Vec<bool>,
}

impl Split {
    /// Every `every`-th view is a test view; `every == 0` gives none.
    pub fn every(n: usize, every: u32) -> Self {
        Self {
            is_test: (0..n)
                .map(|i| every > 0 && i % every as usize == 0)
                .collect(),
        }
    }
    /// Indices of the training views.
    pub fn train(&self) -> Vec<usize> {
        (0..self.is_test.len())
            .filter(|&i| !self.is_test[i])
            .collect()
    }
    /// Indices of the test views.
    pub fn test(&self) -> Vec<usize> {
        (0..self.is_test.len())
            .filter(|&i| self.is_test[i])
            .collect()
    }
}

/// Reference poses from the scene file: evaluation only.
#[derive(Resource, Debug, Clone, PartialEq)]
pub struct ReferencePoses {
    /// `world_from_camera` per camera, where the scene gives one.
    pub poses: Vec<Option<DAffine3>>,
    /// The smallest near depth bound over the cameras, where the scene gives bounds: it sets
    /// the unit of the paper code's ATE ([`crate::geom::code_ate::llff_scale`]).
    pub near: Option<f64>,
}

impl ReferencePoses {
    /// `poses`, with the smallest of the near bounds that are given.
    pub fn new(poses: Vec<Option<DAffine3>>, near: impl IntoIterator<Item = Option<f64>>) -> Self {
        Self {
            poses,
            near: near.into_iter().flatten().reduce(f64::min),
        }
    }

    /// The reference poses and bounds of a scene's frames.
    pub fn of_frames(frames: &[crate::formats::Frame]) -> Self {
        Self::new(
            frames.iter().map(|f| f.world_from_camera).collect(),
            frames.iter().map(|f| f.near),
        )
    }
}

/// Everything the stage produces.
#[derive(Debug, Clone, PartialEq)]
pub struct IngestOutput {
    /// The images.
    pub images: Images,
    /// Their intrinsics.
    pub intrinsics: Intrinsics,
    /// The split.
    pub split: Split,
    /// The reference poses.
    pub reference: ReferencePoses,
    /// The manifest as logged.
    pub manifest: ImageManifest,
}

/// The fewest images a scene can have: one triplet.
pub const MIN_IMAGES: usize = 3;

/// The shortest side an image may have (SIFT finds nothing in fewer pixels).
pub const MIN_SIDE: u32 = 8;

/// Reads and validates the scene. `progress` is called once per decoded image.
///
/// # Errors
/// [`IngestError`] naming the first bad file.
pub fn ingest(
    cfg: &IngestConfig,
    progress: &(dyn Fn() + Sync),
) -> Result<IngestOutput, IngestError> {
    let scene = read_scene(&cfg.path, cfg.format, cfg.images_dir.as_deref())?;
    if scene.frames.len() < MIN_IMAGES {
        return Err(FormatError::invalid(
            &cfg.path,
            format!(
                "the scene has {} image(s); SaNeRF needs at least {MIN_IMAGES} (one triplet)",
                scene.frames.len()
            ),
        )
        .into());
    }
    let decoded: Vec<(Vec<u8>, crate::formats::image_file::Decoded)> = scene
        .frames
        .par_iter()
        .map(|frame| {
            let bytes = std::fs::read(&frame.path).map_err(|e| FormatError::io(&frame.path, e))?;
            let d = decode(&bytes, &frame.path, cfg.alpha)?;
            progress();
            Ok((bytes, d))
        })
        .collect::<Vec<Result<_, IngestError>>>()
        // The first bad file in scene order, whichever thread found its error first.
        .into_iter()
        .collect::<Result<_, IngestError>>()?;

    let (first_w, first_h) = decoded.first().map_or((1, 1), |(_, d)| d.rgb.dimensions());
    let target = |w: u32, h: u32| -> (u32, u32) {
        let aspect = f64::from(h) / f64::from(w);
        match (cfg.width, cfg.height) {
            (Some(tw), Some(th)) => (tw as u32, th as u32),
            (Some(tw), None) => (tw as u32, ((tw as f64) * aspect).round().max(1.0) as u32),
            (None, Some(th)) => (((th as f64) / aspect).round().max(1.0) as u32, th as u32),
            (None, None) => (w, h),
        }
    };
    let resizing = cfg.width.is_some() || cfg.height.is_some();
    let mut images = Vec::with_capacity(decoded.len());
    let mut intrinsics = Vec::with_capacity(decoded.len());
    let mut entries = Vec::with_capacity(decoded.len());
    let split = Split::every(decoded.len(), cfg.test_every);
    for (i, (frame, (bytes, d))) in scene.frames.iter().zip(&decoded).enumerate() {
        let (w, h) = d.rgb.dimensions();
        if w.min(h) < MIN_SIDE {
            return Err(FormatError::invalid(
                &frame.path,
                format!("the image is {w}x{h} pixels; each side needs at least {MIN_SIDE}"),
            )
            .into());
        }
        if !resizing && !cfg.allow_mixed_sizes && (w, h) != (first_w, first_h) {
            return Err(IngestError::MixedSizes {
                path: frame.path.clone(),
                got_w: w,
                got_h: h,
                want_w: first_w,
                want_h: first_h,
            });
        }
        let (cam, source) = source_intrinsics(
            cfg,
            frame.intrinsics.as_ref(),
            d.exif_focal_px,
            w,
            h,
            &frame.path,
        )?;
        let mut cam = cam;
        if !cfg.distortion {
            cam.distortion.clear();
        }
        if !cam.distortion_inverts() {
            return Err(IngestError::Distortion {
                path: frame.path.clone(),
                coefficients: cam.distortion,
                origin: source,
            });
        }
        let (tw, th) = target(w, h);
        let rgb = if (tw, th) == (w, h) {
            d.rgb.clone()
        } else {
            image::imageops::resize(&d.rgb, tw, th, image::imageops::FilterType::Lanczos3)
        };
        intrinsics.push(cam.resized(tw, th));
        images.push(TrainImage {
            width: tw,
            height: th,
            rgb: rgb.into_raw(),
        });
        entries.push(ImageEntry {
            index: i as u32,
            file: frame
                .path
                .strip_prefix(&scene.root)
                .unwrap_or(&frame.path)
                .display()
                .to_string(),
            file_bytes: bytes.len() as u64,
            sha256: hex(&Sha256::digest(bytes)),
            source_width: w,
            source_height: h,
            width: tw,
            height: th,
            split: if split.is_test[i] { "test" } else { "train" }.to_owned(),
            reference_world_from_camera: frame
                .world_from_camera
                .map(|p| rows_from_affine(&p).to_vec())
                .unwrap_or_default(),
            intrinsics_source: source.to_owned(),
            reference_near: frame.near.unwrap_or(0.0),
        });
    }
    let manifest = ImageManifest {
        step: 0,
        scene: scene.root.display().to_string(),
        format: scene.format.name().to_owned(),
        images: entries,
    };
    Ok(IngestOutput {
        images: Images(images),
        intrinsics: Intrinsics(intrinsics),
        split,
        reference: ReferencePoses::of_frames(&scene.frames),
        manifest,
    })
}

/// The intrinsics of one image of size `w` x `h` (after orientation), and where they came from.
fn source_intrinsics(
    cfg: &IngestConfig,
    file: Option<&Pinhole>,
    exif_focal_px: Option<f64>,
    w: u32,
    h: u32,
    path: &Path,
) -> Result<(Pinhole, &'static str), IngestError> {
    let from_file = || {
        file.map(|k| {
            if (k.width, k.height) == (w, h) {
                k.clone()
            } else {
                k.resized(w, h)
            }
        })
    };
    let from_exif = || exif_focal_px.map(|f| Pinhole::centred(f, w, h));
    let from_config = || {
        cfg.fx.map(|fx| {
            let mut k = Pinhole::centred(fx, w, h);
            k.fy = cfg.fy.unwrap_or(fx);
            k.cx = cfg.cx.unwrap_or(k.cx);
            k.cy = cfg.cy.unwrap_or(k.cy);
            k
        })
    };
    let none = |why: &str| IngestError::NoIntrinsics {
        path: path.to_owned(),
        why: why.to_owned(),
    };
    match cfg.intrinsics {
        IntrinsicsSource::File => from_file()
            .map(|k| (k, "file"))
            .ok_or_else(|| none("the scene file gives none; set ingest.intrinsics = \"exif\" or \"config\"")),
        IntrinsicsSource::Exif => from_exif()
            .map(|k| (k, "exif"))
            .ok_or_else(|| none("the image has no EXIF FocalLengthIn35mmFilm; set ingest.intrinsics = \"config\" and ingest.fx")),
        IntrinsicsSource::Config => from_config().map(|k| (k, "config")).ok_or_else(|| none("ingest.fx is not set")),
        IntrinsicsSource::Auto => from_file()
            .map(|k| (k, "file"))
            .or_else(|| from_exif().map(|k| (k, "exif")))
            .or_else(|| from_config().map(|k| (k, "config")))
            .ok_or_else(|| {
                none("the scene gives none, the image has no EXIF focal length, and ingest.fx is not set")
            }),
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Writes the stage's messages: per camera its image and calibration, then the manifest.
///
/// # Errors
/// When a write fails.
pub fn write_messages(out: &IngestOutput, w: &mut StageWriter) -> Result<(), PipelineError> {
    for (i, (img, cam)) in out.images.0.iter().zip(&out.intrinsics.0).enumerate() {
        let frame_id = camera_frame(i);
        let raw = rgb8_raw_image(img.rgb.clone(), img.width, img.height, frame_id.clone());
        w.write(&camera_topic("ingest", i, "image"), &raw)?;
        let k = cam.k_row_major();
        let calibration = foxglove::messages::CameraCalibration {
            timestamp: None,
            frame_id,
            width: cam.width,
            height: cam.height,
            distortion_model: "plumb_bob".to_owned(),
            d: if cam.distortion.is_empty() {
                vec![0.0; 5]
            } else {
                cam.distortion.clone()
            },
            k: k.to_vec(),
            r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: vec![
                k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0,
            ],
        };
        w.write(&camera_topic("ingest", i, "calibration"), &calibration)?;
    }
    w.write(MANIFEST_TOPIC, &out.manifest)?;
    Ok(())
}

/// Rebuilds the stage's output from its complete stage file.
///
/// # Errors
/// [`PipelineError::Restore`] when a message is missing or does not decode.
pub fn restore(record: &StageRecord, path: &Path) -> Result<IngestOutput, PipelineError> {
    let bad = |why: String| PipelineError::Restore {
        path: path.display().to_string(),
        stage: Stage::Ingest,
        why,
    };
    let Some(m) = record.on(MANIFEST_TOPIC).next() else {
        return Err(bad("no manifest".into()));
    };
    let manifest =
        ImageManifest::decode(m.data.as_slice()).map_err(|e| bad(format!("manifest: {e}")))?;
    let n = manifest.images.len();
    let mut images = Vec::with_capacity(n);
    let mut intrinsics = Vec::with_capacity(n);
    for i in 0..n {
        let topic = camera_topic("ingest", i, "image");
        let msg = record
            .on(&topic)
            .next()
            .ok_or_else(|| bad(format!("no {topic}")))?;
        let raw = foxglove::messages::RawImage::decode(msg.data.as_slice())
            .map_err(|e| bad(format!("{topic}: {e}")))?;
        if raw.encoding != "rgb8"
            || raw.data.len() as u64 != u64::from(raw.width) * u64::from(raw.height) * 3
        {
            return Err(bad(format!(
                "{topic}: not a {}x{} rgb8 image",
                raw.width, raw.height
            )));
        }
        images.push(TrainImage {
            width: raw.width,
            height: raw.height,
            rgb: raw.data.to_vec(),
        });
        let topic = camera_topic("ingest", i, "calibration");
        let msg = record
            .on(&topic)
            .next()
            .ok_or_else(|| bad(format!("no {topic}")))?;
        let c = foxglove::messages::CameraCalibration::decode(msg.data.as_slice())
            .map_err(|e| bad(format!("{topic}: {e}")))?;
        let [fx, _, cx, _, fy, cy, ..] = c.k[..] else {
            return Err(bad(format!("{topic}: K has {} values", c.k.len())));
        };
        let distortion = if c.d.iter().all(|v| *v == 0.0) {
            Vec::new()
        } else {
            c.d.clone()
        };
        intrinsics.push(Pinhole {
            fx,
            fy,
            cx,
            cy,
            width: c.width,
            height: c.height,
            distortion,
        });
    }
    let split = Split {
        is_test: manifest.images.iter().map(|e| e.split == "test").collect(),
    };
    let reference = manifest
        .images
        .iter()
        .map(|e| {
            let r = &e.reference_world_from_camera;
            (r.len() == 12).then(|| {
                affine_from_rows(&[
                    [r[0], r[1], r[2], r[3]],
                    [r[4], r[5], r[6], r[7]],
                    [r[8], r[9], r[10], r[11]],
                ])
            })
        })
        .collect();
    Ok(IngestOutput {
        images: Images(images),
        intrinsics: Intrinsics(intrinsics),
        split,
        reference: ReferencePoses::new(
            reference,
            manifest
                .images
                .iter()
                .map(|e| (e.reference_near > 0.0).then_some(e.reference_near)),
        ),
        manifest,
    })
}

impl IngestOutput {
    /// Inserts the output resources.
    pub fn insert(self, commands: &mut Commands) {
        commands.insert_resource(self.images);
        commands.insert_resource(self.intrinsics);
        commands.insert_resource(self.split);
        commands.insert_resource(self.reference);
    }

    /// Inserts the output resources into a world directly (resume).
    pub fn insert_into(self, world: &mut bevy_ecs::world::World) {
        world.insert_resource(self.images);
        world.insert_resource(self.intrinsics);
        world.insert_resource(self.split);
        world.insert_resource(self.reference);
    }
}

fn ingest_system(
    mut commands: Commands,
    cfg: Res<IngestConfig>,
    mut log: ResMut<McapLog>,
) -> Result<(), PipelineError> {
    // Opened first, so that the stage's time (/pipeline/stage_secs) covers its work.
    let mut w = log.begin(Stage::Ingest)?;
    let bar = crate::runner::progress_bar("ingest", None);
    let out = ingest(&cfg, &|| bar.inc(1))?;
    bar.finish_and_clear();
    log::info!(
        "ingest: {} images ({} train, {} test) from a {} scene at {}x{}",
        out.images.0.len(),
        out.split.train().len(),
        out.split.test().len(),
        out.manifest.format,
        out.images.0.first().map_or(0, |i| i.width),
        out.images.0.first().map_or(0, |i| i.height),
    );
    write_messages(&out, &mut w)?;
    log.end(w, "", 0)?;
    out.insert(&mut commands);
    Ok(())
}

/// Adds the stage's system to `schedule` (the `Preprocess` schedule).
pub fn add_to(schedule: &mut Schedule) {
    schedule.add_systems(
        ingest_system
            .pipe(record_outcome(Stage::Ingest))
            .in_set(Stage::Ingest)
            .run_if(stage_enabled(Stage::Ingest))
            .run_if(not(resource_exists::<Images>)),
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_every_eighth() {
        let s = Split::every(17, 8);
        assert_eq!(s.test(), vec![0, 8, 16]);
        assert_eq!(s.train().len(), 14);
        assert!(Split::every(5, 0).test().is_empty());
    }

    #[test]
    fn zero_and_negative_resolutions_are_rejected() {
        for v in [0, -5] {
            let cfg = IngestConfig {
                width: Some(v),
                ..IngestConfig::default()
            };
            let Err((key, _)) = cfg.validate() else {
                panic!("accepted width {v}")
            };
            assert_eq!(key, "ingest.width");
        }
    }
}
