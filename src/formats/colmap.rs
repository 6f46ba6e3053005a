//! COLMAP models: `cameras` and `images`, as `.txt` or `.bin`.
//!
//! COLMAP puts the centre of the top-left pixel at (0.5, 0.5), so 0.5 is
//! subtracted from the principal point. Poses are `camera_from_world` quaternions.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::{FormatError, Frame, read_text};
use crate::geom::{Pinhole, world_from_colmap};

/// The folder holding the model: `sparse/0`, `sparse` or `root` itself.
pub(super) fn model_dir(root: &Path) -> Option<PathBuf> {
    [root.join("sparse/0"), root.join("sparse"), root.to_owned()]
        .into_iter()
        .find(|d| {
            ["cameras.bin", "cameras.txt"]
                .iter()
                .any(|f| d.join(f).is_file())
        })
}

struct Image {
    qvec: [f64; 4],
    tvec: [f64; 3],
    camera_id: u32,
    name: String,
}

pub(super) fn read(root: &Path, images: &Path) -> Result<Vec<Frame>, FormatError> {
    let Some(dir) = model_dir(root) else {
        return Err(FormatError::invalid(
            root,
            "no COLMAP model (cameras.bin or cameras.txt) in sparse/0, sparse or the folder",
        ));
    };
    let (cameras_file, images_file, cameras, mut list) = if dir.join("cameras.bin").is_file() {
        let (c, i) = (dir.join("cameras.bin"), dir.join("images.bin"));
        let (cameras, list) = (read_cameras_bin(&c)?, read_images_bin(&i)?);
        (c, i, cameras, list)
    } else {
        let (c, i) = (dir.join("cameras.txt"), dir.join("images.txt"));
        let (cameras, list) = (read_cameras_txt(&c)?, read_images_txt(&i)?);
        (c, i, cameras, list)
    };
    list.sort_by(|a, b| a.name.cmp(&b.name));
    list.into_iter()
        .map(|img| {
            let Some(cam) = cameras.get(&img.camera_id) else {
                return Err(FormatError::invalid(
                    &images_file,
                    format!(
                        "image {} uses camera {}, which {} does not define",
                        img.name,
                        img.camera_id,
                        cameras_file.display()
                    ),
                ));
            };
            Ok(Frame {
                path: images.join(&img.name),
                intrinsics: Some(cam.clone()),
                world_from_camera: Some(world_from_colmap(img.qvec, img.tvec)),
                near: None,
            })
        })
        .collect()
}

/// Number of parameters of each supported COLMAP camera model, by name and by binary id.
const MODELS: &[(&str, i32, usize)] = &[
    ("SIMPLE_PINHOLE", 0, 3),
    ("PINHOLE", 1, 4),
    ("SIMPLE_RADIAL", 2, 4),
    ("RADIAL", 3, 5),
    ("OPENCV", 4, 8),
];

/// Intrinsics of a COLMAP camera model from its parameters.
fn pinhole(model: &str, width: u32, height: u32, p: &[f64]) -> Result<Pinhole, String> {
    let Some(&(_, _, n)) = MODELS.iter().find(|m| m.0 == model) else {
        return Err(format!(
            "camera model {model} is not supported (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV are)"
        ));
    };
    if p.len() != n {
        return Err(format!(
            "camera model {model} takes {n} parameters, found {}",
            p.len()
        ));
    }
    let (fx, fy, cx, cy, distortion) = match model {
        "SIMPLE_PINHOLE" => (p[0], p[0], p[1], p[2], vec![]),
        "PINHOLE" => (p[0], p[1], p[2], p[3], vec![]),
        "SIMPLE_RADIAL" => (p[0], p[0], p[1], p[2], vec![p[3], 0.0, 0.0, 0.0, 0.0]),
        "RADIAL" => (p[0], p[0], p[1], p[2], vec![p[3], p[4], 0.0, 0.0, 0.0]),
        _ => (p[0], p[1], p[2], p[3], vec![p[4], p[5], p[6], p[7], 0.0]),
    };
    let finite = p.iter().all(|v| v.is_finite());
    if !(finite && fx > 0.0 && fy > 0.0 && width > 0 && height > 0) {
        return Err(format!(
            "camera {model} {width}x{height} has invalid parameters {p:?}"
        ));
    }
    Ok(Pinhole {
        fx,
        fy,
        cx: cx - 0.5,
        cy: cy - 0.5,
        width,
        height,
        distortion,
    })
}

fn read_cameras_txt(path: &Path) -> Result<BTreeMap<u32, Pinhole>, FormatError> {
    let text = read_text(path)?;
    let mut cameras = BTreeMap::new();
    for (n, line) in data_lines(&text) {
        let bad = |why: &str| FormatError::invalid(path, format!("line {n}: {why}"));
        let f: Vec<&str> = line.split_whitespace().collect();
        let [id, model, w, h, params @ ..] = &f[..] else {
            return Err(bad("expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS"));
        };
        let id: u32 = id.parse().map_err(|_| bad("bad camera id"))?;
        let w: u32 = w.parse().map_err(|_| bad("bad width"))?;
        let h: u32 = h.parse().map_err(|_| bad("bad height"))?;
        let params: Vec<f64> = params
            .iter()
            .map(|v| v.parse())
            .collect::<Result<_, _>>()
            .map_err(|_| bad("bad parameter"))?;
        let cam = pinhole(model, w, h, &params).map_err(|e| bad(&e))?;
        cameras.insert(id, cam);
    }
    Ok(cameras)
}

