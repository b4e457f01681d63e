//! ROS `camera_info` YAML (what `camera_calibration` writes) loads to the same camera as the
//! project's camera TOML; what the camera model cannot represent is refused naming the field.

use std::path::{Path, PathBuf};

use perception::camera::{Camera, CameraError, MAX_CAMERA_FILE_BYTES};

/// The shipped hand camera (perception/cameras/hand_camera.toml) as `camera_calibration`
/// writes a monocular calibration: numpy's number format (`900.`), the rectified
/// projection matrix its `getOptimalNewCameraMatrix` gives (not K), identity rectification.
const HAND_CAMERA_YAML: &str = "\
image_width: 640
image_height: 480
camera_name: hand_camera
camera_matrix:
  rows: 3
  cols: 3
  data: [900.     ,   0.     , 319.5    ,
           0.     , 900.     , 239.5    ,
           0.     ,   0.     ,   1.     ]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.08  ,  0.05  ,  0.0005, -0.0003,  0.    ]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1., 0., 0.,
         0., 1., 0.,
         0., 0., 1.]
projection_matrix:
  rows: 3
  cols: 4
  data: [861.23456,   0.     , 318.7654 ,   0.     ,
           0.     , 866.54321, 239.1234 ,   0.     ,
           0.     ,   0.     ,   1.     ,   0.     ]
";

/// A folder of its own under the target dir's temp folder, removed at the end.
struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("camera-info-{}-{tag}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        TempDir(dir)
    }

    fn write(&self, name: &str, text: &str) -> PathBuf {
        let p = self.0.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn shipped_toml() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("cameras/hand_camera.toml")
}

#[test]
fn the_hand_cameras_camera_info_yaml_loads_to_the_same_camera_as_its_toml() {
    let dir = TempDir::new("same");
    let from_toml = Camera::load(&shipped_toml()).unwrap();
    assert_eq!(
        from_toml,
        Camera::from_toml_str(perception::cameras::HAND_CAMERA).unwrap()
    );
    for name in ["hand_camera.yaml", "hand_camera.yml", "HAND.YAML"] {
        let from_yaml = Camera::load(&dir.write(name, HAND_CAMERA_YAML)).unwrap();
        assert_eq!(from_yaml, from_toml, "{name}");
    }
}

#[test]
fn rational_polynomial_with_zero_k4_to_k6_is_plumb_bob() {
    let yaml = HAND_CAMERA_YAML
        .replace("plumb_bob", "rational_polynomial")
        .replace("cols: 5", "cols: 8")
        .replace("0.    ]", "0., 0., 0., 0.]");
    let cam = Camera::from_camera_info_yaml(&yaml).unwrap();
    assert_eq!(
        cam,
        Camera::from_toml_str(perception::cameras::HAND_CAMERA).unwrap()
    );
    // Integers where numbers are expected read as numbers.
    let ints = yaml
        .replace("[1., 0., 0.,", "[1, 0, 0,")
        .replace("data: [900.     ,   0.     ,", "data: [900, 0,");
    assert_eq!(Camera::from_camera_info_yaml(&ints).unwrap(), cam);
}

#[test]
fn old_files_without_a_model_or_the_rectified_matrices_are_plumb_bob() {
    let yaml: String = HAND_CAMERA_YAML
        .lines()
        .take_while(|l| !l.starts_with("rectification_matrix"))
        .filter(|l| !l.starts_with("distortion_model") && !l.starts_with("camera_name"))
        .map(|l| format!("{l}\n"))
        .collect();
    let cam = Camera::from_camera_info_yaml(&yaml).unwrap();
    assert_eq!(cam.distortion.k1, -0.08);
    // No distortion at all: an empty D.
    let none = yaml
        .replace("cols: 5", "cols: 0")
        .replace("[-0.08  ,  0.05  ,  0.0005, -0.0003,  0.    ]", "[]");
    let cam = Camera::from_camera_info_yaml(&none).unwrap();
    assert_eq!(cam.distortion, perception::camera::Distortion::default());
}

