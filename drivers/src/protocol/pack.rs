//! Fixed-point packing of a Cartesian pose into two classic CAN payloads.
//!
//! Position: x, y, z as 20-bit two's complement in 5 µm units (range ±2.621 m), packed
//! little-endian into the first 60 bits of an 8-byte payload; the top 4 bits carry the low
//! nibble of the sequence number that ties the position to its rotation frame.
//! Rotation: the unit quaternion in "smallest three" form: the component of largest magnitude
//! is made positive (q and −q are the same rotation) and left out; the other three, each
//! within ±1/√2, go as i16 scaled by 32767·√2, little-endian in bytes 0..6, in x, y, z, w
//! order skipping the dropped one. Byte 6: bits 7..6 the dropped component's index (0 = x …
//! 3 = w), bits 5..0 the sequence number (it wraps at 64). Byte 7: CRC-8/J1850 over the
//! position payload and bytes 0..7 of the rotation payload, so a position and a rotation from
//! different setpoints never combine. Resolution: better than 0.005° everywhere.

use super::crc::crc8_j1850;
use shm_schema::Pose;

/// Position resolution.
pub const POSITION_STEP_M: f64 = 5e-6;
const POS_MAX: i32 = (1 << 19) - 1;
const POS_MIN: i32 = -(1 << 19);
const QUAT_SCALE: f64 = 32767.0 * core::f64::consts::SQRT_2;
/// Sequence numbers on the wire wrap at this value.
pub const SEQ_MODULO: u8 = 64;

/// Why a pose cannot be packed or unpacked.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum PackError {
    #[error("pose is not finite or its quaternion is not unit length")]
    InvalidPose,
    #[error("position {0:.4} m is outside the ±2.62 m range of the wire format")]
    OutOfRange(f64),
    #[error(
        "rotation payload is not a unit quaternion (sum of the three small components² = {0:.4})"
    )]
    NotAQuaternion(f64),
    #[error("rotation checksum mismatch: position and rotation frames do not belong together")]
    Checksum,
}

fn quantise(v: f64) -> Result<i32, PackError> {
    let q = (v / POSITION_STEP_M).round();
    if !(POS_MIN as f64..=POS_MAX as f64).contains(&q) {
        return Err(PackError::OutOfRange(v));
    }
    Ok(q as i32)
}

/// Packs a pose into (position payload, rotation payload).
pub fn pack_pose(pose: &Pose, seq: u8) -> Result<([u8; 8], [u8; 8]), PackError> {
    if !pose.is_valid() {
        return Err(PackError::InvalidPose);
    }
    let mut bits: u64 = 0;
    for (i, &v) in pose.translation_m.iter().enumerate() {
        let q = quantise(v)? as u32 & 0xF_FFFF;
        bits |= (q as u64) << (20 * i);
    }
    bits |= ((seq & 0x0F) as u64) << 60;
    let position = bits.to_le_bytes();

    let mut q = pose.rotation_xyzw;
    let mut largest = 0;
    for i in 1..4 {
        if q[i].abs() > q[largest].abs() {
            largest = i;
        }
    }
    if q[largest] < 0.0 {
        q.iter_mut().for_each(|v| *v = -*v);
    }
    let mut rotation = [0u8; 8];
    for (slot, i) in (0..4).filter(|&i| i != largest).enumerate() {
        let v = (q[i] * QUAT_SCALE).round().clamp(-32767.0, 32767.0) as i16;
        rotation[2 * slot..2 * slot + 2].copy_from_slice(&v.to_le_bytes());
    }
    rotation[6] = ((largest as u8) << 6) | (seq % SEQ_MODULO);
    rotation[7] = pair_crc(&position, &rotation);
    Ok((position, rotation))
}

fn pair_crc(position: &[u8; 8], rotation: &[u8; 8]) -> u8 {
    let mut buf = [0u8; 15];
    buf[..8].copy_from_slice(position);
    buf[8..].copy_from_slice(&rotation[..7]);
    crc8_j1850(&buf)
}

/// The sequence nibble carried by a position payload.
pub fn position_seq_nibble(position: &[u8; 8]) -> u8 {
    position[7] >> 4
}