fn read_images_txt(path: &Path) -> Result<Vec<Image>, FormatError> {
    let text = read_text(path)?;
    let mut images = Vec::new();
    // Each image takes two lines; the second (its 2-D points) may be empty, so
    // comments are skipped but blank lines are not.
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.starts_with('#'));
    while let Some((n, line)) = lines.next() {
        if line.trim().is_empty() {
            continue;
        }
        let bad = |why: &str| FormatError::invalid(path, format!("line {}: {why}", n + 1));
        let f: Vec<&str> = line.split_whitespace().collect();
        let [_, qw, qx, qy, qz, tx, ty, tz, cam, name @ ..] = &f[..] else {
            return Err(bad("expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"));
        };
        let num = |s: &str| {
            s.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| bad("bad number"))
        };
        images.push(Image {
            qvec: [num(qw)?, num(qx)?, num(qy)?, num(qz)?],
            tvec: [num(tx)?, num(ty)?, num(tz)?],
            camera_id: cam.parse().map_err(|_| bad("bad camera id"))?,
            name: name.join(" "),
        });
        lines.next();
    }
    Ok(images)
}

fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

/// A cursor over a binary COLMAP file that names the file in every error.
struct Bin<'a> {
    bytes: &'a [u8],
    at: usize,
    path: &'a Path,
}

impl Bin<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], FormatError> {
        let end = self.at.checked_add(n).filter(|e| *e <= self.bytes.len());
        let Some(end) = end else {
            return Err(FormatError::invalid(
                self.path,
                format!("truncated at byte {}", self.at),
            ));
        };
        let out = &self.bytes[self.at..end];
        self.at = end;
        Ok(out)
    }
    fn u64(&mut self) -> Result<u64, FormatError> {
        let b = self.take(8)?;
        Ok(u64::from_le_bytes([
            b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7],
        ]))
    }
    fn u32(&mut self) -> Result<u32, FormatError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn f64(&mut self) -> Result<f64, FormatError> {
        Ok(f64::from_bits(self.u64()?))
    }
    /// A count that must fit in what is left of the file at `min_bytes` each.
    fn count(&mut self, min_bytes: usize) -> Result<usize, FormatError> {
        let n = self.u64()?;
        let left = (self.bytes.len() - self.at) as u64;
        if n.saturating_mul(min_bytes as u64) > left {
            return Err(FormatError::invalid(
                self.path,
                format!("count {n} at byte {} exceeds the file", self.at - 8),
            ));
        }
        Ok(n as usize)
    }
}

fn read_bin(path: &Path) -> Result<Vec<u8>, FormatError> {
    std::fs::read(path).map_err(|e| FormatError::io(path, e))
}

fn read_cameras_bin(path: &Path) -> Result<BTreeMap<u32, Pinhole>, FormatError> {
    let bytes = read_bin(path)?;
    let mut b = Bin {
        bytes: &bytes,
        at: 0,
        path,
    };
    let mut cameras = BTreeMap::new();
    for _ in 0..b.count(24)? {
        let id = b.u32()?;
        let model_id = b.u32()? as i32;
        let Some(&(model, _, n)) = MODELS.iter().find(|m| m.1 == model_id) else {
            return Err(FormatError::invalid(
                path,
                format!("camera {id}: model id {model_id} is not supported"),
            ));
        };
        let w =
            u32::try_from(b.u64()?).map_err(|_| FormatError::invalid(path, "width too large"))?;
        let h =
            u32::try_from(b.u64()?).map_err(|_| FormatError::invalid(path, "height too large"))?;
        let params: Vec<f64> = (0..n).map(|_| b.f64()).collect::<Result<_, _>>()?;
        let cam = pinhole(model, w, h, &params)
            .map_err(|why| FormatError::invalid(path, format!("camera {id}: {why}")))?;
        cameras.insert(id, cam);
    }
    Ok(cameras)
}

fn read_images_bin(path: &Path) -> Result<Vec<Image>, FormatError> {
    let bytes = read_bin(path)?;
    let mut b = Bin {
        bytes: &bytes,
        at: 0,
        path,
    };
    let mut images = Vec::new();
    for _ in 0..b.count(73)? {
        let _id = b.u32()?;
        let qvec = [b.f64()?, b.f64()?, b.f64()?, b.f64()?];
        let tvec = [b.f64()?, b.f64()?, b.f64()?];
        if qvec.iter().chain(&tvec).any(|v| !v.is_finite()) {
            return Err(FormatError::invalid(
                path,
                format!("non-finite pose at byte {}", b.at),
            ));
        }
        let camera_id = b.u32()?;
        let rest = &b.bytes[b.at..];
        let Some(len) = rest.iter().position(|&c| c == 0) else {
            return Err(FormatError::invalid(path, "unterminated image name"));
        };
        let name = String::from_utf8(rest[..len].to_vec())
            .map_err(|_| FormatError::invalid(path, "image name is not UTF-8"))?;
        b.at += len + 1;
        let points = b.count(24)?;
        b.take(points * 24)?;
        images.push(Image {
            qvec,
            tvec,
            camera_id,
            name,
        });
    }
    Ok(images)
}
