//! The proximity sensor emulators against the host-side decoders, through a virtual CAN bus
//! and a pseudo-terminal. Time is simulated: every figure is exact.

mod common;

use common::{unique_instance, with_watchdog};
use drivers::can::{CanBus, VirtualCanBus};
use drivers::emulator::{
    ProximityCanConfig, ProximityCanNode, ProximitySerialConfig, ProximitySerialNode,
};
use drivers::protocol::proximity::{ProximityReading, SensorStatus};
use drivers::protocol::proximity_can::{ProximityCanError, ProximityCanLayout};
use drivers::protocol::proximity_serial::{ProximitySerialError, SerialFrameDecoder};
use drivers::serial::{PtyLink, PtyPair, SerialError, SerialLink};
use shm_schema::CellBus;
use std::time::{Duration, Instant};

const MS: u64 = 1_000_000;

fn can_pair(tag: &str) -> (CellBus, VirtualCanBus, VirtualCanBus) {
    let cell = CellBus::open(&unique_instance(tag), "prox").unwrap();
    let host = VirtualCanBus::open(&cell, "hand").unwrap();
    let node = VirtualCanBus::open(&cell, "hand").unwrap();
    (cell, host, node)
}

fn drain_can(
    host: &mut VirtualCanBus,
    layout: &ProximityCanLayout,
) -> Vec<Result<ProximityReading, ProximityCanError>> {
    let mut out = Vec::new();
    while let Some(frame) = host.receive().unwrap() {
        if let Some(r) = layout.decode(&frame).transpose() {
            out.push(r);
        }
    }
    out
}

fn config(sensor: u8) -> ProximityCanConfig {
    ProximityCanConfig {
        sensor,
        ..ProximityCanConfig::default()
    }
}

#[test]
fn can_node_sends_at_its_rate_with_counter_distance_and_status() {
    with_watchdog("prox_can_rate", || {
        let (_cell, mut host, bus) = can_pair("proxrate");
        let layout = ProximityCanLayout::default();
        let mut node = ProximityCanNode::new(bus, config(2)).unwrap();
        node.set_distance(0.05);
        // Steps every 0.25 ms for 10 ms at 1 kHz: frames at 0, 1, ..., 10 ms.
        for i in 0..=40u64 {
            node.step(i * MS / 4).unwrap();
        }
        let readings: Vec<_> = drain_can(&mut host, &layout)
            .into_iter()
            .map(Result::unwrap)
            .collect();
        assert_eq!(readings.len(), 11);
        for (i, r) in readings.iter().enumerate() {
            assert_eq!(r.sensor, 2);
            assert_eq!(r.seq, i as u8);
            assert_eq!(r.status, SensorStatus::Ok);
            assert!((r.distance_m - 0.05).abs() < 1e-4);
        }
        node.set_distance(f32::INFINITY);
        node.step(11 * MS).unwrap();
        let r = drain_can(&mut host, &layout).pop().unwrap().unwrap();
        assert_eq!(r.status, SensorStatus::NoTarget);
        assert_eq!(r.distance_m, f32::INFINITY);
        assert_eq!(node.frames_sent(), 12);
    });
}

#[test]
fn can_node_faults_silent_bad_status_and_corrupt_frames() {
    with_watchdog("prox_can_faults", || {
        let (_cell, mut host, bus) = can_pair("proxfault");
        let layout = ProximityCanLayout::default();
        let mut node = ProximityCanNode::new(bus, config(0)).unwrap();
        node.set_distance(0.2);
        node.step(0).unwrap();
        node.set_silent(true);
        for t in 1..=5 {
            assert!(!node.step(t * MS).unwrap());
        }
        assert_eq!(drain_can(&mut host, &layout).len(), 1);
        node.set_silent(false);
        node.force_status(Some(SensorStatus::Fault));
        node.step(6 * MS).unwrap();
        let r = drain_can(&mut host, &layout).pop().unwrap().unwrap();
        assert_eq!(r.status, SensorStatus::Fault);
        assert_eq!(r.seq, 1, "the counter counts frames sent");
        node.force_status(None);
        node.corrupt_next(2);
        for t in 7..=9 {
            node.step(t * MS).unwrap();
        }
        let got = drain_can(&mut host, &layout);
        assert_eq!(
            got[..2],
            [
                Err(ProximityCanError::Checksum { sensor: 0 }),
                Err(ProximityCanError::Checksum { sensor: 0 })
            ]
        );
        assert_eq!(got[2].unwrap().status, SensorStatus::Ok);
        assert_eq!(
            host.malformed_frames(),
            0,
            "corrupt payloads are valid CAN frames"
        );
    });
}

