//! The QR payload: round trips for the shipped objects, and hostile input never panics.

use perception::description::ObjectDescription;
use perception::geometry::pose_error;
use perception::payload::{MarkPayload, PayloadError, crc16};
use proptest::prelude::*;

fn shipped() -> Vec<ObjectDescription> {
    perception::objects::ALL
        .iter()
        .map(|(_, t)| ObjectDescription::from_toml_str(t).expect("shipped description"))
        .collect()
}

fn with_crc(mut body: Vec<u8>) -> Vec<u8> {
    let c = crc16(&body);
    body.extend_from_slice(&c.to_le_bytes());
    body
}

#[test]
fn shipped_objects_round_trip_within_quantisation() {
    for d in shipped() {
        for i in 0..d.marks.len() {
            let p = MarkPayload::from_description(&d, i).unwrap();
            let bytes = p.encode().unwrap();
            let q = MarkPayload::decode(&bytes).unwrap();
            assert_eq!(q.name, d.name);
            assert_eq!(q.container, d.container);
            assert_eq!(q.mark_index as usize, i);
            assert_eq!(q.grasps.len(), d.grasps.len());
            assert!((q.size_m - p.size_m).abs() < 1e-4);
            let (dt, dr) = pose_error(&q.object_from_mark, &p.object_from_mark);
            assert!(dt < 1e-4 && dr < 1e-3, "{dt} {dr}");
            for (a, b) in q.grasps.iter().zip(&p.grasps) {
                let (dt, dr) = pose_error(a, b);
                assert!(dt < 1e-4 && dr < 5e-3, "grasp {dt} {dr}");
            }
        }
    }
}

#[test]
fn shipped_payload_sizes_fit_a_low_qr_version() {
    for d in shipped() {
        let p = MarkPayload::from_description(&d, 0).unwrap();
        let design = perception::MarkDesign::new(&p).unwrap();
        println!(
            "{}: {} bytes, QR version {} ({} modules)",
            d.name, design.payload_len, design.qr_version, design.modules
        );
        assert!(
            design.qr_version <= 6,
            "{} needs QR version {}",
            d.name,
            design.qr_version
        );
    }
}

#[test]
fn corrupted_byte_fails_crc() {
    let d = &shipped()[0];
    let mut bytes = MarkPayload::from_description(d, 0)
        .unwrap()
        .encode()
        .unwrap();
    bytes[10] ^= 0x40;
    assert!(matches!(
        MarkPayload::decode(&bytes),
        Err(PayloadError::Crc { .. })
    ));
}

#[test]
fn truncated_and_empty_payloads_are_refused() {
    let d = &shipped()[0];
    let bytes = MarkPayload::from_description(d, 0)
        .unwrap()
        .encode()
        .unwrap();
    for n in 0..bytes.len() {
        assert!(
            MarkPayload::decode(&bytes[..n]).is_err(),
            "prefix of {n} bytes accepted"
        );
        // Even with a valid CRC over the truncated body, parsing must fail cleanly.
        if n > 2 {
            assert!(MarkPayload::decode(&with_crc(bytes[..n - 2].to_vec())).is_err());
        }
    }
}

#[test]
fn wrong_magic_and_version_are_named() {
    let d = &shipped()[0];
    let bytes = MarkPayload::from_description(d, 0)
        .unwrap()
        .encode()
        .unwrap();
    let mut body = bytes[..bytes.len() - 2].to_vec();
    body[0] = b'X';
    assert_eq!(
        MarkPayload::decode(&with_crc(body.clone())),
        Err(PayloadError::Magic(b'X'))
    );
    body[0] = perception::payload::MAGIC;
    body[1] = 9;
    assert_eq!(
        MarkPayload::decode(&with_crc(body)),
        Err(PayloadError::Version(9))
    );
}

#[test]
fn a_quaternion_that_is_not_a_rotation_is_refused() {
    let d = &shipped()[1];
    let p = MarkPayload::from_description(d, 0).unwrap();
    let bytes = p.encode().unwrap();
    let mut body = bytes[..bytes.len() - 2].to_vec();
    // Quaternion follows: 5 header + name + container + size/radius (4) + box (12) + t (6).
    let q_at = 5 + 1 + p.name.len() + 1 + p.container.len() + 4 + 12 + 6;
    for k in 0..4 {
        body[q_at + 2 * k..q_at + 2 * k + 2].copy_from_slice(&20000i16.to_le_bytes());
    }
    let e = MarkPayload::decode(&with_crc(body)).unwrap_err();
    assert!(e.to_string().contains("not a rotation"), "{e}");
}

#[test]
fn too_many_grasps_and_trailing_bytes_are_refused() {
    let d = &shipped()[1];
    let p = MarkPayload::from_description(d, 0).unwrap();
    let bytes = p.encode().unwrap();
    let mut body = bytes[..bytes.len() - 2].to_vec();
    body.push(0);
    assert_eq!(
        MarkPayload::decode(&with_crc(body)),
        Err(PayloadError::Trailing(1))
    );
    let mut body = bytes[..bytes.len() - 2].to_vec();
    let g_at = body.len() - 10 * p.grasps.len() - 1;
    body[g_at] = 200;
    let e = MarkPayload::decode(&with_crc(body)).unwrap_err();
    assert!(e.to_string().contains("grasp_count"), "{e}");
}

#[test]
fn absurd_sizes_are_refused() {
    let d = &shipped()[1];
    let p = MarkPayload::from_description(d, 0).unwrap();
    let bytes = p.encode().unwrap();
    let mut body = bytes[..bytes.len() - 2].to_vec();
    let size_at = 5 + 1 + p.name.len() + 1 + p.container.len();
    body[size_at..size_at + 2].copy_from_slice(&1u16.to_le_bytes()); // 0.1 mm
    let e = MarkPayload::decode(&with_crc(body)).unwrap_err();
    assert!(e.to_string().contains("size"), "{e}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
        let _ = MarkPayload::decode(&bytes);
    }

    #[test]
    fn arbitrary_bodies_with_a_valid_crc_never_panic(mut body in proptest::collection::vec(any::<u8>(), 0..200)) {
        if body.len() >= 2 {
            body[0] = perception::payload::MAGIC;
            body[1] = perception::payload::FORMAT_VERSION;
        }
        let _ = MarkPayload::decode(&with_crc(body));
    }

    #[test]
    fn mutated_valid_payloads_never_panic(idx in 0usize..120, val in any::<u8>()) {
        let d = ObjectDescription::from_toml_str(perception::objects::BOTTLE_500ML).unwrap();
        let bytes = MarkPayload::from_description(&d, 0).unwrap().encode().unwrap();
        let mut body = bytes[..bytes.len() - 2].to_vec();
        let i = idx % body.len();
        body[i] = val;
        if let Ok(p) = MarkPayload::decode(&with_crc(body)) {
            // Whatever decodes must still be sane.
            prop_assert!(p.size_m >= 0.005 && p.size_m <= 0.5);
            prop_assert!(p.mark_index < p.mark_count);
            prop_assert!(p.grasps.len() <= 8);
        }
    }
}
