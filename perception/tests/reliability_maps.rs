//! StdDev maps: interpolation at and between grid points, clamping, the file format and its
//! validation (untrusted input), the viewing geometry.

use perception::geometry::Pose;
use perception::reliability::stddev_map::{
    DEFAULT_MAPS_TOML, MapError, StdDevMap, StdDevMaps, StdDevMapsFile, camera_from_mark_on_axis,
    view_geometry,
};

fn map() -> StdDevMap {
    // d 0.15, 0.20, 0.25 m; angles 0, 20, 40 deg; σ = d*10 + angle_index.
    let d = vec![0.15, 0.20, 0.25];
    let a: Vec<f64> = [0.0f64, 20.0, 40.0]
        .iter()
        .map(|x| x.to_radians())
        .collect();
    let mut s = Vec::new();
    for di in &d {
        for j in 0..3 {
            s.push(di * 10.0 + j as f64);
        }
    }
    StdDevMap::new(d, a, s).unwrap()
}

#[test]
fn lookup_at_grid_points_returns_the_grid_value() {
    let m = map();
    for (i, d) in [0.15, 0.20, 0.25].iter().enumerate() {
        for (j, a) in [0.0f64, 20.0, 40.0].iter().enumerate() {
            let l = m.lookup(*d, a.to_radians());
            assert!((l.sigma - m.at(i, j).unwrap()).abs() < 1e-12, "{d} {a}");
            assert!(!l.clamped);
        }
    }
}

#[test]
fn lookup_between_grid_points_is_bilinear() {
    let m = map();
    // Halfway in d between 0.15 and 0.20 (σ 1.5 → 2.0), a quarter of the way 20 → 40 deg.
    let l = m.lookup(0.175, 25f64.to_radians());
    let expected = 0.175 * 10.0 + 1.25;
    assert!(
        (l.sigma - expected).abs() < 1e-9,
        "{} vs {expected}",
        l.sigma
    );
    assert!(!l.clamped);
}

#[test]
fn negative_angles_use_the_absolute_value() {
    let m = map();
    let a = m.lookup(0.2, 30f64.to_radians());
    let b = m.lookup(0.2, -30f64.to_radians());
    assert_eq!(a, b);
}

#[test]
fn outside_the_grid_clamps_and_flags() {
    let m = map();
    let near = m.lookup(0.05, 0.0);
    assert!(near.clamped);
    assert!((near.sigma - m.at(0, 0).unwrap()).abs() < 1e-12);
    let far = m.lookup(2.0, 80f64.to_radians());
    assert!(far.clamped);
    assert!((far.sigma - m.at(2, 2).unwrap()).abs() < 1e-12);
    let steep = m.lookup(0.2, 60f64.to_radians());
    assert!(steep.clamped);
    assert!((steep.sigma - m.at(1, 2).unwrap()).abs() < 1e-12);
    let nan = m.lookup(f64::NAN, 0.0);
    assert!(nan.clamped && nan.sigma.is_finite());
}

#[test]
fn shipped_maps_load_and_round_trip() {
    let maps = StdDevMaps::from_toml_str(DEFAULT_MAPS_TOML).expect("shipped maps");
    let text = maps.to_toml_string().unwrap();
    let again = StdDevMaps::from_toml_str(&text).unwrap();
    assert_eq!(maps.to_file(), again.to_file());
    // The paper's grid.
    let d: Vec<f64> = maps
        .position
        .distances_m()
        .iter()
        .map(|d| d * 1e3)
        .collect();
    assert_eq!(d.len(), 6);
    assert!((d[0] - 150.0).abs() < 1e-9 && (d[5] - 400.0).abs() < 1e-9);
}

fn file() -> StdDevMapsFile {
    toml::from_str(DEFAULT_MAPS_TOML).unwrap()
}

fn field_of(e: MapError) -> String {
    match e {
        MapError::Field { field, .. } => field,
        other => panic!("expected a field error, got {other}"),
    }
}

#[test]
fn bad_values_are_rejected_naming_the_field() {
    let mut f = file();
    f.rx.sigma_deg[2][3] = -1.0;
    assert_eq!(
        field_of(StdDevMaps::from_file(&f).unwrap_err()),
        "rx.sigma_deg[2][3]"
    );

    let mut f = file();
    f.position.sigma_mm[1][0] = f64::NAN;
    assert_eq!(
        field_of(StdDevMaps::from_file(&f).unwrap_err()),
        "position.sigma_mm[1][0]"
    );

    let mut f = file();
    f.ry.distances_mm[3] = f.ry.distances_mm[2];
    assert_eq!(
        field_of(StdDevMaps::from_file(&f).unwrap_err()),
        "ry.distances_mm[3]"
    );

    let mut f = file();
    f.rz.angles_deg[0] = -5.0;
    assert_eq!(
        field_of(StdDevMaps::from_file(&f).unwrap_err()),
        "rz.angles_deg[0]"
    );

    let mut f = file();
    f.rx.sigma_deg.pop();
    assert_eq!(
        field_of(StdDevMaps::from_file(&f).unwrap_err()),
        "rx.sigma_deg"
    );

    let mut f = file();
    f.rx.sigma_deg[0].pop();
    assert_eq!(
        field_of(StdDevMaps::from_file(&f).unwrap_err()),
        "rx.sigma_deg[0]"
    );

    let mut f = file();
    f.version = 99;
    assert_eq!(field_of(StdDevMaps::from_file(&f).unwrap_err()), "version");

    let mut f = file();
    f.frames_averaged = 0;
    assert_eq!(
        field_of(StdDevMaps::from_file(&f).unwrap_err()),
        "frames_averaged"
    );

    let mut f = file();
    f.position.distances_mm = vec![150.0; 100];
    f.position.sigma_mm = vec![vec![1.0; 6]; 100];
    assert_eq!(
        field_of(StdDevMaps::from_file(&f).unwrap_err()),
        "position.distances_mm"
    );
}

