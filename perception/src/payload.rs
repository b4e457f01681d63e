//! The QR payload: what one printed mark tells the cell about its object.
//!
//! Binary, little-endian, format version 1 (`FORMAT_VERSION`):
//!
//! | bytes | field |
//! | --- | --- |
//! | 1 | magic `0x4D` ('M') |
//! | 1 | format version (1) |
//! | 1 | kind: 0 object, 1 table |
//! | 1 | mark index (< mark count) |
//! | 1 | mark count (1..=16) |
//! | 1 + n | object name: length (1..=24) then ASCII `[A-Za-z0-9_.-]` |
//! | 1 + n | container: length (0..=16) then ASCII |
//! | 2 | mark side, u16, 0.1 mm (5..=500 mm) |
//! | 2 | cylinder radius, u16, 0.1 mm; 0 = flat (else ≥ 10 mm, wrap ≤ 149°) |
//! | 12 | box min x,y,z, max x,y,z: i16, 0.5 mm (±16 m range; min < max) |
//! | 14 | object_from_mark: translation i16 ×3, 0.1 mm; quaternion w,x,y,z i16 ×4, 1/32767 (‖q‖ must be 1 ± 0.01) |
//! | 1 | grasp count (0..=8) |
//! | 10 each | grasp object_from_hand: translation i16 ×3, 0.1 mm; rotation u32 "smallest three" (2-bit index of the largest component, 3 × 10-bit others; their squares must sum to ≤ 1) |
//! | 2 | CRC-16/CCITT-FALSE of every byte before it |
//!
//! Decoding checks length, CRC, magic, version, every bound and rotation, and that nothing
//! trails; any failure names the field. It never panics on any input (property-tested).

use crate::description::{
    BoxShape, Kind, MAX_CONTAINER_LEN, MAX_GRASPS, MAX_MARKS, MAX_NAME_LEN, MAX_WRAP_RAD, MarkSpec,
    ObjectDescription, Surface, check_name,
};
use crate::geometry::Pose;
use nalgebra::{Quaternion, Translation3, UnitQuaternion, Vector3};

/// Payload magic byte.
pub const MAGIC: u8 = 0x4D;
/// Payload format version this build reads and writes.
pub const FORMAT_VERSION: u8 = 1;
/// Largest payload this format can produce.
pub const MAX_PAYLOAD_LEN: usize =
    5 + 1 + MAX_NAME_LEN + 1 + MAX_CONTAINER_LEN + 4 + 12 + 14 + 1 + 10 * MAX_GRASPS + 2;

/// What a mark says (one mark of one object).
#[derive(Debug, Clone, PartialEq)]
pub struct MarkPayload {
    pub kind: Kind,
    pub name: String,
    pub container: String,
    pub mark_index: u8,
    pub mark_count: u8,
    pub size_m: f64,
    pub surface: Surface,
    pub shape: BoxShape,
    pub object_from_mark: Pose,
    pub grasps: Vec<Pose>,
}

