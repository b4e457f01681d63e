//! The hand model: a palm and two finger boxes at a jaw opening, and the proximity sensors
//! mounted on it.
//!
//! Hand frame (`hand`): origin at the centre of the fingertip plane, `+z` the approach
//! direction (out of the fingertips, so the fingertips lead), `+y` the jaw direction (the
//! left finger sits at `+y`), `+x = y × z`. The fingers occupy `z ∈ [-finger_z, 0]`, the palm
//! `z ∈ [-finger_z - palm_z, -finger_z]`. The wrist and arm behind the palm are not modelled.

use nalgebra::{Unit, Vector3};
use serde::{Deserialize, Serialize};

use super::error::{SceneError, check_count, check_name, check_positive, check_range};

/// Maximum proximity sensors on a hand (the width of the watch bit mask in use).
pub const MAX_HAND_SENSORS: usize = shm_schema::MAX_SENSORS;

/// One of the three boxes of the hand.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HandPart {
    /// The palm, behind the fingers.
    Palm,
    /// The finger at `+y`.
    LeftFinger,
    /// The finger at `-y`.
    RightFinger,
}

impl HandPart {
    /// A short human name.
    pub fn label(self) -> &'static str {
        match self {
            Self::Palm => "palm",
            Self::LeftFinger => "left finger",
            Self::RightFinger => "right finger",
        }
    }
}

/// Where a sensor is mounted; it moves with its mount as the jaw opens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SensorMount {
    /// Relative to the centre of the left fingertip face.
    LeftFinger,
    /// Relative to the centre of the right fingertip face.
    RightFinger,
    /// Relative to the centre of the palm's front face.
    Palm,
}

/// A proximity sensor and its field of view: a cone with apex at the sensor.
#[derive(Debug, Clone, PartialEq)]
pub struct ProximitySensor {
    /// Name used in explanations.
    pub name: String,
    /// What it is mounted on.
    pub mount: SensorMount,
    /// Position relative to the mount point, in hand axes (m).
    pub offset_m: Vector3<f64>,
    /// Viewing direction in hand axes.
    pub direction: Unit<Vector3<f64>>,
    /// Half opening angle of the field of view (rad).
    pub half_angle_rad: f64,
    /// Largest distance the sensor measures (m).
    pub range_m: f64,
}

/// One hand box in the hand frame (axes parallel to the hand's).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandBox {
    /// Which part.
    pub part: HandPart,
    /// Centre in the hand frame (m).
    pub center_m: Vector3<f64>,
    /// Half extents (m), clearance included.
    pub half_extents_m: Vector3<f64>,
}

/// The parallel-jaw hand: palm, two fingers, sensors.
#[derive(Debug, Clone, PartialEq)]
pub struct HandModel {
    /// Palm size along hand x, y, z (m).
    pub palm_size_m: Vector3<f64>,
    /// Size of one finger along hand x, y (thickness), z (length) (m).
    pub finger_size_m: Vector3<f64>,
    /// Largest jaw opening (distance between the inner finger faces, m).
    pub max_opening_m: f64,
    /// Safety margin added on every side of every hand box (m).
    pub clearance_m: f64,
    /// The proximity sensors; index i is bit i of a watch mask.
    pub sensors: Vec<ProximitySensor>,
}

impl Default for HandModel {
    fn default() -> Self {
        Self::paper_like()
    }
}

impl HandModel {
    /// A hand like the paper's: a parallel-jaw gripper opening 0–100 mm, with three
    /// proximity sensors on each fingertip: two looking ahead (tilted 10° outwards) at the
    /// fingertip's front and back edge, one on the outer edge tilted 35° outwards; each with
    /// a 30° half angle and a 100 mm range.
    pub fn paper_like() -> Self {
        let finger = Vector3::new(0.030, 0.015, 0.090);
        let sensor = |name: &str, mount, offset: Vector3<f64>, tilt_deg: f64| {
            let tilt = tilt_deg.to_radians();
            ProximitySensor {
                name: name.to_string(),
                mount,
                offset_m: offset,
                direction: Unit::new_normalize(Vector3::new(0.0, tilt.sin(), tilt.cos())),
                half_angle_rad: 30f64.to_radians(),
                range_m: 0.100,
            }
        };
        let (edge, side) = (0.008, finger.y / 2.0);
        use SensorMount::{LeftFinger, RightFinger};
        Self {
            palm_size_m: Vector3::new(0.030, 0.130, 0.060),
            finger_size_m: finger,
            max_opening_m: 0.100,
            clearance_m: 0.005,
            sensors: vec![
                sensor(
                    "left tip front",
                    LeftFinger,
                    Vector3::new(edge, 0.0, 0.0),
                    10.0,
                ),
                sensor(
                    "left tip back",
                    LeftFinger,
                    Vector3::new(-edge, 0.0, 0.0),
                    10.0,
                ),
                sensor(
                    "right tip front",
                    RightFinger,
                    Vector3::new(edge, 0.0, 0.0),
                    -10.0,
                ),
                sensor(
                    "right tip back",
                    RightFinger,
                    Vector3::new(-edge, 0.0, 0.0),
                    -10.0,
                ),
                sensor("left outer", LeftFinger, Vector3::new(0.0, side, 0.0), 35.0),
                sensor(
                    "right outer",
                    RightFinger,
                    Vector3::new(0.0, -side, 0.0),
                    -35.0,
                ),
            ],
        }
    }

