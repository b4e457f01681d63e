//! Messages of the task level: the supervisor asking the camera for frames and perception
//! for a fresh start, perception reporting what each frame held, and the virtual cell's
//! ground truth (read only by reports and tests, never by the planner).
//!
//! Same rules as [`crate::messages`]: `#[repr(C)]`, fixed capacity, versioned type names,
//! enums as integers. This file is part of [`crate::SCHEMA_FINGERPRINT`].

use iceoryx2::prelude::ZeroCopySend;

use crate::messages::{Name, Pose, Reason, Stamp};

/// Most mark sightings one frame report lists (read or refused).
pub const MAX_SIGHTINGS: usize = 24;
/// Most objects the virtual cell's truth lists.
pub const MAX_TRUTH_OBJECTS: usize = 16;

/// Supervisor → camera: take `frames` frames at the current pose (repeated measurement).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.CaptureRequest")]
pub struct CaptureRequest {
    pub stamp: Stamp,
    /// Non-zero, chosen by the supervisor; echoed in every frame and frame report.
    pub capture_id: u64,
    /// 1..=[`CaptureRequest::MAX_FRAMES`].
    pub frames: u32,
    pub reserved: u32,
    /// Zoom factor (focal length multiplier), 1.0 = none; the camera clamps to its range.
    pub zoom: f64,
}

impl CaptureRequest {
    /// Most frames one capture may ask for.
    pub const MAX_FRAMES: u32 = 16;
}

/// What a [`PerceptionCommand`] asks (its `kind` field).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum PerceptionCommandKind {
    /// Forget every observation (a new task).
    Reset = 1,
    /// Forget one object's observations (it was conveyed).
    Forget = 2,
}

impl PerceptionCommandKind {
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::Reset),
            2 => Some(Self::Forget),
            _ => None,
        }
    }
}

/// Supervisor → perception.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.PerceptionCommand")]
pub struct PerceptionCommand {
    pub stamp: Stamp,
    /// A [`PerceptionCommandKind`] as `u32`.
    pub kind: u32,
    pub reserved: u32,
    /// With `Forget`: the object.
    pub object_name: Name,
}

/// One mark seen in a frame: read (with a pose) or refused (only where it is in the image).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.MarkSighting")]
pub struct MarkSighting {
    /// 1 = read (payload decoded, pose measured), 0 = refused.
    pub read: u32,
    pub mark_index: u32,
    /// With `read`: the object the payload names.
    pub object_name: Name,
    /// Centre of the mark in the image (px).
    pub centre_px: [f64; 2],
    /// Longest side of the mark's image in px (how large it appears: the side least
    /// foreshortened when the mark is seen obliquely).
    pub size_px: f64,
    /// With `read`: `T_robot_mark`.
    pub robot_from_mark: Pose,
    /// Without `read`: why it was refused.
    pub reason: Reason,
}

/// Perception → supervisor: one per frame, after the frame was read (and, for the last
/// frame of a capture, after its observations were averaged, published and fused).
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.FrameReport")]
pub struct FrameReport {
    pub stamp: Stamp,
    pub capture_id: u64,
    pub frame_seq: u64,
    pub frame_index: u32,
    pub frames_in_capture: u32,
    /// Reading time of this frame (detection, pose, QR decoding), wall ns.
    pub read_ns: u64,
    /// Of that, QR decoding.
    pub qr_ns: u64,
    /// `T_robot_camera` at exposure (copied from the frame).
    pub robot_from_camera: Pose,
    /// Zoom at exposure.
    pub zoom: f64,
    pub sightings_len: u32,
    /// 1 when more marks were seen than fit.
    pub truncated: u32,
    pub sightings: [MarkSighting; MAX_SIGHTINGS],
}

/// Where an object of the virtual cell is (the `state` field of [`TruthObject`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum TruthState {
    OnTable = 1,
    Grasped = 2,
    InContainer = 3,
    /// Dropped anywhere else (the floor, a container's rim).
    Elsewhere = 4,
}

impl TruthState {
    pub fn from_raw(raw: u32) -> Option<Self> {
        match raw {
            1 => Some(Self::OnTable),
            2 => Some(Self::Grasped),
            3 => Some(Self::InContainer),
            4 => Some(Self::Elsewhere),
            _ => None,
        }
    }
}

/// One object of the virtual cell, as it really is.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.TruthObject")]
pub struct TruthObject {
    pub name: Name,
    /// A [`TruthState`] as `u32`.
    pub state: u32,
    pub reserved: u32,
    /// With `InContainer`: which.
    pub container: Name,
    /// `T_robot_object`.
    pub robot_from_object: Pose,
}

/// Virtual cell → reports and tests: the ground truth, after every change.
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[repr(C)]
#[type_name("markcell.v1.SimTruth")]
pub struct SimTruth {
    pub stamp: Stamp,
    /// Cell time (the virtual cell may run faster than the wall clock).
    pub cell_time_ns: u64,
    /// The virtual cell's time per wall time.
    pub time_scale: f64,
    /// `T_robot_hand` of the virtual arm.
    pub robot_from_hand: Pose,
    pub jaw_opening_m: f64,
    /// Collisions so far (any contact of hand or carried object that was not a grasp).
    pub collisions: u32,
    pub objects_len: u32,
    /// The first collision, described.
    pub first_collision: Reason,
    pub objects: [TruthObject; MAX_TRUTH_OBJECTS],
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn enums_reject_unknown_raw_values() {
        assert_eq!(PerceptionCommandKind::from_raw(0), None);
        assert_eq!(
            PerceptionCommandKind::from_raw(2),
            Some(PerceptionCommandKind::Forget)
        );
        assert_eq!(TruthState::from_raw(9), None);
        assert_eq!(TruthState::from_raw(3), Some(TruthState::InContainer));
    }

    #[test]
    fn layouts_are_pointer_free_and_aligned() {
        use core::mem::{align_of, size_of};
        assert_eq!(align_of::<FrameReport>(), 8);
        assert_eq!(size_of::<CaptureRequest>(), 16 + 8 + 4 + 4 + 8);
        assert!(size_of::<SimTruth>() < 8 * 1024);
    }
}
