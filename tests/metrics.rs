//! PSNR and SSIM against scikit-image: `tests/fixtures/metrics/metrics_check.json` was made by
//! `python shared/baselines/metrics_check.py tests/fixtures/metrics/fern_crop.png` (scikit-image
//! 0.25 in a venv). Its `shift_1px` (np.roll by one column) and `gain_0.9` cases are rebuilt
//! here exactly; its noise case uses numpy's RNG and is not. Tolerance: 1e-4 (issue #6).
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

use sanerf::metrics::{ImageF, psnr, ssim};

fn fixture() -> (ImageF, serde_json::Value) {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/metrics");
    let img = image::open(dir.join("fern_crop.png")).unwrap().to_rgb8();
    let (w, h) = (img.width() as usize, img.height() as usize);
    let json =
        serde_json::from_str(&std::fs::read_to_string(dir.join("metrics_check.json")).unwrap())
            .unwrap();
    (ImageF::from_u8(w, h, 3, img.as_raw()), json)
}

fn shifted(img: &ImageF) -> ImageF {
    let (w, c) = (img.width, img.channels);
    let mut out = img.clone();
    for y in 0..img.height {
        for x in 0..w {
            let src = (x + w - 1) % w;
            for k in 0..c {
                out.data[(y * w + x) * c + k] = img.data[(y * w + src) * c + k];
            }
        }
    }
    out
}

#[test]
fn psnr_and_ssim_match_scikit_image() {
    let (img, json) = fixture();
    let gain = ImageF {
        data: img.data.iter().map(|v| v * 0.9).collect(),
        ..img.clone()
    };
    for (name, other) in [("shift_1px", shifted(&img)), ("gain_0.9", gain)] {
        let case = &json["cases"][name];
        let want_psnr = case["psnr_skimage"].as_f64().unwrap();
        let want_ssim = case["ssim_skimage_gauss"].as_f64().unwrap();
        let (got_psnr, got_ssim) = (psnr(&img.data, &other.data), ssim(&img, &other));
        assert!(
            (got_psnr - want_psnr).abs() < 1e-4,
            "{name}: psnr {got_psnr} vs scikit-image {want_psnr}"
        );
        assert!(
            (got_ssim - want_ssim).abs() < 1e-4,
            "{name}: ssim {got_ssim} vs scikit-image {want_ssim}"
        );
        eprintln!(
            "{name}: psnr {got_psnr:.9} ({want_psnr:.9}), ssim {got_ssim:.9} ({want_ssim:.9})"
        );
    }
}
