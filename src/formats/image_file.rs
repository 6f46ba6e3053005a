//! Decoding one image file: JPEG or PNG, 8 or 16 bit, grey, RGB or RGBA, with
//! its EXIF orientation applied, to 8-bit RGB.

use std::io::Cursor;
use std::path::Path;

use image::{DynamicImage, ImageDecoder, RgbImage};
use serde::{Deserialize, Serialize};

use super::FormatError;

/// The most pixels an image may declare (a 200-megapixel photo decodes to 600 MB of RGB).
pub const MAX_PIXELS: u64 = 200_000_000;

/// How an alpha channel becomes RGB.
#[derive(Serialize, Deserialize, Debug, Clone, Copy, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum AlphaMode {
    /// Composite over white (as nerf-pytorch's `white_bkgd`).
    #[default]
    White,
    /// Composite over black.
    Black,
    /// Drop the alpha channel.
    Ignore,
}

/// A decoded image.
#[derive(Debug, Clone)]
pub struct Decoded {
    /// 8-bit RGB pixels, upright.
    pub rgb: RgbImage,
    /// Focal length in pixels of `rgb` from EXIF `FocalLengthIn35mmFilm`, when present.
    pub exif_focal_px: Option<f64>,
}

/// Decodes the bytes of the image file `path` (the path only labels errors).
///
/// # Errors
/// [`FormatError::Invalid`] naming the file when it is empty, not an image, or corrupt.
pub fn decode(bytes: &[u8], path: &Path, alpha: AlphaMode) -> Result<Decoded, FormatError> {
    if bytes.is_empty() {
        return Err(FormatError::invalid(path, "the file is empty (0 bytes)"));
    }
    let bad =
        |e: image::ImageError| FormatError::invalid(path, format!("cannot decode the image: {e}"));
    let reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| FormatError::io(path, e))?;
    let Some(format) = reader.format() else {
        return Err(FormatError::invalid(
            path,
            "not a JPEG or PNG image (unrecognised content)",
        ));
    };
    if !matches!(format, image::ImageFormat::Jpeg | image::ImageFormat::Png) {
        return Err(FormatError::invalid(
            path,
            format!("{format:?} images are not supported (JPEG and PNG are)"),
        ));
    }
    let mut decoder = reader.into_decoder().map_err(bad)?;
    let (w, h) = decoder.dimensions();
    if u64::from(w) * u64::from(h) > MAX_PIXELS {
        return Err(FormatError::invalid(
            path,
            format!(
                "the header declares {w}x{h} pixels, over the limit of {} megapixels",
                MAX_PIXELS / 1_000_000
            ),
        ));
    }
    let orientation = decoder.orientation().map_err(bad)?;
    let exif = decoder.exif_metadata().ok().flatten();
    let mut img = DynamicImage::from_decoder(decoder).map_err(bad)?;
    img.apply_orientation(orientation);
    if img.width() == 0 || img.height() == 0 {
        return Err(FormatError::invalid(path, "the image has no pixels"));
    }
    let rgb = to_rgb8(&img, alpha);
    let exif_focal_px = exif.and_then(|raw| focal_from_exif(raw, rgb.width().max(rgb.height())));
    Ok(Decoded { rgb, exif_focal_px })
}

fn to_rgb8(img: &DynamicImage, alpha: AlphaMode) -> RgbImage {
    if !img.color().has_alpha() || alpha == AlphaMode::Ignore {
        return img.to_rgb8();
    }
    let background = if alpha == AlphaMode::White { 1.0 } else { 0.0 };
    let rgba = img.to_rgba32f();
    let mut out = RgbImage::new(img.width(), img.height());
    for (dst, src) in out.pixels_mut().zip(rgba.pixels()) {
        let a = src[3].clamp(0.0, 1.0);
        for c in 0..3 {
            let v = src[c].clamp(0.0, 1.0) * a + background * (1.0 - a);
            dst[c] = (v * 255.0).round() as u8;
        }
    }
    out
}

/// Focal length in pixels from a 35 mm-equivalent focal length (36 mm film width on the long side).
fn focal_from_exif(raw: Vec<u8>, long_side_px: u32) -> Option<f64> {
    let exif = exif::Reader::new().read_raw(raw).ok()?;
    let field = exif.get_field(exif::Tag::FocalLengthIn35mmFilm, exif::In::PRIMARY)?;
    let mm = f64::from(field.value.get_uint(0)?);
    (mm > 0.0).then(|| mm / 36.0 * f64::from(long_side_px))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(img: &DynamicImage) -> Vec<u8> {
        let mut out = Vec::new();
        img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    }

    #[test]
    fn sixteen_bit_grey_becomes_rgb8() -> Result<(), Box<dyn std::error::Error>> {
        let img = DynamicImage::ImageLuma16(image::ImageBuffer::from_fn(3, 2, |x, _| {
            image::Luma([[0u16, 32_896, 65_535][x as usize]])
        }));
        let d = decode(&png(&img), Path::new("g16.png"), AlphaMode::White)?;
        assert_eq!(d.rgb.get_pixel(0, 0).0, [0, 0, 0]);
        assert_eq!(d.rgb.get_pixel(1, 0).0, [128, 128, 128]);
        assert_eq!(d.rgb.get_pixel(2, 1).0, [255, 255, 255]);
        Ok(())
    }

    #[test]
    fn alpha_composites_over_white() -> Result<(), Box<dyn std::error::Error>> {
        let img = DynamicImage::ImageRgba8(image::ImageBuffer::from_pixel(
            2,
            2,
            image::Rgba([0, 0, 0, 0]),
        ));
        let d = decode(&png(&img), Path::new("a.png"), AlphaMode::White)?;
        assert_eq!(d.rgb.get_pixel(1, 1).0, [255, 255, 255]);
        let d = decode(&png(&img), Path::new("a.png"), AlphaMode::Ignore)?;
        assert_eq!(d.rgb.get_pixel(1, 1).0, [0, 0, 0]);
        Ok(())
    }

    #[test]
    fn text_is_not_an_image() {
        let err = decode(b"hello, not a png", Path::new("fake.png"), AlphaMode::White).map(|_| ());
        let Err(e) = err else { panic!("decoded text") };
        assert!(e.to_string().contains("fake.png"), "{e}");
    }
}
