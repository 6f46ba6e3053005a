//! Builders of the Foxglove messages that carry rendered images and 3D points, shared by
//! the training stages and the tools.

use foxglove::messages::packed_element_field::NumericType;
use foxglove::messages::{PackedElementField, PointCloud, RawImage};
use glam::Vec3;

/// Colours in [0, 1] as 8-bit values (clamped, rounded).
pub fn to_rgb8(rgb: &[Vec3]) -> Vec<u8> {
    rgb.iter()
        .flat_map(|c| {
            c.to_array()
                .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
        })
        .collect()
}

/// An `rgb8` image of `w x h` colours in [0, 1], row by row.
pub fn rgb8_image(rgb: &[Vec3], w: u32, h: u32, frame_id: String) -> RawImage {
    rgb8_raw_image(to_rgb8(rgb), w, h, frame_id)
}

/// An `rgb8` image of `w x h` pixels given as bytes (`r g b` per pixel, row by row).
pub fn rgb8_raw_image(rgb: Vec<u8>, w: u32, h: u32, frame_id: String) -> RawImage {
    RawImage {
        timestamp: None,
        frame_id,
        width: w,
        height: h,
        encoding: "rgb8".to_owned(),
        step: w * 3,
        data: rgb.into(),
    }
}

/// Bytes a point of [`point_cloud`]: `x y z` as f32, then `red green blue alpha` as u8.
pub const POINT_STRIDE: u32 = 16;

/// Coloured points (colours in [0, 1]) in `frame_id`: per point `x y z` (f32, little-endian)
/// and `red green blue alpha` (u8), [`POINT_STRIDE`] bytes.
///
/// # Panics
/// When `points` and `colours` differ in length.
pub fn point_cloud(points: &[Vec3], colours: &[Vec3], frame_id: &str) -> PointCloud {
    assert_eq!(points.len(), colours.len(), "a colour per point");
    let field = |name: &str, offset: u32, t: NumericType| PackedElementField {
        name: name.to_owned(),
        offset,
        r#type: t as i32,
    };
    let mut data = Vec::with_capacity(points.len() * POINT_STRIDE as usize);
    for (p, c) in points.iter().zip(to_rgb8(colours).chunks_exact(3)) {
        for v in p.to_array() {
            data.extend_from_slice(&v.to_le_bytes());
        }
        data.extend_from_slice(c);
        data.push(255);
    }
    PointCloud {
        timestamp: None,
        frame_id: frame_id.to_owned(),
        pose: None,
        point_stride: POINT_STRIDE,
        fields: vec![
            field("x", 0, NumericType::Float32),
            field("y", 4, NumericType::Float32),
            field("z", 8, NumericType::Float32),
            field("red", 12, NumericType::Uint8),
            field("green", 13, NumericType::Uint8),
            field("blue", 14, NumericType::Uint8),
            field("alpha", 15, NumericType::Uint8),
        ],
        data: data.into(),
    }
}

/// The points of a [`point_cloud`] message: `(x y z, rgb8)` per point.
pub fn read_point_cloud(cloud: &PointCloud) -> Vec<(Vec3, [u8; 3])> {
    cloud
        .data
        .chunks_exact(cloud.point_stride.max(1) as usize)
        .filter(|c| c.len() >= POINT_STRIDE as usize)
        .map(|c| {
            let f = |k: usize| f32::from_le_bytes([c[k], c[k + 1], c[k + 2], c[k + 3]]);
            (Vec3::new(f(0), f(4), f(8)), [c[12], c[13], c[14]])
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_cloud_reads_back_its_points_and_colours() {
        let points = [Vec3::new(1.5, -2.0, 3.25), Vec3::new(0.0, 1e-3, -7.0)];
        let colours = [Vec3::new(1.0, 0.5, 0.0), Vec3::new(2.0, -1.0, 0.2)];
        let cloud = point_cloud(&points, &colours, "reference");
        assert_eq!(cloud.data.len(), 2 * POINT_STRIDE as usize);
        let back = read_point_cloud(&cloud);
        assert_eq!(back[0], (points[0], [255, 128, 0]));
        assert_eq!(back[1], (points[1], [255, 0, 51]));
        let names: Vec<&str> = cloud.fields.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, ["x", "y", "z", "red", "green", "blue", "alpha"]);
    }
}