    /// The three hand boxes at `opening_m`, grown by the clearance.
    pub fn boxes(&self, opening_m: f64) -> [HandBox; 3] {
        let c = Vector3::repeat(self.clearance_m);
        let f = self.finger_size_m;
        let p = self.palm_size_m;
        let finger_y = opening_m / 2.0 + f.y / 2.0;
        [
            HandBox {
                part: HandPart::LeftFinger,
                center_m: Vector3::new(0.0, finger_y, -f.z / 2.0),
                half_extents_m: f / 2.0 + c,
            },
            HandBox {
                part: HandPart::RightFinger,
                center_m: Vector3::new(0.0, -finger_y, -f.z / 2.0),
                half_extents_m: f / 2.0 + c,
            },
            HandBox {
                part: HandPart::Palm,
                center_m: Vector3::new(0.0, 0.0, -f.z - p.z / 2.0),
                half_extents_m: p / 2.0 + c,
            },
        ]
    }

    /// The point a mount's offsets are measured from, in the hand frame.
    pub fn mount_point(&self, mount: SensorMount, opening_m: f64) -> Vector3<f64> {
        let finger_y = opening_m / 2.0 + self.finger_size_m.y / 2.0;
        match mount {
            SensorMount::LeftFinger => Vector3::new(0.0, finger_y, 0.0),
            SensorMount::RightFinger => Vector3::new(0.0, -finger_y, 0.0),
            SensorMount::Palm => Vector3::new(0.0, 0.0, -self.finger_size_m.z),
        }
    }

    /// A sensor's apex in the hand frame at `opening_m`.
    pub fn sensor_apex(&self, sensor: &ProximitySensor, opening_m: f64) -> Vector3<f64> {
        self.mount_point(sensor.mount, opening_m) + sensor.offset_m
    }

    /// The hand's width across the jaw (the palm's y size), the default overlap threshold of
    /// the conveyance order.
    pub fn width_m(&self) -> f64 {
        self.palm_size_m
            .y
            .max(self.max_opening_m + 2.0 * self.finger_size_m.y)
    }

    /// Checks sizes, counts and sensor parameters (SI field names).
    pub fn validate(&self) -> Result<(), SceneError> {
        for (i, v) in self.palm_size_m.iter().enumerate() {
            check_positive(|| format!("hand.palm_size_m[{i}]"), *v, 0.5, "m")?;
        }
        for (i, v) in self.finger_size_m.iter().enumerate() {
            check_positive(|| format!("hand.finger_size_m[{i}]"), *v, 0.5, "m")?;
        }
        check_positive(|| "hand.max_opening_m".into(), self.max_opening_m, 0.5, "m")?;
        check_range(
            || "hand.clearance_m".into(),
            self.clearance_m,
            0.0,
            0.05,
            "m",
        )?;
        check_count(
            || "hand.sensors".into(),
            self.sensors.len(),
            MAX_HAND_SENSORS,
        )?;
        for (i, s) in self.sensors.iter().enumerate() {
            check_name(|| format!("hand.sensors[{i}].name"), &s.name)?;
            for (k, v) in s.offset_m.iter().enumerate() {
                check_range(
                    || format!("hand.sensors[{i}].offset_m[{k}]"),
                    *v,
                    -0.2,
                    0.2,
                    "m",
                )?;
            }
            let norm = s.direction.norm();
            if !norm.is_finite() || (norm - 1.0).abs() > 1e-6 {
                return Err(SceneError::invalid(
                    format!("hand.sensors[{i}].direction"),
                    "must be a finite unit vector",
                ));
            }
            check_positive(
                || format!("hand.sensors[{i}].half_angle_rad"),
                s.half_angle_rad,
                80f64.to_radians(),
                "rad",
            )?;
            check_positive(|| format!("hand.sensors[{i}].range_m"), s.range_m, 2.0, "m")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fingers_open_symmetrically() {
        let hand = HandModel::paper_like();
        let [left, right, palm] = hand.boxes(0.06);
        let inner_gap =
            (left.center_m.y - left.half_extents_m.y) - (right.center_m.y + right.half_extents_m.y);
        assert!((inner_gap - (0.06 - 2.0 * hand.clearance_m)).abs() < 1e-12);
        assert!(palm.center_m.z < left.center_m.z);
        assert!((left.center_m.z + left.half_extents_m.z - hand.clearance_m).abs() < 1e-12);
        hand.validate().unwrap();
    }
}
