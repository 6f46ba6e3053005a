//! nerfstudio / instant-ngp `transforms.json`: OpenGL-axes `transform_matrix` per frame.
//!
//! Intrinsics come from `fl_x`/`fl_y`/`cx`/`cy` (top level or per frame) or from
//! `camera_angle_x`; nerfstudio's pixel centres are at +0.5, so 0.5 is subtracted.

use std::path::Path;

use serde_json::Value;

use super::{FormatError, Frame, IMAGE_EXTENSIONS, json_frames, rows_3x4};
use crate::geom::{Pinhole, affine_from_rows, opencv_from_opengl};

pub(super) fn read(path: &Path) -> Result<Vec<Frame>, FormatError> {
    let (json, frames) = json_frames(path)?;
    let root = path.parent().unwrap_or(Path::new("."));
    frames
        .iter()
        .enumerate()
        .map(|(i, frame)| {
            let bad = |why: String| FormatError::invalid(path, format!("frames[{i}]: {why}"));
            let Some(file) = frame.get("file_path").and_then(Value::as_str) else {
                return Err(bad("no `file_path`".into()));
            };
            let image =
                resolve_image(root, file).ok_or_else(|| bad(format!("image {file} not found")))?;
            let rows = rows_3x4(frame.get("transform_matrix"), "transform_matrix").map_err(bad)?;
            let intrinsics = intrinsics(&json, frame, &image).map_err(bad)?;
            Ok(Frame {
                path: image,
                intrinsics: Some(intrinsics),
                world_from_camera: Some(opencv_from_opengl(&affine_from_rows(&rows))),
                near: None,
            })
        })
        .collect()
}

/// `file_path` relative to the JSON's folder; Blender scenes omit the extension.
fn resolve_image(root: &Path, file: &str) -> Option<std::path::PathBuf> {
    let direct = root.join(file);
    if direct.is_file() {
        return Some(direct);
    }
    IMAGE_EXTENSIONS
        .iter()
        .map(|e| root.join(format!("{file}.{e}")))
        .find(|p| p.is_file())
}

fn intrinsics(top: &Value, frame: &Value, image: &Path) -> Result<Pinhole, String> {
    let get = |key: &str| {
        frame
            .get(key)
            .or_else(|| top.get(key))
            .and_then(Value::as_f64)
    };
    let (w, h) = match (get("w"), get("h")) {
        (Some(w), Some(h)) => (w as u32, h as u32),
        _ => image::image_dimensions(image)
            .map_err(|e| format!("cannot read the size of {}: {e}", image.display()))?,
    };
    let fx = match (get("fl_x"), get("camera_angle_x")) {
        (Some(f), _) => f,
        (None, Some(angle)) => 0.5 * f64::from(w) / (0.5 * angle).tan(),
        (None, None) => return Err("neither `fl_x` nor `camera_angle_x` is given".into()),
    };
    let fy = match (get("fl_y"), get("camera_angle_y")) {
        (Some(f), _) => f,
        (None, Some(angle)) => 0.5 * f64::from(h) / (0.5 * angle).tan(),
        (None, None) => fx,
    };
    let cx = get("cx").unwrap_or(f64::from(w) / 2.0) - 0.5;
    let cy = get("cy").unwrap_or(f64::from(h) / 2.0) - 0.5;
    let k = |key: &str| get(key).unwrap_or(0.0);
    let distortion = [k("k1"), k("k2"), k("p1"), k("p2"), k("k3")];
    let distortion = if distortion.iter().all(|v| *v == 0.0) {
        Vec::new()
    } else {
        distortion.to_vec()
    };
    if !(fx.is_finite() && fx > 0.0 && fy.is_finite() && fy > 0.0 && w > 0 && h > 0) {
        return Err(format!("invalid intrinsics fx {fx} fy {fy} size {w}x{h}"));
    }
    Ok(Pinhole {
        fx,
        fy,
        cx,
        cy,
        width: w,
        height: h,
        distortion,
    })
}
