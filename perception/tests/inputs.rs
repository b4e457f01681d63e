//! Untrusted files: object descriptions, camera files and images give clear errors, never panics.

use perception::camera::Camera;
use perception::description::ObjectDescription;

const GOOD_CAMERA: &str = "width_px = 640\nheight_px = 480\nfx_px = 900.0\nfy_px = 900.0\ncx_px = 319.5\ncy_px = 239.5\n[distortion]\nk1 = -0.08\nk2 = 0.05\np1 = 0.0005\np2 = -0.0003\nk3 = 0.0\n";

#[test]
fn camera_file_parses_and_distortion_inverts() {
    let cam = Camera::from_toml_str(GOOD_CAMERA).unwrap();
    for &(u, v) in &[(0.0, 0.0), (639.0, 479.0), (100.0, 400.0), (319.5, 239.5)] {
        let (x, y) = cam.undistort_px(u, v);
        let p = cam.project(&nalgebra::Vector3::new(x, y, 1.0)).unwrap();
        assert!(
            (p.x - u).abs() < 1e-6 && (p.y - v).abs() < 1e-6,
            "{u},{v} -> {p}"
        );
    }
}

#[test]
fn wrong_camera_files_name_the_field() {
    let cases = [
        (
            GOOD_CAMERA.replace("fx_px = 900.0", "fx_px = -900.0"),
            "fx_px",
        ),
        (GOOD_CAMERA.replace("fx_px = 900.0", "fx_px = nan"), "fx_px"),
        (
            GOOD_CAMERA.replace("cx_px = 319.5", "cx_px = 5000.0"),
            "cx_px",
        ),
        (
            GOOD_CAMERA.replace("k1 = -0.08", "k1 = inf"),
            "distortion.k1",
        ),
        (GOOD_CAMERA.replace("k1 = -0.08", "kk1 = -0.08"), "kk1"),
        (GOOD_CAMERA.replace("width_px = 640\n", ""), "width_px"),
        (
            GOOD_CAMERA.replace("width_px = 640", "width_px = 0"),
            "width_px",
        ),
        ("this is not toml".to_string(), ""),
    ];
    for (text, field) in cases {
        let e = Camera::from_toml_str(&text).expect_err(&text).to_string();
        assert!(e.contains(field), "error `{e}` does not name `{field}`");
    }
}

#[test]
fn missing_camera_file_is_an_error() {
    let e = Camera::load(std::path::Path::new("/nonexistent/camera.toml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("/nonexistent/camera.toml"), "{e}");
}

#[test]
fn shipped_descriptions_load() {
    for (name, text) in perception::objects::ALL {
        let d = ObjectDescription::from_toml_str(text).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(!d.marks.is_empty());
    }
}

#[test]
fn bad_descriptions_name_the_field() {
    let base = perception::objects::JUICE_250ML;
    let cases = [
        (base.replace("size_mm = 60.0", "size_mm = nan"), "size_mm"),
        (
            base.replace("size_mm = 60.0", "size_mm = 5000.0"),
            "size_mm",
        ),
        (
            base.replace("x_max_mm = 35.0", "x_max_mm = -40.0"),
            "x_max_mm",
        ),
        (
            base.replace(
                "name = \"juice_250ml\"",
                "name = \"juice pack with a very long name\"",
            ),
            "name",
        ),
        (
            base.replace("name = \"juice_250ml\"", "nmae = \"juice_250ml\""),
            "nmae",
        ),
        (
            base.replace("surface = \"plane\"", "surface = \"cylinder\""),
            "radius_mm",
        ),
        (
            base.replacen("rpy_deg = [", "rpy_deg = [inf, ", 1),
            "rpy_deg",
        ),
    ];
    for (text, field) in cases {
        let e = ObjectDescription::from_toml_str(&text)
            .expect_err(field)
            .to_string();
        assert!(e.contains(field), "error `{e}` does not name `{field}`");
    }
    let mut many = base.to_string();
    for _ in 0..9 {
        many.push_str(
            "\n[[grasps]]\ntranslation_mm = [0.0, 0.0, 0.0]\nrpy_deg = [0.0, 0.0, 0.0]\n",
        );
    }
    assert!(
        ObjectDescription::from_toml_str(&many)
            .unwrap_err()
            .to_string()
            .contains("grasps")
    );
    let wrapped_too_far =
        perception::objects::BOTTLE_500ML.replacen("radius_mm = 33.0", "radius_mm = 12.0", 1);
    assert!(
        ObjectDescription::from_toml_str(&wrapped_too_far)
            .unwrap_err()
            .to_string()
            .contains("radius_mm")
    );
}

#[test]
fn truncated_and_bogus_images_give_errors() {
    let dir = std::env::temp_dir().join(format!("perception-inputs-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let img = image::RgbImage::from_pixel(64, 48, image::Rgb([200, 10, 150]));
    let full = dir.join("full.png");
    img.save(&full).unwrap();
    let bytes = std::fs::read(&full).unwrap();
    let cut = dir.join("cut.png");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = perception::cli::load_image(&cut).unwrap_err();
    assert!(format!("{e:#}").contains("cut.png"), "{e:#}");
    let bogus = dir.join("bogus.png");
    std::fs::write(&bogus, b"not an image at all").unwrap();
    assert!(perception::cli::load_image(&bogus).is_err());
    assert!(perception::cli::load_image(&dir.join("missing.png")).is_err());
    // Size mismatch between image and camera is refused.
    let cam = dir.join("cam.toml");
    std::fs::write(&cam, GOOD_CAMERA).unwrap();
    let e = perception::cli::read_image_file(&full, &cam)
        .unwrap_err()
        .to_string();
    assert!(e.contains("64x48"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn mark_make_writes_png_svg_and_sheet() {
    let dir = std::env::temp_dir().join(format!("perception-make-{}", std::process::id()));
    let d = ObjectDescription::from_toml_str(perception::objects::JUICE_250ML).unwrap();
    let lines = perception::cli::make_marks(&d, &dir, 150.0).unwrap();
    assert_eq!(lines.len(), d.marks.len() + 1);
    for f in [
        "juice_250ml_mark0.png",
        "juice_250ml_mark0.svg",
        "juice_250ml_mark1.png",
        "juice_250ml_sheet.svg",
        "juice_250ml_sheet.png",
    ] {
        assert!(dir.join(f).exists(), "{f} missing");
    }
    let png = std::fs::read(dir.join("juice_250ml_mark0.png")).unwrap();
    assert!(png.windows(4).any(|w| w == b"pHYs"), "PNG carries no DPI");
    let back = image::open(dir.join("juice_250ml_mark0.png")).unwrap();
    assert_eq!(back.width(), (66.0f64 / 25.4 * 150.0).round() as u32);
    let svg = std::fs::read_to_string(dir.join("juice_250ml_mark0.svg")).unwrap();
    // 60 mm mark + 2 x 3 mm margin = 66 mm print.
    assert!(svg.contains("width=\"66.000mm\""), "{}", &svg[..200]);
    std::fs::remove_dir_all(&dir).ok();
}
