//! The calibration procedure against a fake measurer with a known noise model: the maps
//! recover the σ, unreadable cells are filled conservatively and marked, bad plans refused.

use nalgebra::Vector6;
use perception::geometry::Pose;
use perception::reliability::calibrate::{
    CalibrationPlan, ReferenceMeasurer, ViewReadings, calibrate, heat_map_svg,
};
use perception::reliability::propagation::perturb;
use perception::reliability::stddev_map::{MapKind, StdDevMaps, view_geometry};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};

/// Position σ 0.1 mm per axis, rotation σ 0.2° about every axis; nothing readable beyond 70°.
struct Fake {
    rng: StdRng,
    calls: usize,
}

impl ReferenceMeasurer for Fake {
    fn measure(&mut self, target: &Pose, frames: u32, _seed: u64) -> anyhow::Result<ViewReadings> {
        self.calls += 1;
        let v = view_geometry(target);
        let tilt = v.rx_rad.abs().max(v.ry_rad.abs());
        let mut readings = Vec::new();
        if tilt < 70f64.to_radians() {
            for _ in 0..frames {
                let s = [
                    1e-4,
                    1e-4,
                    1e-4,
                    0.2f64.to_radians(),
                    0.2f64.to_radians(),
                    0.2f64.to_radians(),
                ];
                let d = Vector6::from_fn(|k, _| {
                    let z: f64 = StandardNormal.sample(&mut self.rng);
                    z * s[k]
                });
                readings.push(perturb(target, &d));
            }
        }
        Ok(ViewReadings {
            truth: *target,
            readings,
        })
    }
}

#[test]
fn calibration_recovers_a_known_noise_model() {
    // Three frames averaged per view: the maps describe the mean of three, σ/√3.
    let plan = CalibrationPlan {
        views_per_cell: 60,
        frames_per_view: 3,
        ..CalibrationPlan::default()
    };
    let k = 3f64.sqrt();
    let mut fake = Fake {
        rng: StdRng::seed_from_u64(1),
        calls: 0,
    };
    let mut progress = 0;
    let r = calibrate(&mut fake, &plan, "fake", |done, total| {
        assert!(done <= total);
        progress = done;
    })
    .unwrap();
    assert_eq!(progress, fake.calls);
    assert_eq!(fake.calls, plan.views().len());
    let maps = &r.maps;
    assert_eq!(maps.frames_averaged, 3);
    // Measurable cells: σ within 25 % of the truth (60 views).
    for i in 0..6 {
        for j in 0..4 {
            let p = maps.position.at(i, j).unwrap();
            assert!(
                (p * k / 1e-4 - 1.0).abs() < 0.25,
                "position[{i}][{j}] = {p}"
            );
            let x = maps.rx.at(i, j).unwrap().to_degrees();
            assert!((x * k / 0.2 - 1.0).abs() < 0.25, "rx[{i}][{j}] = {x}");
            assert!(maps.rx.samples_at(i, j).unwrap() > 0);
        }
        // 80° and 90°: unreadable → filled, doubling, marked with 0 samples.
        for j in 4..6 {
            assert_eq!(maps.ry.samples_at(i, j), Some(0));
            let prev = maps.ry.at(i, j - 1).unwrap();
            assert!((maps.ry.at(i, j).unwrap() - 2.0 * prev).abs() < 1e-15);
        }
    }
    // rz is readable everywhere.
    assert!(maps.rz.samples_at(3, 6).unwrap() > 0);
    // The result is a valid maps file.
    let back = StdDevMaps::from_toml_str(&maps.to_toml_string().unwrap()).unwrap();
    assert_eq!(back.to_file(), maps.to_file());
    let svg = heat_map_svg(&maps.position, MapKind::Position);
    assert!(svg.contains("url(#hatch)") && svg.ends_with("</svg>\n"));
}

#[test]
fn bad_plans_are_refused() {
    let mut fake = Fake {
        rng: StdRng::seed_from_u64(1),
        calls: 0,
    };
    let bad = [
        CalibrationPlan {
            views_per_cell: 0,
            ..CalibrationPlan::default()
        },
        CalibrationPlan {
            frames_per_view: 0,
            ..CalibrationPlan::default()
        },
        CalibrationPlan {
            min_views: 100,
            ..CalibrationPlan::default()
        },
        CalibrationPlan {
            jitter_m: f64::NAN,
            ..CalibrationPlan::default()
        },
        CalibrationPlan {
            distances_m: vec![0.3, 0.2],
            ..CalibrationPlan::default()
        },
    ];
    for plan in bad {
        assert!(calibrate(&mut fake, &plan, "", |_, _| {}).is_err());
    }
    assert_eq!(fake.calls, 0);
}

#[test]
fn a_measurer_error_aborts_the_calibration() {
    struct Broken;
    impl ReferenceMeasurer for Broken {
        fn measure(&mut self, _: &Pose, _: u32, _: u64) -> anyhow::Result<ViewReadings> {
            anyhow::bail!("arm faulted")
        }
    }
    let e = calibrate(&mut Broken, &CalibrationPlan::default(), "", |_, _| {}).unwrap_err();
    assert!(e.to_string().contains("arm faulted"));
}

#[test]
fn nothing_readable_is_an_error() {
    struct Blind;
    impl ReferenceMeasurer for Blind {
        fn measure(&mut self, t: &Pose, _: u32, _: u64) -> anyhow::Result<ViewReadings> {
            Ok(ViewReadings {
                truth: *t,
                readings: Vec::new(),
            })
        }
    }
    assert!(calibrate(&mut Blind, &CalibrationPlan::default(), "", |_, _| {}).is_err());
}