/// Why a payload was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PayloadError {
    #[error("payload too short ({0} bytes)")]
    TooShort(usize),
    #[error("payload too long ({0} bytes, at most {MAX_PAYLOAD_LEN})")]
    TooLong(usize),
    #[error("payload CRC mismatch (stored {stored:#06x}, computed {computed:#06x})")]
    Crc { stored: u16, computed: u16 },
    #[error("not a mark payload (magic byte {0:#04x})")]
    Magic(u8),
    #[error("payload format version {0} is not supported (this build reads {FORMAT_VERSION})")]
    Version(u8),
    #[error("payload truncated while reading `{0}`")]
    Truncated(&'static str),
    #[error("payload field `{field}`: {why}")]
    Invalid { field: &'static str, why: String },
    #[error("payload has {0} trailing bytes")]
    Trailing(usize),
    #[error("cannot encode `{field}`: {why}")]
    Encode { field: &'static str, why: String },
}

fn inval(field: &'static str, why: impl Into<String>) -> PayloadError {
    PayloadError::Invalid {
        field,
        why: why.into(),
    }
}

/// CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF; the catalogue's CRC-16/IBM-3740).
pub fn crc16(data: &[u8]) -> u16 {
    const CCITT_FALSE: crc::Crc<u16> = crc::Crc::<u16>::new(&crc::CRC_16_IBM_3740);
    CCITT_FALSE.checksum(data)
}

fn q_i16(field: &'static str, v: f64, step: f64) -> Result<i16, PayloadError> {
    let q = (v / step).round();
    if !q.is_finite() || q < i16::MIN as f64 || q > i16::MAX as f64 {
        return Err(PayloadError::Encode {
            field,
            why: format!("{v} out of range"),
        });
    }
    Ok(q as i16)
}

fn q_u16(field: &'static str, v: f64, step: f64) -> Result<u16, PayloadError> {
    let q = (v / step).round();
    if !q.is_finite() || q < 0.0 || q > u16::MAX as f64 {
        return Err(PayloadError::Encode {
            field,
            why: format!("{v} out of range"),
        });
    }
    Ok(q as u16)
}

const T_STEP: f64 = 1e-4; // 0.1 mm
const BOX_STEP: f64 = 5e-4; // 0.5 mm
const Q_SCALE: f64 = 32767.0;

fn pack_smallest_three(q: &UnitQuaternion<f64>) -> u32 {
    let c = q.coords; // x, y, z, w
    let comps = [c.w, c.x, c.y, c.z];
    let mut imax = 0;
    for i in 1..4 {
        if comps[i].abs() > comps[imax].abs() {
            imax = i;
        }
    }
    let sign = if comps[imax] < 0.0 { -1.0 } else { 1.0 };
    let mut out = (imax as u32) << 30;
    let mut shift = 20;
    for (i, v) in comps.iter().enumerate() {
        if i == imax {
            continue;
        }
        let s = (v * sign) * std::f64::consts::SQRT_2; // in [-1, 1]
        let code = ((s + 1.0) * 511.5).round().clamp(0.0, 1023.0) as u32;
        out |= code << shift;
        shift -= 10;
    }
    out
}

fn unpack_smallest_three(bits: u32) -> Result<UnitQuaternion<f64>, PayloadError> {
    let imax = (bits >> 30) as usize;
    let mut others = [0.0; 3];
    let mut shift = 20;
    for o in others.iter_mut() {
        let code = ((bits >> shift) & 0x3FF) as f64;
        *o = (code / 511.5 - 1.0) / std::f64::consts::SQRT_2;
        shift -= 10;
    }
    let ss: f64 = others.iter().map(|v| v * v).sum();
    if ss > 1.0 + 1e-6 {
        return Err(inval(
            "grasps.rotation",
            format!("not a rotation (sum of squares {ss:.4} > 1)"),
        ));
    }
    let largest = (1.0 - ss).max(0.0).sqrt();
    // A canonical code has its largest component really the largest.
    if others.iter().any(|v| v.abs() > largest + 2e-3) {
        return Err(inval("grasps.rotation", "not a canonical rotation code"));
    }
    let mut comps = [0.0; 4];
    let mut k = 0;
    for (i, c) in comps.iter_mut().enumerate() {
        if i == imax {
            *c = largest;
        } else {
            *c = others[k];
            k += 1;
        }
    }
    let q = Quaternion::new(comps[0], comps[1], comps[2], comps[3]);
    Ok(UnitQuaternion::from_quaternion(q))
}

impl MarkPayload {
    /// The payload of mark `index` of a description.
    pub fn from_description(d: &ObjectDescription, index: usize) -> Result<Self, PayloadError> {
        let m: &MarkSpec = d.marks.get(index).ok_or(PayloadError::Encode {
            field: "mark_index",
            why: format!("description has {} marks", d.marks.len()),
        })?;
        Ok(MarkPayload {
            kind: d.kind,
            name: d.name.clone(),
            container: d.container.clone(),
            mark_index: index as u8,
            mark_count: d.marks.len() as u8,
            size_m: m.size_m,
            surface: m.surface,
            shape: d.shape,
            object_from_mark: m.object_from_mark,
            grasps: d.grasps.clone(),
        })
    }

    /// Encode to bytes.
    pub fn encode(&self) -> Result<Vec<u8>, PayloadError> {
        let enc = |field, why: &str| PayloadError::Encode {
            field,
            why: why.into(),
        };
        check_name("name", &self.name, MAX_NAME_LEN, false)
            .map_err(|e| enc("name", &e.to_string()))?;
        check_name("container", &self.container, MAX_CONTAINER_LEN, true)
            .map_err(|e| enc("container", &e.to_string()))?;
        if self.grasps.len() > MAX_GRASPS {
            return Err(enc("grasps", "too many"));
        }
        if self.mark_count == 0
            || self.mark_count as usize > MAX_MARKS
            || self.mark_index >= self.mark_count
        {
            return Err(enc("mark_index", "index must be < count <= 16"));
        }
        let mut b = vec![MAGIC, FORMAT_VERSION];
        b.push(match self.kind {
            Kind::Object => 0,
            Kind::Table => 1,
        });
        b.push(self.mark_index);
        b.push(self.mark_count);
        b.push(self.name.len() as u8);
        b.extend_from_slice(self.name.as_bytes());
        b.push(self.container.len() as u8);
        b.extend_from_slice(self.container.as_bytes());
        b.extend_from_slice(&q_u16("size", self.size_m, T_STEP)?.to_le_bytes());
        let r = match self.surface {
            Surface::Plane => 0,
            Surface::Cylinder { radius_m } => q_u16("radius", radius_m, T_STEP)?.max(1),
        };
        b.extend_from_slice(&r.to_le_bytes());
        for v in self.shape.min.iter().chain(self.shape.max.iter()) {
            b.extend_from_slice(&q_i16("shape", *v, BOX_STEP)?.to_le_bytes());
        }
        let t = self.object_from_mark.translation.vector;
        for v in [t.x, t.y, t.z] {
            b.extend_from_slice(&q_i16("object_from_mark.translation", v, T_STEP)?.to_le_bytes());
        }
        let mut q = self.object_from_mark.rotation.coords;
        if q.w < 0.0 {
            q = -q;
        }
        for v in [q.w, q.x, q.y, q.z] {
            b.extend_from_slice(
                &q_i16("object_from_mark.rotation", v, 1.0 / Q_SCALE)?.to_le_bytes(),
            );
        }
        b.push(self.grasps.len() as u8);
        for g in &self.grasps {
            let t = g.translation.vector;
            for v in [t.x, t.y, t.z] {
                b.extend_from_slice(&q_i16("grasps.translation", v, T_STEP)?.to_le_bytes());
            }
            b.extend_from_slice(&pack_smallest_three(&g.rotation).to_le_bytes());
        }
        let crc = crc16(&b);
        b.extend_from_slice(&crc.to_le_bytes());
        Ok(b)
    }

    /// Decode and validate untrusted bytes.
    pub fn decode(bytes: &[u8]) -> Result<Self, PayloadError> {
        if bytes.len() < 8 {
            return Err(PayloadError::TooShort(bytes.len()));
        }
        if bytes.len() > MAX_PAYLOAD_LEN {
            return Err(PayloadError::TooLong(bytes.len()));
        }
        let (body, crc_bytes) = bytes.split_at(bytes.len() - 2);
        let stored = u16::from_le_bytes([crc_bytes[0], crc_bytes[1]]);
        let computed = crc16(body);
        if stored != computed {
            return Err(PayloadError::Crc { stored, computed });
        }
        let mut r = Reader { b: body, pos: 0 };
        let magic = r.u8("magic")?;
        if magic != MAGIC {
            return Err(PayloadError::Magic(magic));
        }
        let version = r.u8("version")?;
        if version != FORMAT_VERSION {
            return Err(PayloadError::Version(version));
        }
        let kind = match r.u8("kind")? {
            0 => Kind::Object,
            1 => Kind::Table,
            k => return Err(inval("kind", format!("unknown kind {k}"))),
        };
        let mark_index = r.u8("mark_index")?;
        let mark_count = r.u8("mark_count")?;
        if mark_count == 0 || mark_count as usize > MAX_MARKS {
            return Err(inval("mark_count", format!("{mark_count} not in 1..=16")));
        }
        if mark_index >= mark_count {
            return Err(inval(
                "mark_index",
                format!("{mark_index} >= mark_count {mark_count}"),
            ));
        }
        let name = r.string("name", MAX_NAME_LEN)?;
        check_name("name", &name, MAX_NAME_LEN, false).map_err(|e| inval("name", e.to_string()))?;
        let container = r.string("container", MAX_CONTAINER_LEN)?;
        check_name("container", &container, MAX_CONTAINER_LEN, true)
            .map_err(|e| inval("container", e.to_string()))?;
        let size_m = r.u16("size")? as f64 * T_STEP;
        if !(0.005..=0.5).contains(&size_m) {
            return Err(inval(
                "size",
                format!("{:.1} mm not in 5..=500 mm", size_m * 1e3),
            ));
        }
        let radius_m = r.u16("radius")? as f64 * T_STEP;
        let surface = if radius_m == 0.0 {
            Surface::Plane
        } else {
            if radius_m < 0.01 {
                return Err(inval("radius", format!("{:.1} mm < 10 mm", radius_m * 1e3)));
            }
            if size_m / radius_m > MAX_WRAP_RAD {
                return Err(inval("radius", "mark would wrap more than 149 deg"));
            }
            Surface::Cylinder { radius_m }
        };
        let mut bx = [0.0; 6];
        for v in bx.iter_mut() {
            *v = r.i16("shape")? as f64 * BOX_STEP;
        }
        for a in 0..3 {
            if bx[a + 3] <= bx[a] {
                return Err(inval("shape", "box max must exceed min on every axis"));
            }
        }
        let shape = BoxShape {
            min: [bx[0], bx[1], bx[2]],
            max: [bx[3], bx[4], bx[5]],
        };
        let object_from_mark = {
            let t = r.vec3("object_from_mark.translation")?;
            let mut q = [0.0; 4];
            for v in q.iter_mut() {
                *v = r.i16("object_from_mark.rotation")? as f64 / Q_SCALE;
            }
            let quat = Quaternion::new(q[0], q[1], q[2], q[3]);
            let n = quat.norm();
            if !(0.99..=1.01).contains(&n) {
                return Err(inval(
                    "object_from_mark.rotation",
                    format!("not a rotation (quaternion norm {n:.4})"),
                ));
            }
            Pose::from_parts(Translation3::from(t), UnitQuaternion::from_quaternion(quat))
        };
        let n_grasps = r.u8("grasp_count")? as usize;
        if n_grasps > MAX_GRASPS {
            return Err(inval("grasp_count", format!("{n_grasps} > {MAX_GRASPS}")));
        }
        let mut grasps = Vec::with_capacity(n_grasps);
        for _ in 0..n_grasps {
            let t = r.vec3("grasps.translation")?;
            let bits = r.u32("grasps.rotation")?;
            let q = unpack_smallest_three(bits)?;
            grasps.push(Pose::from_parts(Translation3::from(t), q));
        }
        if r.pos != body.len() {
            return Err(PayloadError::Trailing(body.len() - r.pos));
        }
        Ok(MarkPayload {
            kind,
            name,
            container,
            mark_index,
            mark_count,
            size_m,
            surface,
            shape,
            object_from_mark,
            grasps,
        })
    }
}

struct Reader<'a> {
    b: &'a [u8],
    pos: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize, field: &'static str) -> Result<&[u8], PayloadError> {
        let end = self
            .pos
            .checked_add(n)
            .ok_or(PayloadError::Truncated(field))?;
        let s = self
            .b
            .get(self.pos..end)
            .ok_or(PayloadError::Truncated(field))?;
        self.pos = end;
        Ok(s)
    }
    fn u8(&mut self, f: &'static str) -> Result<u8, PayloadError> {
        Ok(self.take(1, f)?[0])
    }
    fn u16(&mut self, f: &'static str) -> Result<u16, PayloadError> {
        let s = self.take(2, f)?;
        Ok(u16::from_le_bytes([s[0], s[1]]))
    }
    fn i16(&mut self, f: &'static str) -> Result<i16, PayloadError> {
        let s = self.take(2, f)?;
        Ok(i16::from_le_bytes([s[0], s[1]]))
    }
    fn u32(&mut self, f: &'static str) -> Result<u32, PayloadError> {
        let s = self.take(4, f)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn vec3(&mut self, f: &'static str) -> Result<Vector3<f64>, PayloadError> {
        Ok(Vector3::new(
            self.i16(f)? as f64 * T_STEP,
            self.i16(f)? as f64 * T_STEP,
            self.i16(f)? as f64 * T_STEP,
        ))
    }
    fn string(&mut self, f: &'static str, max: usize) -> Result<String, PayloadError> {
        let n = self.u8(f)? as usize;
        if n > max {
            return Err(inval(f, format!("length {n} > {max}")));
        }
        let s = self.take(n, f)?;
        String::from_utf8(s.to_vec()).map_err(|_| inval(f, "not ASCII/UTF-8"))
    }
}
