//! LLFF scenes: `poses_bounds.npy` (N x 17) beside an image folder.

use std::path::{Path, PathBuf};

use super::{FormatError, Frame, list_images, npy, positive};
use crate::geom::{Pinhole, affine_from_rows, opencv_from_llff};

/// Reads `root/poses_bounds.npy` and pairs its rows with the sorted images in `images`.
pub(super) fn read(root: &Path, images: &Path) -> Result<Vec<Frame>, FormatError> {
    let npy_path = root.join("poses_bounds.npy");
    let bytes = std::fs::read(&npy_path).map_err(|e| FormatError::io(&npy_path, e))?;
    let array = npy::parse_npy_2d(&bytes, &npy_path)?;
    if array.cols != 17 {
        return Err(FormatError::invalid(
            &npy_path,
            format!("expected N x 17, found {} x {}", array.rows, array.cols),
        ));
    }
    let files: Vec<PathBuf> = list_images(images)?;
    if files.len() != array.rows {
        return Err(FormatError::invalid(
            &npy_path,
            format!(
                "has {} poses but {} has {} images",
                array.rows,
                images.display(),
                files.len()
            ),
        ));
    }
    files
        .into_iter()
        .enumerate()
        .map(|(i, path)| {
            let r = array.row(i);
            // Row-major 3x5: [down, right, back, C, (H, W, f)], then (near, far).
            let rows = [
                [r[0], r[1], r[2], r[3]],
                [r[5], r[6], r[7], r[8]],
                [r[10], r[11], r[12], r[13]],
            ];
            super::rotation_check(&rows)
                .map_err(|why| FormatError::invalid(&npy_path, format!("row {i}: {why}")))?;
            let (hwf_w, hwf_f) = (r[9], r[14]);
            if hwf_w <= 0.0 || hwf_f <= 0.0 {
                return Err(FormatError::invalid(
                    &npy_path,
                    format!("row {i}: width {hwf_w} and focal {hwf_f} must be > 0"),
                ));
            }
            let (width, height) = image::image_dimensions(&path).map_err(|e| {
                FormatError::invalid(&path, format!("cannot read the image size: {e}"))
            })?;
            // focal_in_images = hwf[2] * width_of_images / hwf[1] (shared/data/README.md).
            let focal = hwf_f * f64::from(width) / hwf_w;
            Ok(Frame {
                path,
                intrinsics: Some(Pinhole::centred(focal, width, height)),
                world_from_camera: Some(opencv_from_llff(&affine_from_rows(&rows))),
                near: positive(r[15]),
            })
        })
        .collect()
}
