//! The reader never panics on arbitrary images (random blocks of band colour, white, black
//! and noise, and broken mark renders).

use perception::{Camera, MarkReader, ReaderConfig};
use proptest::prelude::*;

fn paint(rects: &[(u8, u8, u8, u8, u8)], noise: &[u8]) -> image::RgbImage {
    let (w, h) = (96u32, 72u32);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([128, 128, 128]));
    for &(x, y, rw, rh, kind) in rects {
        let c = match kind % 4 {
            0 => perception::mark::MAGENTA,
            1 => [255, 255, 255],
            2 => [0, 0, 0],
            _ => [200, 40, 160],
        };
        for yy in y as u32 % h..((y as u32 % h) + rh as u32 % 40).min(h) {
            for xx in x as u32 % w..((x as u32 % w) + rw as u32 % 50).min(w) {
                img.put_pixel(xx, yy, image::Rgb(c));
            }
        }
    }
    for (i, px) in img.pixels_mut().enumerate() {
        let n = noise[i % noise.len()] as i32 - 128;
        for c in px.0.iter_mut() {
            *c = (*c as i32 + n / 8).clamp(0, 255) as u8;
        }
    }
    img
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    #[test]
    fn random_images_never_panic(
        rects in proptest::collection::vec((any::<u8>(), any::<u8>(), any::<u8>(), any::<u8>(), any::<u8>()), 0..12),
        noise in proptest::collection::vec(any::<u8>(), 1..64),
    ) {
        let reader = MarkReader::new(Camera::pinhole(96, 72, 100.0), ReaderConfig::default());
        let r = reader.read(&paint(&rects, &noise));
        // Nothing random can carry a valid payload.
        prop_assert!(r.marks.is_empty());
    }
}

fn base_frame() -> &'static image::RgbImage {
    static FRAME: std::sync::OnceLock<image::RgbImage> = std::sync::OnceLock::new();
    FRAME.get_or_init(|| {
        use sim::bench_perception::*;
        let cam = bench_camera();
        let (tex, _) = texture_of(perception::objects::JUICE_250ML, 0).unwrap();
        let case = planar_case(&cam, &tex, 5, false);
        sim::camera::VirtualCamera::new(cam)
            .render(&case.scene)
            .image
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 40, ..ProptestConfig::default() })]

    #[test]
    fn corrupted_mark_frames_never_panic_nor_lie(
        cuts in proptest::collection::vec((0u32..480, 1u32..40, any::<u8>()), 1..6),
    ) {
        let cam = sim::bench_perception::bench_camera();
        let reader = MarkReader::new(cam, ReaderConfig::default());
        let clean = reader.read(base_frame());
        prop_assume!(clean.marks.len() == 1);
        let truth = clean.marks[0].camera_from_mark;
        let mut img = base_frame().clone();
        for &(y0, rows, v) in &cuts {
            for y in y0..(y0 + rows).min(480) {
                for x in 0..640 {
                    img.put_pixel(x, y, image::Rgb([v, v / 2, v]));
                }
            }
        }
        let r = reader.read(&img);
        for m in &r.marks {
            let (dt, dr) = perception::geometry::pose_error(&m.camera_from_mark, &truth);
            prop_assert!(dt < 0.01 && dr < 5f64.to_radians(), "wrong pose from a corrupted frame: {} {}", dt, dr);
        }
    }
}