#[test]
fn unknown_fields_and_garbage_are_parse_errors() {
    let text = DEFAULT_MAPS_TOML.replace("frames_averaged", "frames_averaged_typo");
    assert!(matches!(
        StdDevMaps::from_toml_str(&text),
        Err(MapError::Parse(_))
    ));
    assert!(matches!(
        StdDevMaps::from_toml_str("\u{0}\u{1}not toml ["),
        Err(MapError::Parse(_))
    ));
    let huge = "#".repeat(300 * 1024);
    assert!(matches!(
        StdDevMaps::from_toml_str(&huge),
        Err(MapError::TooLarge { .. })
    ));
}

#[test]
fn view_geometry_of_axis_poses_recovers_the_angles() {
    for (rx, ry, rz) in [
        (0.0, 0.0, 0.0),
        (0.5, 0.0, 0.0),
        (0.0, -0.7, 0.0),
        (0.0, 0.0, 2.5),
        (0.2, 0.3, -0.4),
    ] {
        let p = camera_from_mark_on_axis(0.3, rx, ry, rz);
        let v = view_geometry(&p);
        assert!((v.distance_m - 0.3).abs() < 1e-12);
        assert!((v.rx_rad - rx).abs() < 1e-9, "rx {rx} -> {}", v.rx_rad);
        assert!((v.ry_rad - ry).abs() < 1e-9);
        assert!((v.rz_rad - rz).abs() < 1e-9);
    }
    // Face-on: the mark's z points back at the camera.
    let p = camera_from_mark_on_axis(0.3, 0.0, 0.0, 0.0);
    let n = p.rotation * nalgebra::Vector3::z();
    assert!((n.z + 1.0).abs() < 1e-12);
}

#[test]
fn off_axis_marks_are_indexed_by_the_line_of_sight() {
    // A mark facing the camera along its line of sight, 100 mm off the optical axis: the
    // viewing angle is 0 even though the mark is turned relative to the camera axes.
    let t = nalgebra::Vector3::new(0.1, 0.0, 0.3);
    let dir = t.normalize();
    let rot = perception::geometry::rotation_between(&nalgebra::Vector3::z(), &(-dir));
    let r = nalgebra::UnitQuaternion::from_rotation_matrix(&rot);
    // Keep the mark's x roughly along the camera's x.
    let p = Pose::from_parts(t.into(), r);
    let v = view_geometry(&p);
    assert!(v.rx_rad.abs().max(v.ry_rad.abs()) < 1e-6, "{v:?}");
}

#[test]
fn sigmas_scale_with_mark_size_and_flag_clamping() {
    let maps = StdDevMaps::shipped().unwrap();
    let p = camera_from_mark_on_axis(0.3, 0.0, 0.0, 0.0);
    let v = view_geometry(&p);
    let s60 = maps.sigmas(&v, 0.060);
    // A 30 mm mark at 300 mm looks like the 60 mm one at 600 mm: clamped at 400 mm.
    let s30 = maps.sigmas(&v, 0.030);
    assert!(!s60.any_clamped());
    assert!(s30.clamped[0]);
    // Twice the size at twice the distance: same image, position σ doubles.
    let p2 = camera_from_mark_on_axis(0.6, 0.0, 0.0, 0.0);
    let s120 = maps.sigmas(&view_geometry(&p2), 0.120);
    assert!((s120.position_m - 2.0 * s60.position_m).abs() < 1e-12);
    assert!((s120.rotation_rad[0] - s60.rotation_rad[0]).abs() < 1e-12);
}

#[test]
fn camera_covariance_is_positive_definite_with_map_diagonal() {
    let maps = StdDevMaps::shipped().unwrap();
    let p = camera_from_mark_on_axis(0.25, 0.3, 0.0, 0.0);
    let c = maps.camera_covariance(&p, 0.06, maps.frames_averaged);
    assert!(c.camera_covariance.cholesky().is_some());
    let s = c.sigmas.position_m;
    assert!((c.camera_covariance[(0, 0)] - s * s).abs() < 1e-15);
    // On the axis the facing frame is the camera frame flipped about x: same diagonal.
    let r = c.sigmas.rotation_rad;
    assert!((c.camera_covariance[(3, 3)] - r[0] * r[0]).abs() < 1e-15);
    assert!((c.camera_covariance[(4, 4)] - r[1] * r[1]).abs() < 1e-15);
    assert!((c.camera_covariance[(5, 5)] - r[2] * r[2]).abs() < 1e-15);
}
