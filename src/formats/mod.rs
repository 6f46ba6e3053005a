//! Scene formats: which images a scene has, their intrinsics and reference poses.
//!
//! Readers return a [`Scene`] in the conventions of [`crate::geom`] (OpenCV camera
//! axes, `world_from_camera`, OpenCV pixel centres), whatever the file used.
//! Image pixels are decoded by [`image_file`].

mod colmap;
pub mod export;
pub mod image_file;
mod llff;
pub mod npy;
mod poses_json;
mod transforms;

use std::path::{Path, PathBuf};

use glam::DAffine3;
use serde::{Deserialize, Serialize};

use crate::geom::Pinhole;

/// Extensions of the image files that a plain folder scene takes (case-insensitive).
pub const IMAGE_EXTENSIONS: &[&str] = &["jpg", "jpeg", "png"];

/// A scene format.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum SceneFormat {
    /// Detect from the files present: `poses.json`, `transforms.json`, `poses_bounds.npy`,
    /// a COLMAP model, else a plain image folder.
    #[default]
    Auto,
    /// A folder of JPEG/PNG images, no poses.
    Images,
    /// LLFF: `images*/` plus `poses_bounds.npy`.
    Llff,
    /// A COLMAP model (`cameras`/`images` `.txt` or `.bin`, in `sparse/0/`, `sparse/` or the folder).
    Colmap,
    /// nerfstudio / instant-ngp `transforms.json`.
    Transforms,
    /// The `poses.json` layout of sanerf's development data.
    PosesJson,
}

impl SceneFormat {
    /// The snake_case name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Images => "images",
            Self::Llff => "llff",
            Self::Colmap => "colmap",
            Self::Transforms => "transforms",
            Self::PosesJson => "poses_json",
        }
    }
}

/// One view of a scene, before its pixels are read.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// The image file.
    pub path: PathBuf,
    /// Intrinsics from the scene file, in pixels of the image file as stored.
    pub intrinsics: Option<Pinhole>,
    /// Reference pose from the scene file, for evaluation only.
    pub world_from_camera: Option<DAffine3>,
    /// The near depth bound from the scene file (LLFF's bounds, `poses.json`'s `near`), in the
    /// reference pose's units: the unit of the paper code's ATE (evaluation only).
    pub near: Option<f64>,
}

/// The views of a scene, in camera-index order.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// The format that was read.
    pub format: SceneFormat,
    /// The scene folder.
    pub root: PathBuf,
    /// The views.
    pub frames: Vec<Frame>,
}

/// Errors of the scene readers. Each names the file and the problem.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    /// A file or folder could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// A file's content is not what its format requires.
    #[error("{path}: {why}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The problem.
        why: String,
    },
}

impl FormatError {
    pub(crate) fn invalid(path: &Path, why: impl Into<String>) -> Self {
        Self::Invalid {
            path: path.to_owned(),
            why: why.into(),
        }
    }
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_owned(),
            source,
        }
    }
}

/// Reads the scene at `root` in `format`; `images_dir` overrides the image folder
/// (relative to `root`) of the formats that have one.
///
/// # Errors
/// When the folder or a scene file is missing or malformed, or the scene has no images.
pub fn read_scene(
    root: &Path,
    format: SceneFormat,
    images_dir: Option<&Path>,
) -> Result<Scene, FormatError> {
    let meta = std::fs::metadata(root).map_err(|e| FormatError::io(root, e))?;
    if !meta.is_dir() {
        return Err(FormatError::invalid(root, "is not a folder"));
    }
    let format = if format == SceneFormat::Auto {
        detect(root)
    } else {
        format
    };
    let image_folder = |default: &str| root.join(images_dir.unwrap_or(Path::new(default)));
    let frames = match format {
        SceneFormat::Auto | SceneFormat::Images => {
            let dir = images_dir.map_or_else(|| root.to_owned(), |d| root.join(d));
            list_images(&dir)?
                .into_iter()
                .map(|path| Frame {
                    path,
                    intrinsics: None,
                    world_from_camera: None,
                    near: None,
                })
                .collect()
        }
        SceneFormat::Llff => llff::read(root, &image_folder("images"))?,
        SceneFormat::Colmap => colmap::read(root, &image_folder("images"))?,
        SceneFormat::Transforms => transforms::read(&root.join("transforms.json"))?,
        SceneFormat::PosesJson => poses_json::read(&root.join("poses.json"))?,
    };
    if frames.is_empty() {
        return Err(FormatError::invalid(
            root,
            format!("the {} scene has no images", format.name()),
        ));
    }
    Ok(Scene {
        format,
        root: root.to_owned(),
        frames,
    })
}