/// The text of the error of loading `yaml`, which must be refused.
fn refusal(yaml: &str) -> String {
    match Camera::from_camera_info_yaml(yaml) {
        Ok(cam) => panic!("accepted {cam:?} from\n{yaml}"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn what_the_camera_model_cannot_represent_is_refused_naming_the_field() {
    let cases = [
        (
            HAND_CAMERA_YAML.replace("plumb_bob", "equidistant"),
            "`distortion_model`",
        ),
        (
            HAND_CAMERA_YAML
                .replace("plumb_bob", "rational_polynomial")
                .replace("cols: 5", "cols: 8")
                .replace("0.    ]", "0., 0.01, 0., 0.]"),
            "`distortion_coefficients.data[5]`",
        ),
        (
            HAND_CAMERA_YAML.replace("plumb_bob", "rational_polynomial"),
            "`distortion_coefficients.data`",
        ),
        (
            HAND_CAMERA_YAML.replace("data: [900.     ,   0.  ", "data: [900.     ,   0.5 "),
            "`camera_matrix.data[1]`",
        ),
        (
            HAND_CAMERA_YAML.replace("0.     ,   1.     ]", "0.     ,   2.     ]"),
            "`camera_matrix.data[8]`",
        ),
        (
            HAND_CAMERA_YAML.replacen("rows: 3\n  cols: 3", "rows: 2\n  cols: 3", 1),
            "`camera_matrix`",
        ),
        (
            HAND_CAMERA_YAML.replace("data: [900.  ", "data: [-900.  "),
            "`camera_matrix.data[0]`",
        ),
        (
            HAND_CAMERA_YAML.replace("319.5    ,", ".nan ,"),
            "`camera_matrix.data[2]`",
        ),
        (
            HAND_CAMERA_YAML.replace("-0.08  ", "-80.0  "),
            "`distortion_coefficients.data[0]`",
        ),
        (
            HAND_CAMERA_YAML.replace("image_width: 640", "image_width: 4"),
            "`image_width`",
        ),
        (
            HAND_CAMERA_YAML.replace("rows: 3\n  cols: 4", "rows: 3\n  cols: 3"),
            "`projection_matrix`",
        ),
    ];
    for (yaml, field) in cases {
        let e = refusal(&yaml);
        assert!(e.contains(field), "{e:?} does not name {field}");
    }
}

#[test]
fn malformed_yaml_is_an_error_that_names_what_is_wrong() {
    for (yaml, needle) in [
        (
            HAND_CAMERA_YAML.replace("image_width: 640\n", ""),
            "image_width",
        ),
        (
            HAND_CAMERA_YAML.replace("camera_name", "camera_nmae"),
            "camera_nmae",
        ),
        (
            HAND_CAMERA_YAML.replace("image_width: 640", "image_width: wide"),
            "image_width",
        ),
        ("[1, 2".to_owned(), ""),
        ("\u{0}\u{1}\u{ff}".to_owned(), ""),
        (String::new(), ""),
    ] {
        let e = refusal(&yaml);
        assert!(e.contains(needle), "{e:?} does not name {needle}");
    }
}

#[test]
fn files_are_refused_by_extension_and_size_before_they_are_parsed() {
    let dir = TempDir::new("refused");
    let txt = dir.write("camera.txt", HAND_CAMERA_YAML);
    match Camera::load(&txt) {
        Err(CameraError::Format { path }) => assert!(path.ends_with("camera.txt")),
        other => panic!("{other:?}"),
    }
    let big = dir.write("big.yaml", &"#".repeat(MAX_CAMERA_FILE_BYTES as usize + 1));
    let e = Camera::load(&big).unwrap_err().to_string();
    assert!(e.contains("big.yaml") && e.contains("larger than"), "{e}");
    let bad = dir.write(
        "bad.yaml",
        &HAND_CAMERA_YAML.replace("plumb_bob", "fisheye"),
    );
    let e = Camera::load(&bad).unwrap_err().to_string();
    assert!(
        e.contains("bad.yaml") && e.contains("distortion_model"),
        "{e}"
    );
    let e = Camera::load(&dir.0.join("missing.yaml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.yaml"), "{e}");
}