/// The sequence number (0..64) carried by a rotation payload.
pub fn rotation_seq(rotation: &[u8; 8]) -> u8 {
    rotation[6] & 0x3F
}

/// Unpacks a (position, rotation) pair; the checksum ties them together.
pub fn unpack_pose(position: &[u8; 8], rotation: &[u8; 8]) -> Result<Pose, PackError> {
    if pair_crc(position, rotation) != rotation[7] {
        return Err(PackError::Checksum);
    }
    let bits = u64::from_le_bytes(*position);
    let mut translation_m = [0.0; 3];
    for (i, t) in translation_m.iter_mut().enumerate() {
        let raw = ((bits >> (20 * i)) & 0xF_FFFF) as u32;
        // Sign-extend 20 bits.
        let signed = ((raw << 12) as i32) >> 12;
        *t = signed as f64 * POSITION_STEP_M;
    }
    let largest = (rotation[6] >> 6) as usize;
    let mut q = [0.0; 4];
    let mut n2 = 0.0;
    for (slot, i) in (0..4).filter(|&i| i != largest).enumerate() {
        let v =
            i16::from_le_bytes([rotation[2 * slot], rotation[2 * slot + 1]]) as f64 / QUAT_SCALE;
        q[i] = v;
        n2 += v * v;
    }
    // The dropped component is the largest, so the other three sum to at most 3/4.
    if n2 > 0.75 + 1e-3 {
        return Err(PackError::NotAQuaternion(n2));
    }
    q[largest] = (1.0 - n2).sqrt();
    Ok(Pose {
        translation_m,
        rotation_xyzw: q,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn quat_angle(a: [f64; 4], b: [f64; 4]) -> f64 {
        let dot: f64 = a.iter().zip(b.iter()).map(|(x, y)| x * y).sum();
        2.0 * dot.abs().min(1.0).acos()
    }

    proptest! {
        #[test]
        fn round_trip_within_resolution(
            x in -2.6f64..2.6, y in -2.6f64..2.6, z in -2.6f64..2.6,
            qx in -1.0f64..1.0, qy in -1.0f64..1.0, qz in -1.0f64..1.0, qw in -1.0f64..1.0,
            seq in any::<u8>(),
        ) {
            let n = (qx*qx + qy*qy + qz*qz + qw*qw).sqrt();
            prop_assume!(n > 0.1);
            let pose = Pose { translation_m: [x, y, z], rotation_xyzw: [qx/n, qy/n, qz/n, qw/n] };
            let (p, r) = pack_pose(&pose, seq).unwrap();
            prop_assert_eq!(position_seq_nibble(&p), seq & 0xF);
            prop_assert_eq!(rotation_seq(&r), seq % SEQ_MODULO);
            let back = unpack_pose(&p, &r).unwrap();
            for i in 0..3 {
                prop_assert!((back.translation_m[i] - pose.translation_m[i]).abs() <= POSITION_STEP_M);
            }
            // 16-bit smallest-three components: under 0.005 degree.
            prop_assert!(quat_angle(back.rotation_xyzw, pose.rotation_xyzw) < 8.7e-5);
        }

        #[test]
        fn arbitrary_payloads_never_panic(p in any::<[u8; 8]>(), r in any::<[u8; 8]>()) {
            let _ = unpack_pose(&p, &r);
        }
    }

    #[test]
    fn out_of_range_and_invalid_poses_are_refused() {
        let mut pose = Pose::IDENTITY;
        pose.translation_m[2] = 3.0;
        assert!(matches!(pack_pose(&pose, 0), Err(PackError::OutOfRange(_))));
        pose.translation_m[2] = f64::NAN;
        assert_eq!(pack_pose(&pose, 0), Err(PackError::InvalidPose));
    }

    #[test]
    fn mixed_frames_fail_the_checksum() {
        let mut a = Pose::IDENTITY;
        a.translation_m = [0.1, 0.2, 0.3];
        let b = Pose::IDENTITY;
        let (pa, _) = pack_pose(&a, 1).unwrap();
        let (_, rb) = pack_pose(&b, 1).unwrap();
        assert_eq!(unpack_pose(&pa, &rb), Err(PackError::Checksum));
    }
}
