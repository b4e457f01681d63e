//! Pose uncertainty as box inflation.
//!
//! A box face moves, to first order, by `δp·u + δθ·((R p) × u)` at a box point `p` (object
//! frame) when the pose is perturbed by `δp` (origin, robot axes) and the small rotation
//! `δθ` (about the object origin, robot axes), `u` being the face normal in robot axes.
//! With `J = [uᵀ, ((R p) × u)ᵀ]` the standard deviation of that motion is `√(J Σ Jᵀ)`. The
//! margin of axis `j` is `k` times its largest value over the eight corners (where it peaks
//! on a face, the motion being linear in `p`). Correlations between position and rotation
//! are kept. It is a per-face `kσ` bound, not a joint confidence region.

use nalgebra::{Matrix6, UnitQuaternion, Vector3, Vector6};

use super::scene::BoxShape;

/// Margins (m) to add to each half extent of `shape`, given the pose rotation, the 6x6
/// covariance and the multiplier `k`.
pub fn box_inflation(
    rotation: &UnitQuaternion<f64>,
    shape: &BoxShape,
    covariance: &Matrix6<f64>,
    k: f64,
) -> Vector3<f64> {
    let r = rotation.to_rotation_matrix().into_inner();
    let mut margin = Vector3::zeros();
    for axis in 0..3 {
        let u = r.column(axis).into_owned();
        let mut worst: f64 = 0.0;
        for corner in 0..8u8 {
            let s = Vector3::new(
                if corner & 1 == 0 { -1.0 } else { 1.0 },
                if corner & 2 == 0 { -1.0 } else { 1.0 },
                if corner & 4 == 0 { -1.0 } else { 1.0 },
            );
            let p_object = shape.center_m + shape.half_extents_m.component_mul(&s);
            let lever = (r * p_object).cross(&u);
            let j = Vector6::new(u.x, u.y, u.z, lever.x, lever.y, lever.z);
            let variance = (j.transpose() * covariance * j)[(0, 0)];
            worst = worst.max(variance);
        }
        margin[axis] = k * worst.max(0.0).sqrt();
    }
    margin
}

/// A diagonal covariance from standard deviations of position (m) and rotation (rad).
pub fn diagonal_covariance(
    sigma_position_m: [f64; 3],
    sigma_rotation_rad: [f64; 3],
) -> Matrix6<f64> {
    let mut c = Matrix6::zeros();
    for i in 0..3 {
        c[(i, i)] = sigma_position_m[i] * sigma_position_m[i];
        c[(i + 3, i + 3)] = sigma_rotation_rad[i] * sigma_rotation_rad[i];
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_box() -> BoxShape {
        BoxShape {
            center_m: Vector3::zeros(),
            half_extents_m: Vector3::new(0.05, 0.05, 0.10),
        }
    }

    #[test]
    fn position_only_gives_k_sigma() {
        let c = diagonal_covariance([0.002, 0.002, 0.001], [0.0; 3]);
        let m = box_inflation(&UnitQuaternion::identity(), &unit_box(), &c, 3.0);
        assert!((m.x - 0.006).abs() < 1e-12);
        assert!((m.z - 0.003).abs() < 1e-12);
    }

    #[test]
    fn rotation_about_z_widens_x_by_lever_arm() {
        let sigma = 0.01;
        let c = diagonal_covariance([0.0; 3], [0.0, 0.0, sigma]);
        let m = box_inflation(&UnitQuaternion::identity(), &unit_box(), &c, 1.0);
        // Face +x moves by δθz · y at a corner with |y| = 0.05.
        assert!((m.x - sigma * 0.05).abs() < 1e-12);
        assert!(m.z.abs() < 1e-12);
    }
}
