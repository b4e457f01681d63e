//! The physical hand of the virtual cell: a palm and two finger boxes at a jaw opening, and
//! the proximity sensors on the fingertips.
//!
//! Hand frame: origin at the centre of the fingertip plane, `+z` the approach direction (out
//! of the fingertips, so the fingertips lead), `+y` the jaw direction (the left finger sits
//! at `+y`), `+x = y × z`. The fingers occupy `z ∈ [-finger_z, 0]`, the palm
//! `z ∈ [-finger_z - palm_z, -finger_z]`. The wrist and arm behind the palm are not modelled.
//!
//! The dimensions default to the planner's `HandModel::paper_like` (the sim cannot depend on
//! the controller, so this is its own description): palm 30 x 130 x 60 mm, fingers
//! 30 x 15 x 90 mm, opening 0–100 mm, six sensors. Unlike the planner's boxes these have no
//! clearance: they are the physical hand.

use nalgebra::{Unit, Vector3};

/// One of the three boxes of the hand.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum HandPart {
    /// The palm, behind the fingers.
    Palm,
    /// The finger at `+y`.
    LeftFinger,
    /// The finger at `-y`.
    RightFinger,
}

impl HandPart {
    /// All parts, in the order of [`HandGeometry::boxes`].
    pub const ALL: [HandPart; 3] = [HandPart::Palm, HandPart::LeftFinger, HandPart::RightFinger];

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
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SensorMount {
    /// Relative to the centre of the left fingertip face.
    LeftFinger,
    /// Relative to the centre of the right fingertip face.
    RightFinger,
    /// Relative to the centre of the palm's front face.
    Palm,
}

/// A proximity sensor as mounted.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorSpec {
    /// Name for reports.
    pub name: String,
    /// What it is mounted on.
    pub mount: SensorMount,
    /// Apex relative to the mount point, in hand axes, metres.
    pub offset_m: Vector3<f64>,
    /// Viewing direction in hand axes.
    pub direction: Unit<Vector3<f64>>,
    /// Half opening angle of the field of view, radians.
    pub half_angle_rad: f64,
    /// Largest distance measured, metres.
    pub range_m: f64,
}

/// A sensor's field of view at a jaw opening, in the hand frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorCone {
    /// Apex (the sensor), hand frame, metres.
    pub apex_m: Vector3<f64>,
    /// Axis, hand axes.
    pub direction: Unit<Vector3<f64>>,
    /// Half opening angle, radians.
    pub half_angle_rad: f64,
    /// Range, metres.
    pub range_m: f64,
}

/// One hand box in the hand frame (axes parallel to the hand's).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandBox {
    /// Which part.
    pub part: HandPart,
    /// Centre, hand frame, metres.
    pub center_m: Vector3<f64>,
    /// Half extents, metres.
    pub half_extents_m: Vector3<f64>,
}

/// The parallel-jaw hand: palm, two fingers, proximity sensors.
#[derive(Debug, Clone, PartialEq)]
pub struct HandGeometry {
    /// Palm size along hand x, y, z, metres.
    pub palm_size_m: Vector3<f64>,
    /// Size of one finger along hand x, y (thickness), z (length), metres.
    pub finger_size_m: Vector3<f64>,
    /// Largest jaw opening (between the inner finger faces), metres.
    pub max_opening_m: f64,
    /// The sensors; index i is the i-th reading of [`super::World::sense`].
    pub sensors: Vec<SensorSpec>,
}

impl Default for HandGeometry {
    fn default() -> Self {
        Self::paper_like()
    }
}

/// Most sensors a hand may carry (the width of the controller's watch mask).
pub const MAX_SENSORS: usize = 16;

