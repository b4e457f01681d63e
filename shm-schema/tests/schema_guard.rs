//! A process built from other sources must be refused with a clear error.

use iceoryx2::prelude::*;
use iceoryx2::service::attribute::{AttributeKey, AttributeSpecifier, AttributeValue};
use shm_schema::bus::FINGERPRINT_KEY;
use shm_schema::{BusError, CellBus, Heartbeat, catalogue};

fn unique_instance(tag: &str) -> String {
    format!(
        "t{}-{}-{}",
        std::process::id(),
        tag,
        shm_schema::time::monotonic_ns() % 1_000_000
    )
}

#[test]
fn same_sources_connect_and_exchange_a_message() {
    let instance = unique_instance("ok");
    let a = CellBus::open(&instance, "a").unwrap();
    let b = CellBus::open(&instance, "b").unwrap();
    let publisher = a
        .publisher::<Heartbeat>(&catalogue::SUPERVISOR_HEARTBEAT)
        .unwrap();
    let subscriber = b
        .subscriber::<Heartbeat>(&catalogue::SUPERVISOR_HEARTBEAT)
        .unwrap();
    publisher
        .send_copy(Heartbeat {
            pid: 42,
            ..Heartbeat::default()
        })
        .unwrap();
    let got = subscriber.receive().unwrap().expect("a sample");
    assert_eq!(got.pid, 42);
}

#[test]
fn camera_frames_travel_as_a_slice_with_their_header() {
    let instance = unique_instance("frames");
    let a = CellBus::open(&instance, "camera").unwrap();
    let b = CellBus::open(&instance, "perception").unwrap();
    let publisher = a.frame_publisher(640 * 480 * 3).unwrap();
    let subscriber = b.frame_subscriber().unwrap();
    let mut sample = publisher.loan_slice_uninit(12).unwrap();
    sample.user_header_mut().capture_id = 7;
    sample.user_header_mut().width_px = 2;
    let sample = sample.write_from_fn(|i| i as u8);
    sample.send().unwrap();
    let got = subscriber.receive().unwrap().expect("a frame");
    assert_eq!(got.user_header().capture_id, 7);
    assert_eq!(got.payload().len(), 12);
    assert_eq!(got.payload()[11], 11);
}

#[test]
fn a_service_with_another_fingerprint_is_refused_by_name() {
    let instance = unique_instance("fp");
    // A process built from other sources, on this user's cell root.
    let config = shm_schema::bus::cell_config().unwrap();
    let node = NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .unwrap();
    let full = format!(
        "markcell/{instance}/{}",
        catalogue::SUPERVISOR_HEARTBEAT.name
    );
    let attrs = AttributeSpecifier::new()
        .define(
            &AttributeKey::new(FINGERPRINT_KEY.as_bytes()).unwrap(),
            &AttributeValue::new(b"00000000deadbeef").unwrap(),
        )
        .unwrap();
    let _foreign = node
        .service_builder(&ServiceName::new(&full).unwrap())
        .publish_subscribe::<Heartbeat>()
        .history_size(1)
        .subscriber_max_buffer_size(8)
        .max_publishers(1)
        .max_subscribers(8)
        .enable_safe_overflow(true)
        .create_with_attributes(&attrs)
        .unwrap();

    let bus = CellBus::open(&instance, "ours").unwrap();
    let err = bus
        .subscriber::<Heartbeat>(&catalogue::SUPERVISOR_HEARTBEAT)
        .unwrap_err();
    assert!(matches!(err, BusError::SchemaMismatch { .. }), "{err}");
    let text = err.to_string();
    assert!(text.contains("00000000deadbeef"), "{text}");
    assert!(text.contains(&full), "{text}");
}

#[test]
fn a_service_with_another_payload_type_is_refused() {
    let instance = unique_instance("ty");
    let bus = CellBus::open(&instance, "x").unwrap();
    let _p = bus
        .publisher::<Heartbeat>(&catalogue::CONTROLLER_HEARTBEAT)
        .unwrap();
    let err = bus
        .subscriber::<shm_schema::Stamp>(&catalogue::CONTROLLER_HEARTBEAT)
        .unwrap_err();
    assert!(matches!(err, BusError::TypeMismatch { .. }), "{err}");
}

#[test]
fn invalid_instance_names_are_rejected() {
    assert!(matches!(
        CellBus::open("../etc", "n"),
        Err(BusError::InvalidInstance(_))
    ));
    assert!(matches!(
        CellBus::open("", "n"),
        Err(BusError::InvalidInstance(_))
    ));
}
