//! Repeated measurement at one view (paper §3.2): the camera holds still, the mark is read
//! several times, and the poses are averaged. The mean is taken on SE(3) (translation mean,
//! rotation mean on the manifold); the scatter gives the σ of one reading and of the mean.

use super::fusion::manifold_mean;
use super::propagation::{Cov6, difference, symmetrize};
use crate::geometry::Pose;

/// Largest rotation of one reading from the mean, radians (30°).
pub const MAX_SPREAD_RAD: f64 = std::f64::consts::PI / 6.0;

/// Most readings accepted in one average.
pub const MAX_SAMPLES: usize = 1024;

/// The average of repeated readings of one mark from one view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AveragedPose {
    /// The mean pose (same frames as the readings, e.g. `camera_from_mark`).
    pub pose: Pose,
    /// How many readings.
    pub samples: usize,
    /// Sample covariance of one reading about the mean (n − 1 in the denominator; zero for
    /// one reading), left perturbation, m² / rad².
    pub scatter: Cov6,
    /// Covariance of the mean from the scatter: `scatter / n`. Frames taken from the same
    /// view share most of their error (it depends on the geometry, not only on sensor
    /// noise), so this is a lower bound: use it to check a map-based covariance, not to
    /// replace it.
    pub covariance_of_mean: Cov6,
}

/// Why readings could not be averaged.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AverageError {
    /// No readings.
    #[error("no readings to average")]
    Empty,
    /// More than [`MAX_SAMPLES`].
    #[error("{0} readings to average, more than the {MAX_SAMPLES} accepted")]
    TooMany(usize),
    /// A reading has a non-finite number in it.
    #[error("reading {0} is not a finite pose")]
    NotFinite(usize),
    /// The readings are too far apart for a mean to mean anything: a rotation more than
    /// [`MAX_SPREAD_RAD`] from the mean (e.g. the two planar solutions mixed up).
    #[error("readings disagree by more than 30 degrees of rotation")]
    Spread,
}

/// Average repeated readings of one pose.
pub fn average_poses(readings: &[Pose]) -> Result<AveragedPose, AverageError> {
    if readings.is_empty() {
        return Err(AverageError::Empty);
    }
    if readings.len() > MAX_SAMPLES {
        return Err(AverageError::TooMany(readings.len()));
    }
    for (k, p) in readings.iter().enumerate() {
        let finite = p.translation.vector.iter().all(|v| v.is_finite())
            && p.rotation.coords.iter().all(|v| v.is_finite());
        if !finite {
            return Err(AverageError::NotFinite(k));
        }
    }
    let weights = vec![Cov6::identity(); readings.len()];
    let (mean, _) = manifold_mean(readings, &weights, 30).ok_or(AverageError::Spread)?;
    for p in readings {
        if (p.rotation * mean.rotation.inverse()).angle() > MAX_SPREAD_RAD {
            return Err(AverageError::Spread);
        }
    }
    let n = readings.len();
    let mut scatter = Cov6::zeros();
    if n > 1 {
        for p in readings {
            let r = difference(p, &mean);
            scatter += r * r.transpose();
        }
        scatter /= (n - 1) as f64;
    }
    let scatter = symmetrize(&scatter);
    Ok(AveragedPose {
        pose: mean,
        samples: n,
        scatter,
        covariance_of_mean: scatter / n as f64,
    })
}
