//! The `poses.json` layout of sanerf's development data (`shared/data/README.md`):
//! per frame `file`, `c2w` (3x4, OpenCV axes), `fx fy cx cy width height`, `distortion`, and
//! optionally `near`.

use std::path::Path;

use serde_json::Value;

use super::{FormatError, Frame, json_frames, positive, rows_3x4};
use crate::geom::{Pinhole, affine_from_rows};

pub(super) fn read(path: &Path) -> Result<Vec<Frame>, FormatError> {
    let (_, frames) = json_frames(path)?;
    let root = path.parent().unwrap_or(Path::new("."));
    frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let bad = |why: String| FormatError::invalid(path, format!("frames[{i}]: {why}"));
            let num = |key: &str| {
                f.get(key)
                    .and_then(Value::as_f64)
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| bad(format!("`{key}` is missing or not a number")))
            };
            let file = f
                .get("file")
                .and_then(Value::as_str)
                .ok_or_else(|| bad("`file` is missing".into()))?;
            let rows = rows_3x4(f.get("c2w"), "c2w").map_err(bad)?;
            let (width, height) = (num("width")?, num("height")?);
            if width < 1.0
                || height < 1.0
                || width > f64::from(u32::MAX)
                || height > f64::from(u32::MAX)
            {
                return Err(bad(format!("size {width}x{height} is invalid")));
            }
            let (fx, fy) = (num("fx")?, num("fy")?);
            if fx <= 0.0 || fy <= 0.0 {
                return Err(bad(format!("`fx` and `fy` must be > 0, got {fx} and {fy}")));
            }
            let k = |key: &str| {
                f.get("distortion")
                    .and_then(|d| d.get(key))
                    .and_then(Value::as_f64)
                    .unwrap_or(0.0)
            };
            let distortion = [k("k1"), k("k2"), k("p1"), k("p2"), k("k3")];
            let distortion = if distortion.iter().all(|v| *v == 0.0) {
                Vec::new()
            } else {
                distortion.to_vec()
            };
            Ok(Frame {
                path: root.join(file),
                intrinsics: Some(Pinhole {
                    fx,
                    fy,
                    cx: num("cx")?,
                    cy: num("cy")?,
                    width: width as u32,
                    height: height as u32,
                    distortion,
                }),
                world_from_camera: Some(affine_from_rows(&rows)),
                near: f.get("near").and_then(Value::as_f64).and_then(positive),
            })
        })
        .collect()
}