/// The format of the scene at `root`, from the files it has.
pub fn detect(root: &Path) -> SceneFormat {
    if root.join("poses.json").is_file() {
        SceneFormat::PosesJson
    } else if root.join("transforms.json").is_file() {
        SceneFormat::Transforms
    } else if root.join("poses_bounds.npy").is_file() {
        SceneFormat::Llff
    } else if colmap::model_dir(root).is_some() {
        SceneFormat::Colmap
    } else {
        SceneFormat::Images
    }
}

/// The image files directly in `dir`, sorted by name.
///
/// # Errors
/// When `dir` cannot be listed.
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>, FormatError> {
    let entries = std::fs::read_dir(dir).map_err(|e| FormatError::io(dir, e))?;
    let mut files = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| FormatError::io(dir, e))?;
        let path = entry.path();
        let is_image = path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| IMAGE_EXTENSIONS.iter().any(|x| x.eq_ignore_ascii_case(e)));
        if is_image && !path.is_dir() {
            files.push(path);
        }
    }
    files.sort();
    Ok(files)
}

fn read_text(path: &Path) -> Result<String, FormatError> {
    std::fs::read_to_string(path).map_err(|e| FormatError::io(path, e))
}

fn read_json(path: &Path) -> Result<serde_json::Value, FormatError> {
    serde_json::from_str(&read_text(path)?)
        .map_err(|e| FormatError::invalid(path, format!("not valid JSON: {e}")))
}

/// A JSON scene file's root and its `frames` array.
fn json_frames(path: &Path) -> Result<(serde_json::Value, Vec<serde_json::Value>), FormatError> {
    let json = read_json(path)?;
    let Some(frames) = json
        .get("frames")
        .and_then(serde_json::Value::as_array)
        .cloned()
    else {
        return Err(FormatError::invalid(path, "has no `frames` array"));
    };
    Ok((json, frames))
}

/// The first three rows of a JSON matrix of four finite numbers per row (`key` names it in errors).
fn rows_3x4(value: Option<&serde_json::Value>, key: &str) -> Result<[[f64; 4]; 3], String> {
    let Some(m) = value.and_then(serde_json::Value::as_array) else {
        return Err(format!("`{key}` is missing"));
    };
    let mut rows = [[0.0; 4]; 3];
    for (r, row) in rows.iter_mut().enumerate() {
        let vals = m
            .get(r)
            .and_then(serde_json::Value::as_array)
            .filter(|v| v.len() == 4);
        let vals = vals.ok_or_else(|| format!("`{key}` must have rows of 4 numbers"))?;
        for (c, v) in vals.iter().enumerate() {
            row[c] = v
                .as_f64()
                .filter(|x| x.is_finite())
                .ok_or_else(|| format!("{key}[{r}][{c}] is not a number"))?;
        }
    }
    rotation_check(&rows).map_err(|why| format!("`{key}`: {why}"))?;
    Ok(rows)
}

/// `v` where it is a finite positive number (a depth bound), else `None`.
pub(super) fn positive(v: f64) -> Option<f64> {
    (v.is_finite() && v > 0.0).then_some(v)
}

/// Whether the 3x3 part of `rows` is a rotation (orthonormal within 1e-3, determinant +1),
/// so that a scaled or sheared pose is refused rather than read as a wrong camera.
pub(crate) fn rotation_check(rows: &[[f64; 4]; 3]) -> Result<(), String> {
    let m = glam::DMat3::from_cols_array_2d(&[
        [rows[0][0], rows[1][0], rows[2][0]],
        [rows[0][1], rows[1][1], rows[2][1]],
        [rows[0][2], rows[1][2], rows[2][2]],
    ]);
    let defect = (m.transpose() * m - glam::DMat3::IDENTITY)
        .to_cols_array()
        .iter()
        .fold(0.0f64, |a, v| a.max(v.abs()));
    if defect > 1e-3 {
        return Err(format!(
            "the rotation is not orthonormal (|R^T R - I| = {defect:.3}); scaled or sheared poses are not supported"
        ));
    }
    if m.determinant() < 0.0 {
        return Err("the rotation is a reflection (determinant -1)".into());
    }
    Ok(())
}