#[test]
fn can_node_samples_a_closure_at_each_frame() {
    with_watchdog("prox_can_closure", || {
        let (_cell, mut host, bus) = can_pair("proxclosure");
        let layout = ProximityCanLayout::default();
        // An object approaching at 10 mm/ms from 100 mm.
        let approach = |now_ns: u64| 0.1 - (now_ns / MS) as f32 * 0.01;
        let mut node = ProximityCanNode::with_source(bus, config(1), approach).unwrap();
        for t in 0..5 {
            node.step(t * MS).unwrap();
        }
        let d: Vec<f32> = drain_can(&mut host, &layout)
            .into_iter()
            .map(|r| r.unwrap().distance_m)
            .collect();
        assert_eq!(d.len(), 5);
        for (i, d) in d.iter().enumerate() {
            assert!((d - (0.1 - i as f32 * 0.01)).abs() < 1e-4, "{d}");
        }
    });
}

#[test]
fn can_node_refuses_a_sensor_outside_its_layout() {
    let (_cell, _host, bus) = can_pair("proxcfg");
    let err = ProximityCanNode::new(bus, config(4))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("proximity sensor") && err.contains("sensor index 4"),
        "{err}"
    );
}

/// Reads from `link` into `decoder` until `n` results came out or 5 s passed.
fn read_serial(
    link: &mut PtyLink,
    decoder: &mut SerialFrameDecoder,
    n: usize,
) -> Vec<Result<ProximityReading, ProximitySerialError>> {
    let mut out = Vec::new();
    let mut buf = [0u8; 64];
    let deadline = Instant::now() + Duration::from_secs(5);
    while out.len() < n && Instant::now() < deadline {
        let len = link.read(&mut buf[..decoder.space().min(64)]).unwrap();
        decoder.push(&buf[..len]);
        while let Some(r) = decoder.next_frame() {
            out.push(r);
        }
        if len == 0 {
            std::thread::yield_now();
        }
    }
    out
}

#[test]
fn serial_node_frames_decode_through_garbage_and_corruption() {
    with_watchdog("prox_serial", || {
        let (device_end, mut host_end) = PtyPair::open().unwrap().into_links();
        let cfg = ProximitySerialConfig {
            sensor: 3,
            period_ns: MS,
        };
        let mut node = ProximitySerialNode::new(device_end, cfg).unwrap();
        let mut decoder = SerialFrameDecoder::new();
        node.set_distance(0.0421);
        for t in 0..5 {
            node.step(t * MS).unwrap();
        }
        let got = read_serial(&mut host_end, &mut decoder, 5);
        assert_eq!(got.len(), 5);
        for (i, r) in got.iter().enumerate() {
            let r = r.unwrap();
            assert_eq!((r.sensor, r.seq, r.status), (3, i as u8, SensorStatus::Ok));
            assert!((r.distance_m - 0.0421).abs() < 1e-4);
        }
        // Garbage, including a false sync word, between frames.
        assert_eq!(
            node.inject_garbage(&[0x00, 0xA5, 0x5A, 0x09, 0xFF, 0xA5]),
            6
        );
        node.step(5 * MS).unwrap();
        node.corrupt_next(1);
        node.step(6 * MS).unwrap();
        node.step(7 * MS).unwrap();
        let got = read_serial(&mut host_end, &mut decoder, 3);
        assert_eq!(got.len(), 3, "{got:?}");
        assert_eq!(got[0].unwrap().seq, 5);
        assert_eq!(got[1], Err(ProximitySerialError::Checksum));
        assert_eq!(got[2].unwrap().seq, 7);
        assert!(decoder.garbage_bytes() >= 6);
        assert_eq!(decoder.bad_frames(), 1);
        assert_eq!(node.frames_dropped(), 0);
    });
}

/// A line that accepts nothing (a stalled UART).
struct Stalled;

impl SerialLink for Stalled {
    fn write(&mut self, _bytes: &[u8]) -> Result<usize, SerialError> {
        Ok(0)
    }
    fn read(&mut self, _buf: &mut [u8]) -> Result<usize, SerialError> {
        Ok(0)
    }
}

#[test]
fn serial_node_drops_whole_frames_when_the_line_stalls() {
    let mut node = ProximitySerialNode::new(Stalled, ProximitySerialConfig::default()).unwrap();
    for t in 0..30 {
        node.step(t * MS).unwrap();
    }
    // 25 frames of 10 bytes fit the 256-byte FIFO; the rest are dropped whole.
    assert_eq!(node.frames_queued(), 25);
    assert_eq!(node.frames_dropped(), 5);
    assert_eq!(node.pending_bytes(), 250);
}
