//! Starting the camera source a cell file names (`cell-camera`), for sources other than
//! the virtual cell's renderer.

use crate::cell_file::{CameraSource, Cell};
use crate::processes::Managed;

/// Starts `cell-camera` for `source`; returns once it is serving frames.
pub fn start(_cell: &Cell, source: &CameraSource, _verbose: bool) -> anyhow::Result<Managed> {
    anyhow::bail!("camera source {source:?}: cell-camera is not available in this build")
}
