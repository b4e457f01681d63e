//! Starting the camera source a cell file names (`cell-camera`), for sources other than the
//! virtual cell's renderer: it publishes on `camera/frames` with the exposure stamp and the
//! arm's pose at exposure times the cell file's hand-eye transform.

use std::time::Duration;

use crate::cell_file::{CameraSource, Cell};
use crate::processes::{Managed, sibling_binary};

/// How long a camera source may take to open its device and say it is ready.
const READY_TIMEOUT: Duration = Duration::from_secs(20);

/// `cell-camera`'s arguments for `source` of `cell`.
pub fn camera_args(cell: &Cell, source: &CameraSource) -> anyhow::Result<Vec<String>> {
    let spec = match source {
        CameraSource::V4l2(dev) => format!("v4l2:{}", dev.display()),
        CameraSource::Folder(dir) => format!("folder:{}", dir.display()),
        CameraSource::Virtual => anyhow::bail!("the virtual camera is cell sim's, not a process"),
    };
    let t = cell.camera.flange_from_camera;
    let mm = t.translation.vector * 1e3;
    let (r, p, y) = t.rotation.euler_angles();
    Ok(vec![
        "--instance".into(),
        cell.instance().to_owned(),
        "--source".into(),
        spec,
        "--camera".into(),
        cell.camera.intrinsics_path.display().to_string(),
        format!(
            "--flange-from-camera-mm={:.4},{:.4},{:.4}",
            mm.x, mm.y, mm.z
        ),
        format!(
            "--flange-from-camera-rpy-deg={:.6},{:.6},{:.6}",
            r.to_degrees(),
            p.to_degrees(),
            y.to_degrees()
        ),
    ])
}

/// Starts `cell-camera` for `source`; returns once it is serving frames.
pub fn start(cell: &Cell, source: &CameraSource, verbose: bool) -> anyhow::Result<Managed> {
    let args = camera_args(cell, source)?;
    let mut camera = Managed::spawn(
        "cell-camera",
        &sibling_binary("cell-camera")?,
        &args,
        verbose,
    )?;
    camera.wait_for_line("camera_ready=", READY_TIMEOUT)?;
    Ok(camera)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_hand_eye_and_the_device_are_handed_to_the_camera_source() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../cells/example-real.toml");
        let cell = Cell::load(&path).expect("example-real.toml");
        let args = camera_args(&cell, &cell.camera.source).expect("args");
        assert!(args.contains(&"v4l2:/dev/video0".to_owned()), "{args:?}");
        assert!(
            args.iter()
                .any(|a| a == "--flange-from-camera-mm=60.0000,0.0000,-120.0000"),
            "{args:?}"
        );
        assert!(camera_args(&cell, &CameraSource::Virtual).is_err());
    }
}