impl HandGeometry {
    /// The paper-like hand, the same dimensions as the planner's `HandModel::paper_like`:
    /// three sensors per fingertip, two looking ahead at ±8 mm along hand x (tilted 10°
    /// outwards) and one on the outer side (tilted 35° outwards); 30° half angle, 100 mm
    /// range. Order: left front, left back, right front, right back, left outer, right outer.
    pub fn paper_like() -> Self {
        let finger = Vector3::new(0.030, 0.015, 0.090);
        let sensor = |name: &str, mount, offset: Vector3<f64>, tilt_deg: f64| {
            let tilt = f64::to_radians(tilt_deg);
            SensorSpec {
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

    /// The jaw opening clamped to `[0, max_opening_m]` (NaN → closed).
    pub fn clamp_opening(&self, opening_m: f64) -> f64 {
        if opening_m.is_nan() {
            return 0.0;
        }
        opening_m.clamp(0.0, self.max_opening_m)
    }

    /// The three hand boxes at `opening_m`: palm, left finger, right finger.
    pub fn boxes(&self, opening_m: f64) -> [HandBox; 3] {
        let opening_m = self.clamp_opening(opening_m);
        let f = self.finger_size_m;
        let p = self.palm_size_m;
        let finger_y = opening_m / 2.0 + f.y / 2.0;
        [
            HandBox {
                part: HandPart::Palm,
                center_m: Vector3::new(0.0, 0.0, -f.z - p.z / 2.0),
                half_extents_m: p / 2.0,
            },
            HandBox {
                part: HandPart::LeftFinger,
                center_m: Vector3::new(0.0, finger_y, -f.z / 2.0),
                half_extents_m: f / 2.0,
            },
            HandBox {
                part: HandPart::RightFinger,
                center_m: Vector3::new(0.0, -finger_y, -f.z / 2.0),
                half_extents_m: f / 2.0,
            },
        ]
    }

    /// The space between the inner finger faces at `opening_m` (the jaw channel), as a box in
    /// the hand frame: `x` the finger width, `y` the opening, `z` the finger length.
    pub fn channel(&self, opening_m: f64) -> (Vector3<f64>, Vector3<f64>) {
        let opening_m = self.clamp_opening(opening_m);
        let f = self.finger_size_m;
        (
            Vector3::new(0.0, 0.0, -f.z / 2.0),
            Vector3::new(f.x / 2.0, opening_m / 2.0, f.z / 2.0),
        )
    }

    /// The point a mount's offsets are measured from, hand frame, at `opening_m`.
    pub fn mount_point(&self, mount: SensorMount, opening_m: f64) -> Vector3<f64> {
        let finger_y = self.clamp_opening(opening_m) / 2.0 + self.finger_size_m.y / 2.0;
        match mount {
            SensorMount::LeftFinger => Vector3::new(0.0, finger_y, 0.0),
            SensorMount::RightFinger => Vector3::new(0.0, -finger_y, 0.0),
            SensorMount::Palm => Vector3::new(0.0, 0.0, -self.finger_size_m.z),
        }
    }

    /// Sensor `index`'s cone in the hand frame at `opening_m`.
    pub fn cone(&self, index: usize, opening_m: f64) -> Option<SensorCone> {
        let s = self.sensors.get(index)?;
        Some(SensorCone {
            apex_m: self.mount_point(s.mount, opening_m) + s.offset_m,
            direction: s.direction,
            half_angle_rad: s.half_angle_rad,
            range_m: s.range_m,
        })
    }

    /// Every sensor's cone in the hand frame at `opening_m`.
    pub fn cones(&self, opening_m: f64) -> Vec<SensorCone> {
        (0..self.sensors.len())
            .filter_map(|i| self.cone(i, opening_m))
            .collect()
    }

    /// Checks sizes and sensors (field names under `hand.`).
    pub fn validate(&self) -> Result<(), super::WorldError> {
        use super::error::invalid;
        let pos = |field: String, v: f64, max: f64| {
            if !(v.is_finite() && v > 0.0 && v <= max) {
                Err(invalid(field, format!("{v} must be in (0, {max}]")))
            } else {
                Ok(())
            }
        };
        for k in 0..3 {
            pos(format!("hand.palm_size_m[{k}]"), self.palm_size_m[k], 0.5)?;
            pos(
                format!("hand.finger_size_m[{k}]"),
                self.finger_size_m[k],
                0.5,
            )?;
        }
        pos("hand.max_opening_m".into(), self.max_opening_m, 0.5)?;
        if self.sensors.len() > MAX_SENSORS {
            return Err(invalid(
                "hand.sensors",
                format!("{} sensors, at most {MAX_SENSORS}", self.sensors.len()),
            ));
        }
        for (i, s) in self.sensors.iter().enumerate() {
            if s.offset_m.iter().any(|v| !v.is_finite() || v.abs() > 0.5) {
                return Err(invalid(
                    format!("hand.sensors[{i}].offset_m"),
                    "must be finite and within 0.5 m",
                ));
            }
            if s.direction.iter().any(|v| !v.is_finite()) {
                return Err(invalid(
                    format!("hand.sensors[{i}].direction"),
                    "must be finite",
                ));
            }
            if !(s.half_angle_rad.is_finite()
                && s.half_angle_rad > 0.0
                && s.half_angle_rad < 80f64.to_radians())
            {
                return Err(invalid(
                    format!("hand.sensors[{i}].half_angle_rad"),
                    "must be in (0, 80°)",
                ));
            }
            pos(format!("hand.sensors[{i}].range_m"), s.range_m, 2.0)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boxes_and_cones_follow_the_opening() {
        let h = HandGeometry::paper_like();
        let b = h.boxes(0.06);
        assert_eq!(b[1].part, HandPart::LeftFinger);
        // Inner face of the left finger at +30 mm.
        assert!((b[1].center_m.y - b[1].half_extents_m.y - 0.03).abs() < 1e-12);
        assert!((b[2].center_m.y + b[2].half_extents_m.y + 0.03).abs() < 1e-12);
        // Palm directly behind the fingers.
        assert!((b[0].center_m.z - b[0].half_extents_m.z + 0.15).abs() < 1e-12);
        let c = h.cone(0, 0.06).unwrap();
        assert!((c.apex_m - Vector3::new(0.008, 0.0375, 0.0)).norm() < 1e-12);
        assert!(c.direction.y > 0.0 && c.direction.z > 0.9);
        assert_eq!(h.cones(0.1).len(), 6);
        assert!(h.cone(6, 0.1).is_none());
        assert_eq!(h.clamp_opening(f64::NAN), 0.0);
        assert_eq!(h.clamp_opening(0.5), 0.1);
        h.validate().unwrap();
    }
}
