//! Debug helper (ignored): renders benchmark cases to /tmp and prints what the reader says.
use sim::bench_perception::*;
use sim::camera::VirtualCamera;

#[test]
#[ignore]
fn dump_cases() {
    let cam = bench_camera();
    let vc = VirtualCamera::new(cam);
    let reader = perception::MarkReader::new(cam, perception::ReaderConfig::default());
    let (juice, _) = texture_of(perception::objects::JUICE_250ML, 0).unwrap();
    let (bottle, _) = texture_of(perception::objects::BOTTLE_500ML, 0).unwrap();
    let which: Vec<u64> = std::env::var("CASES")
        .unwrap_or("0,1,2".into())
        .split(',')
        .filter_map(|s| s.parse().ok())
        .collect();
    let cyl = std::env::var("CYL").is_ok();
    for i in which {
        let case = if cyl {
            cylinder_case(
                &cam, &bottle, 0.033, i, // a case seed as the bench dump prints it
            )
        } else {
            planar_case(&cam, &juice, i, true)
        };
        let f = vc.render(&case.scene);
        f.image
            .save(format!("/tmp/case_{}{i}.png", if cyl { "c" } else { "p" }))
            .unwrap();
        let c0 = thread_cpu_s();
        let mut cands = Vec::new();
        for _ in 0..20 {
            cands = perception::detect::find_candidates(&f.image, 40);
        }
        let c1 = thread_cpu_s();
        let mut r = reader.read(&f.image);
        for _ in 0..19 {
            r = reader.read(&f.image);
        }
        let c2 = thread_cpu_s();
        println!(
            "cpu: find_candidates {:.3} ms ({} cands), read total {:.3} ms",
            (c1 - c0) * 50.0,
            cands.len(),
            (c2 - c1) * 50.0
        );
        println!(
            "case {i}: truth {:?} ppm {:.2} view {:.1}",
            perception::geometry::translation_mm(&f.truth[0].camera_from_mark),
            f.truth[0].px_per_module,
            f.truth[0].view_angle_rad.to_degrees()
        );
        for m in &r.marks {
            println!(
                "  mark {} t {:?} rms {:.3} inl {:.2} kappa {:.3}",
                m.payload.name,
                perception::geometry::translation_mm(&m.camera_from_mark),
                m.reprojection_rms_px,
                m.edge_inlier_fraction,
                m.kappa
            );
        }
        for j in &r.rejected {
            println!(
                "  rejected at {:?}: {} corners {:?}",
                j.centre_px, j.reason, j.corners_px
            );
        }
    }
}

#[test]
#[ignore]
fn stage_times() {
    let cam = bench_camera();
    let vc = VirtualCamera::new(cam);
    let reader = perception::MarkReader::new(cam, perception::ReaderConfig::default());
    let (juice, _) = texture_of(perception::objects::JUICE_250ML, 0).unwrap();
    let mut tot = [0.0f64; 3];
    let mut n = 0.0;
    for i in 0..40u64 {
        let case = planar_case(
            &cam,
            &juice,
            2003u64.wrapping_mul(1_000_003).wrapping_add(i),
            false,
        );
        let f = vc.render(&case.scene);
        let r = reader.read(&f.image);
        let Some(m) = r.marks.first() else { continue };
        // Pose in units of S for qr::read.
        let mut pose_s = m.camera_from_mark;
        pose_s.translation.vector /= m.payload.size_m;
        let g = perception::pose::Channel {
            data: f.image.as_raw(),
            width: 640,
            height: 480,
            channel: 1,
        };
        let c0 = thread_cpu_s();
        for _ in 0..10 {
            let _ = perception::detect::find_candidates(&f.image, 40);
        }
        let c1 = thread_cpu_s();
        for _ in 0..10 {
            let _ = perception::qr::read(g, &cam, &pose_s, m.kappa);
        }
        let c2 = thread_cpu_s();
        for _ in 0..10 {
            let _ = reader.read(&f.image);
        }
        let c3 = thread_cpu_s();
        tot[0] += (c1 - c0) * 100.0;
        tot[1] += (c2 - c1) * 100.0;
        tot[2] += (c3 - c2) * 100.0;
        n += 1.0;
    }
    println!(
        "mean ms over {n} decoded frames: find {:.3}, qr {:.3}, whole read {:.3}",
        tot[0] / n,
        tot[1] / n,
        tot[2] / n
    );
}
