//! Image files: corrupt, truncated, mislabelled, of unsupported kinds, too small, too
//! large, unreadable. Each error names the file.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

use std::io::Cursor;
use std::os::unix::ffi::OsStrExt;
use std::path::{Path, PathBuf};

use super::Fixture;
use super::common::Synthetic;

fn encode(img: &image::DynamicImage, format: image::ImageFormat) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), format).unwrap();
    out
}

/// A PNG whose header declares `w`x`h` pixels, with almost no data.
fn png_declaring(w: u32, h: u32) -> Vec<u8> {
    let chunk = |kind: &[u8], data: &[u8]| {
        let mut c = (data.len() as u32).to_be_bytes().to_vec();
        let mut body = kind.to_vec();
        body.extend(data);
        c.extend(&body);
        c.extend(crc32(&body).to_be_bytes());
        c
    };
    let mut ihdr = w.to_be_bytes().to_vec();
    ihdr.extend(h.to_be_bytes());
    ihdr.extend([8, 2, 0, 0, 0]);
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    out.extend(chunk(b"IHDR", &ihdr));
    out.extend(chunk(
        b"IDAT",
        &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
    ));
    out.extend(chunk(b"IEND", &[]));
    out
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

#[test]
fn bad_images_fail_cleanly() {
    let fx = Fixture::new("bad_images");
    let dir = &fx.dir;
    // A three-image poses.json scene whose `file` is replaced by `bytes`.
    let scene_with = |name: &str, file: &str, bytes: &[u8]| -> PathBuf {
        let s = dir.join(name);
        Synthetic::new(3, 16, 12).write_poses_json(&s);
        std::fs::write(s.join("images").join(file), bytes).unwrap();
        s
    };
    // A plain folder of three good PNGs plus `extra` (written by `write`).
    let folder_with = |name: &str, write: &dyn Fn(&Path)| -> PathBuf {
        let s = dir.join(name);
        Synthetic::new(3, 16, 12).write_images(&s);
        write(&s.join("images"));
        s.join("images")
    };
    let img = image::DynamicImage::ImageRgb8(Synthetic::new(1, 16, 12).image(0));
    let mut jpeg = encode(&img, image::ImageFormat::Jpeg);
    jpeg.truncate(jpeg.len() / 2);
    let corrupt_jpeg = dir.join("corrupt_jpeg");
    std::fs::create_dir_all(&corrupt_jpeg).unwrap();
    std::fs::write(corrupt_jpeg.join("a.jpg"), &jpeg).unwrap();
    std::fs::write(corrupt_jpeg.join("b.jpg"), &jpeg).unwrap();
    std::fs::write(corrupt_jpeg.join("c.jpg"), &jpeg).unwrap();
    let mut png = encode(&img, image::ImageFormat::Png);
    png.truncate(png.len() * 2 / 3);
    let mut flipped = encode(&img, image::ImageFormat::Png);
    let mid = flipped.len() / 2;
    for b in &mut flipped[mid..mid + 16] {
        *b ^= 0x5a;
    }
    let gif = fixture("animated.gif");
    let tiny = encode(
        &image::DynamicImage::ImageRgb8(image::RgbImage::new(1, 1)),
        image::ImageFormat::Png,
    );
    let thin = encode(
        &image::DynamicImage::ImageRgb8(image::RgbImage::new(640, 4)),
        image::ImageFormat::Png,
    );
    let mixed = dir.join("mixed");
    Synthetic::new(3, 16, 12).write_poses_json(&mixed);
    Synthetic::new(1, 20, 12)
        .image(0)
        .save(mixed.join("images/001.png"))
        .unwrap();
    let scenes = [
        ("corrupt jpeg", "a.jpg", corrupt_jpeg),
        (
            "truncated png",
            "001.png",
            scene_with("tpng", "001.png", &png),
        ),
        (
            "png with a corrupt chunk",
            "002.png",
            scene_with("cpng", "002.png", &flipped),
        ),
        (
            "zero-byte file",
            "001.png",
            scene_with("zb", "001.png", b""),
        ),
        (
            "text named .png",
            "002.png",
            scene_with("tp", "002.png", b"not a png\n"),
        ),
        (
            "animated gif named .png",
            "000.png",
            scene_with("gp", "000.png", &gif),
        ),
        ("1x1 image", "001.png", scene_with("one", "001.png", &tiny)),
        (
            "4 pixels high",
            "001.png",
            scene_with("thin", "001.png", &thin),
        ),
        (
            "png declaring 100000x100000",
            "002.png",
            scene_with("huge", "002.png", &png_declaring(100_000, 100_000)),
        ),
        ("mixed sizes", "001.png", mixed),
        (
            "symlink loop",
            "loop.png",
            folder_with("loop", &|d| {
                std::os::unix::fs::symlink("loop.png", d.join("loop.png")).unwrap();
            }),
        ),
        (
            "corrupt file with a non-UTF-8 name",
            "\u{fffd}\u{fffd}.png",
            folder_with("nonutf", &|d| {
                let name = std::ffi::OsStr::from_bytes(b"\xff\xfe.png");
                std::fs::write(d.join(name), b"garbage").unwrap();
            }),
        ),
        (
            "dangling symlink",
            "gone.png",
            folder_with("dangling", &|d| {
                std::os::unix::fs::symlink("nowhere.png", d.join("gone.png")).unwrap();
            }),
        ),
    ];
    let mut cases = Vec::new();
    for (i, (name, names, scene)) in scenes.into_iter().enumerate() {
        let pipe = fx.pipeline(&format!("i{i}"), &scene, "fx = 10.0");
        cases.push(fx.case(name, names, &pipe));
    }
    // An unreadable file. Permissions do not bind root, so as root (CI) the case runs as
    // the user nobody (setpriv, util-linux), writing its run into a folder open to it.
    let locked = folder_with("locked", &|d| {
        std::fs::write(d.join("locked.png"), encode(&img, image::ImageFormat::Png)).unwrap();
    });
    let locked_file = locked.join("locked.png");
    let mode = |p: &Path, m: u32| {
        std::fs::set_permissions(p, std::os::unix::fs::PermissionsExt::from_mode(m)).unwrap();
    };
    mode(&locked_file, 0o000);
    let pipe = fx.pipeline("ilocked", &locked, "fx = 10.0");
    if std::fs::read(&locked_file).is_err() {
        cases.push(fx.case("unreadable file", "locked.png", &pipe));
    } else if nobody_can(&["-r", &pipe]) && nobody_can(&["-x", env!("CARGO_BIN_EXE_sanerf-run")]) {
        let open = dir.join("open_to_nobody");
        std::fs::create_dir_all(&open).unwrap();
        mode(&open, 0o777);
        let mut command = std::process::Command::new("/usr/bin/setpriv");
        command
            .args(["--reuid=65534", "--regid=65534", "--clear-groups"])
            .arg(env!("CARGO_BIN_EXE_sanerf-run"))
            .args([pipe.as_str(), "--run-dir"])
            .arg(open.join("run"))
            .env("RUST_LOG", "warn");
        cases.push(super::Case {
            name: "unreadable file (as nobody)",
            names: "locked.png".into(),
            command,
        });
    } else {
        eprintln!(
            "unreadable file: skipped (root reads it, and the user nobody cannot reach the test's files)"
        );
    }
    fx.check(cases);
}

/// Whether `test ARGS` succeeds as the user nobody (so that a case can run as nobody).
fn nobody_can(args: &[&str]) -> bool {
    std::process::Command::new("/usr/bin/setpriv")
        .args([
            "--reuid=65534",
            "--regid=65534",
            "--clear-groups",
            "/usr/bin/test",
        ])
        .args(args)
        .status()
        .is_ok_and(|s| s.success())
}

/// Images that are unusual but valid decode to the right pixels, not an error.
#[test]
fn unusual_but_valid_images_are_read() {
    use sanerf::formats::image_file::{AlphaMode, decode};
    let img = Synthetic::new(1, 16, 12).image(0);
    // JPEG content named .png: the content decides.
    let jpeg = encode(
        &image::DynamicImage::ImageRgb8(img.clone()),
        image::ImageFormat::Jpeg,
    );
    let d = decode(&jpeg, Path::new("really_a_jpeg.png"), AlphaMode::White).unwrap();
    assert_eq!(d.rgb.dimensions(), (16, 12));
    // 16-bit RGB PNG: each value scaled to 8 bits exactly.
    let wide = image::ImageBuffer::<image::Rgb<u16>, _>::from_fn(16, 12, |x, y| {
        let p = img.get_pixel(x, y).0;
        image::Rgb(p.map(|v| u16::from(v) * 257))
    });
    let d = decode(
        &encode(
            &image::DynamicImage::ImageRgb16(wide),
            image::ImageFormat::Png,
        ),
        Path::new("wide.png"),
        AlphaMode::White,
    )
    .unwrap();
    assert_eq!(d.rgb, img, "16-bit PNG");
    // CMYK JPEG (as Photoshop writes for print): decoded to RGB of the same size.
    let cmyk = fixture("cmyk_8x8.jpg");
    let d = decode(&cmyk, Path::new("cmyk.jpg"), AlphaMode::White).unwrap();
    assert_eq!(d.rgb.dimensions(), (8, 8));
    // A file name that is not UTF-8 (Linux allows any bytes but / and NUL).
    let dir = super::common::temp_dir("non_utf8_name");
    let scene = dir.join("scene");
    Synthetic::new(3, 16, 12).write_images(&scene);
    let images = scene.join("images");
    std::fs::rename(
        images.join("001.png"),
        images.join(std::ffi::OsStr::from_bytes(b"\xff\xfe.png")),
    )
    .unwrap();
    let pipe = super::common::pipeline(&dir, &images, "fx = 10.0");
    super::common::run_ok(&[
        pipe.to_str().unwrap(),
        "--run-dir",
        dir.join("run").to_str().unwrap(),
    ]);
}

/// A file of `tests/fixtures/images` (made by its `make.py`).
fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/images")
            .join(name),
    )
    .unwrap()
}
