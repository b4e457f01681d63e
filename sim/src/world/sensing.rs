//! The fingertip proximity sensors: each reads the distance to the nearest surface in its
//! cone, sampled by a fixed bundle of 19 rays (the axis, a ring of 6 at 45 % of the half
//! angle, a ring of 12 at 90 %), plus Gaussian noise. Between the rays, and between the
//! cones, are blind spots, as on a real hand (one of the paper's two failures was an
//! object in the sensors' blind spot).
//!
//! What the sensors see: every object except the held one, the table and the containers
//! (not the hand itself).

use super::World;
use nalgebra::{Unit, Vector3};
use perception::geometry::Pose;
use rand_distr::{Distribution, Normal};

/// The bundle, as (fraction of the half angle, azimuth) per ray.
fn bundle() -> impl Iterator<Item = (f64, f64)> {
    let tau = std::f64::consts::TAU;
    std::iter::once((0.0, 0.0))
        .chain((0..6).map(move |k| (0.45, tau * k as f64 / 6.0)))
        .chain((0..12).map(move |k| (0.9, tau * (k as f64 + 0.5) / 12.0)))
}

/// Unit ray directions of a cone with `axis` and `half_angle_rad`.
pub(crate) fn ray_directions(axis: &Unit<Vector3<f64>>, half_angle_rad: f64) -> Vec<Vector3<f64>> {
    let a = axis.into_inner();
    let (u, v) = perpendicular_basis(&a);
    bundle()
        .map(|(f, phi)| {
            let th = f * half_angle_rad;
            (a * th.cos() + (u * phi.cos() + v * phi.sin()) * th.sin()).normalize()
        })
        .collect()
}

/// The noise-free distances of the last [`World::sense`] and what they were measured
/// among: a hand that holds still among objects that stand still (every capture, every
/// wait for the gripper) sees the same surfaces, and casting the rays again each tick was
/// a fifth of the virtual cell's own CPU, taken from the camera's.
#[derive(Debug, Default)]
pub(super) struct SenseCache {
    /// Hand pose, opening and held object.
    at: Option<(Pose, f64, Option<usize>)>,
    objects: Vec<Pose>,
    exact: Vec<Option<f64>>,
}

/// Two unit vectors square to the unit vector `a` and to each other (`v = a × u`).
pub(super) fn perpendicular_basis(a: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if a.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = a.cross(&helper).normalize();
    let v = a.cross(&u);
    (u, v)
}

impl World {
    /// The noise-free distance sensor `index` reads now (robot-frame rays against every
    /// body it sees), or `None` when nothing is within its range.
    pub fn sense_exact(&self, index: usize) -> Option<f64> {
        let cone = self.spec.hand.cone(index, self.opening_m)?;
        let apex = (self.hand_pose * nalgebra::Point3::from(cone.apex_m)).coords;
        let rays = self.sensor_rays.get(index)?;
        let held = self.grasped();
        let mut best: Option<f64> = None;
        for d in rays.iter().map(|d| self.hand_pose.rotation * d) {
            let max = best.unwrap_or(cone.range_m);
            let bodies = self
                .object_bodies
                .iter()
                .enumerate()
                .filter(|(i, _)| Some(*i) != held)
                .map(|(_, b)| b)
                .chain(self.statics.iter().map(|(_, b)| b));
            for b in bodies {
                if let Some(t) = b.ray(&apex, &d, best.unwrap_or(max))
                    && best.is_none_or(|x| t < x)
                {
                    best = Some(t);
                }
            }
        }
        best.filter(|t| *t <= cone.range_m)
    }

    /// One reading per sensor, metres: the distance along the sensor's view to the nearest
    /// surface in its cone plus Gaussian noise (`sensor_noise_m`, from the world's seeded
    /// rng), clamped to `[0, range]`; `f32::INFINITY` when nothing is within range. Fills
    /// `out[i]` for sensor `i`; entries beyond the sensor count are set to INFINITY.
    pub fn sense(&mut self, out: &mut [f32]) {
        let sigma = self.spec.sensor_noise_m;
        let noise = Normal::new(0.0, sigma.max(0.0)).ok();
        let at = (self.hand_pose, self.opening_m, self.held.map(|h| h.0));
        let c = &self.sense_cache;
        let unchanged = c.at == Some(at)
            && c.exact.len() == out.len()
            && c.objects.len() == self.objects.len()
            && (c.objects.iter())
                .zip(&self.objects)
                .all(|(p, o)| *p == o.robot_from_object);
        if !unchanged {
            let exact = (0..out.len()).map(|i| self.sense_exact(i)).collect();
            self.sense_cache = SenseCache {
                at: Some(at),
                objects: self.objects.iter().map(|o| o.robot_from_object).collect(),
                exact,
            };
        }
        for (i, slot) in out.iter_mut().enumerate() {
            let Some(cone) = self.spec.hand.cone(i, self.opening_m) else {
                *slot = f32::INFINITY;
                continue;
            };
            *slot = match self.sense_cache.exact[i] {
                Some(d) => {
                    let n = match &noise {
                        Some(g) if sigma > 0.0 => g.sample(&mut self.rng),
                        _ => 0.0,
                    };
                    (d + n).clamp(0.0, cone.range_m) as f32
                }
                None => f32::INFINITY,
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bundle_is_inside_the_cone() {
        let axis = Unit::new_normalize(Vector3::new(0.0, 0.2, 1.0));
        let rays = ray_directions(&axis, 0.5);
        assert_eq!(rays.len(), 19);
        for r in &rays {
            assert!((r.norm() - 1.0).abs() < 1e-12);
            assert!(r.angle(&axis) <= 0.5 * 0.9 + 1e-9);
        }
        assert!(rays[0].angle(&axis) < 1e-12);
    }
}
