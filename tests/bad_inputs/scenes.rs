//! Scenes that cannot give a triplet: 0, 1 or 2 images, identical images, textureless
//! images, images with no overlap. Each error names the folder or says why no triplet.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

use std::path::PathBuf;

use sanerf::synth::{Scene, SceneSpec};

use super::Fixture;

const W: u32 = 96;
const H: u32 = 72;

/// View 0 of a synthetic scene whose textures come from `seed`.
fn view(seed: u64) -> image::RgbImage {
    let scene = Scene::new(SceneSpec {
        views: 3,
        width: W,
        height: H,
        seed,
        ..SceneSpec::default()
    });
    image::RgbImage::from_raw(W, H, scene.image(0)).unwrap()
}

#[test]
fn scenes_without_a_triplet_fail_cleanly() {
    let fx = Fixture::new("bad_scenes");
    let folder = |name: &str, images: &[image::RgbImage]| -> PathBuf {
        let d = fx.dir.join(name).join("images");
        std::fs::create_dir_all(&d).unwrap();
        for (i, img) in images.iter().enumerate() {
            img.save(d.join(format!("{i:03}.png"))).unwrap();
        }
        d
    };
    let a = view(1);
    let flat = image::RgbImage::from_pixel(W, H, image::Rgb([128, 128, 128]));
    let apart: Vec<_> = (10..14).map(view).collect();
    let scenes = [
        ("no images", "empty", folder("empty", &[])),
        (
            "one image",
            "1 image",
            folder("one", std::slice::from_ref(&a)),
        ),
        (
            "two images",
            "2 image",
            folder("two", &[a.clone(), view(2)]),
        ),
        (
            "all images identical",
            "no usable triplet",
            folder("same", &[a.clone(), a.clone(), a.clone(), a]),
        ),
        (
            "textureless images",
            "textureless",
            folder("flat", &[flat.clone(), flat.clone(), flat]),
        ),
        ("no overlap", "no usable triplet", folder("apart", &apart)),
    ];
    let mut cases = Vec::new();
    for (i, (name, names, scene)) in scenes.into_iter().enumerate() {
        let pipe = fx.pipeline(&format!("s{i}"), &scene, "fx = 80.0");
        let args = fx.args(&pipe, &["--until", "reference_frame"]);
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        cases.push(super::Case::run(name, names, &a));
    }
    fx.check(cases);
}
