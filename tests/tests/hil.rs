//! Hardware-in-loop tests on SocketCAN virtual buses `vcan0` and `vcan1`.
//!
//! Run them with `tests/hil/run.sh`: on a host whose kernel has CAN it runs them directly
//! (after creating vcan0/vcan1), otherwise inside a throw-away QEMU guest that has both
//! (tests/hil/qemu-runner.sh, see tests/hil/README.md).
//!
//! Rules for every test in this file:
//! - Start with `let Some(_buses) = hil::exclusive("<test name>", &["vcan0", ...]) else { return };`.
//!   It skips the test (prints `SKIPPED: ...`) when a bus is missing, or fails it when
//!   `MARKCELL_HIL_REQUIRED=1` (the runner and CI set that), and it holds a lock so that tests
//!   of this binary never share the buses with each other: each test owns all traffic on them.
//! - Open sockets with `hil::open(...)` (or the project's own `drivers::can::SocketCanBus`).
//! - Every wait is bounded by a deadline (`hil::DEADLINE`); no test asserts on timing.
//!
//! The camera tests at the end use the guest's V4L2 test driver vivid (`/dev/video0`)
//! instead of the buses: they start with `vivid::device(...)`, which skips them where vivid
//! is not loaded and fails them where the runner loaded it (`MARKCELL_HIL_VIVID=1`).

use std::io;
use std::time::Instant;

use drivers::can::{CanBus, SocketCanBus};
use drivers::emulator::{ArmEmulator, ProximityCanConfig, ProximityCanNode};
use drivers::protocol::arm_can::{
    ArmCanLayout, ArmCommand, ArmCommandDecoder, ArmReport, ArmReportDecoder, ArmState,
    ControlCommand, StopReason,
};
use drivers::protocol::proximity::{ProximityReading, SensorStatus};
use drivers::protocol::proximity_can::ProximityCanLayout;
use markcell_tests::{
    ControllerOptions, ControllerProcess, FAR_M, NEAR_M, Rig, TEST_LIMIT, Watchdog,
    can_sensor_nodes, instance_name, open_cell,
};
use shm_schema::{AbortCause, ControllerMode};
use socketcan::{CanFrame, CanSocket, EmbeddedFrame, ExtendedId, Id, StandardId};

/// Helpers shared by every HIL test.
mod hil {
    use std::io;
    use std::sync::{Mutex, MutexGuard};
    use std::time::{Duration, Instant};

    use socketcan::{CanFrame, CanSocket, Socket};

    /// The longest any single wait in these tests may take before the test fails.
    /// Generous: the guest runs under emulation (system calls ~8x slower than the host).
    pub const DEADLINE: Duration = Duration::from_secs(20);

    /// True when a missing bus must fail the test instead of skipping it.
    pub fn required() -> bool {
        std::env::var("MARKCELL_HIL_REQUIRED").is_ok_and(|v| v == "1")
    }

    /// True inside the QEMU guest of tests/hil/qemu-runner.sh.
    pub fn in_guest() -> bool {
        std::env::var("MARKCELL_HIL_GUEST").is_ok_and(|v| v == "1")
    }

    /// Why `iface` cannot be used for CAN, or `None` when a raw CAN socket binds to it.
    pub fn unavailable(iface: &str) -> Option<String> {
        match CanSocket::open(iface) {
            Ok(_) => None,
            Err(e) => Some(e.to_string()),
        }
    }

    /// Skips (returns `false` after printing `SKIPPED: ...`) or, with `MARKCELL_HIL_REQUIRED=1`,
    /// fails the test when any of `ifaces` cannot be opened.
    pub fn require_vcans(test: &str, ifaces: &[&str]) -> bool {
        for iface in ifaces {
            if let Some(reason) = unavailable(iface) {
                let msg = format!("{test}: {iface} unavailable ({reason}); run tests/hil/run.sh");
                assert!(!required(), "MARKCELL_HIL_REQUIRED=1 but {msg}");
                println!("SKIPPED: {msg}");
                return false;
            }
        }
        true
    }

    /// A socket bound to `iface`, or `None` when the test is skipped (see [`require_vcans`]).
    #[allow(dead_code)] // for tests that need one socket and nothing else
    pub fn require_vcan(test: &str, iface: &str) -> Option<CanSocket> {
        if require_vcans(test, &[iface]) {
            Some(open(iface))
        } else {
            None
        }
    }

    static BUSES: Mutex<()> = Mutex::new(());

    /// Exclusive use of the vcan buses for one test (tests of a binary run in parallel
    /// threads; frames of one test must not reach another's sockets). `None`: skip the test.
    pub fn exclusive(test: &str, ifaces: &[&str]) -> Option<MutexGuard<'static, ()>> {
        // A test that failed while holding the lock leaves it poisoned; the buses are still fine.
        let guard = BUSES
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        require_vcans(test, ifaces).then_some(guard)
    }

    /// A raw CAN socket on `iface`, panicking with the interface name on failure.
    pub fn open(iface: &str) -> CanSocket {
        match CanSocket::open(iface) {
            Ok(s) => s,
            Err(e) => panic!("cannot open a CAN socket on {iface}: {e}"),
        }
    }

    /// Sends `frame`, retrying while the kernel's queue is full, until `deadline`.
    pub fn send(sock: &CanSocket, frame: &CanFrame, deadline: Instant) -> io::Result<()> {
        loop {
            match sock.write_frame(frame) {
                Ok(()) => return Ok(()),
                Err(e)
                    if matches!(e.raw_os_error(), Some(libc::ENOBUFS) | Some(libc::EAGAIN))
                        && Instant::now() < deadline =>
                {
                    std::thread::sleep(Duration::from_millis(1));
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// The next frame on `sock`, or an error once `deadline` has passed.
    pub fn recv(sock: &CanSocket, deadline: Instant) -> io::Result<CanFrame> {
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "no frame before the deadline",
                ));
            }
            match sock.read_frame_timeout(left) {
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                other => return other,
            }
        }
    }

    /// Asks the kernel for a receive buffer of `bytes` (beyond `rmem_max` when the process may,
    /// as root in the guest can); returns what the socket got.
    pub fn grow_receive_buffer(sock: &CanSocket, bytes: usize) -> usize {
        use std::os::fd::AsRawFd;
        let want = libc::c_int::try_from(bytes).unwrap_or(libc::c_int::MAX);
        let len = libc::socklen_t::try_from(std::mem::size_of::<libc::c_int>()).unwrap_or(4);
        // SAFETY: a valid socket fd and a pointer to a live c_int of the stated length.
        let forced = unsafe {
            libc::setsockopt(
                sock.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_RCVBUFFORCE,
                (&want as *const libc::c_int).cast(),
                len,
            )
        };
        if forced != 0 {
            let _ = sock.as_raw_socket().set_recv_buffer_size(bytes);
        }
        sock.as_raw_socket().recv_buffer_size().unwrap_or(0)
    }
}

fn std_id(raw: u16) -> Id {
    Id::Standard(StandardId::new(raw).expect("standard id fits 11 bits"))
}

fn ext_id(raw: u32) -> Id {
    Id::Extended(ExtendedId::new(raw).expect("extended id fits 29 bits"))
}

fn frame(id: Id, data: &[u8]) -> CanFrame {
    CanFrame::new(id, data).expect("a classic CAN data frame of at most 8 bytes")
}

fn deadline() -> Instant {
    Instant::now() + hil::DEADLINE
}

/// Sends each frame on `tx` and checks that `rx` receives exactly it: same id, same
/// standard/extended format, same data, nothing else in between.
fn assert_round_trip(tx: &CanSocket, rx: &CanSocket, frames: &[CanFrame]) {
    for sent in frames {
        hil::send(tx, sent, deadline()).unwrap_or_else(|e| panic!("send {sent:?}: {e}"));
        let got = hil::recv(rx, deadline()).unwrap_or_else(|e| panic!("receive {sent:?}: {e}"));
        assert_eq!(got.id(), sent.id(), "id of {got:?} (sent {sent:?})");
        assert_eq!(
            got.is_extended(),
            sent.is_extended(),
            "id format of {got:?} (sent {sent:?})"
        );
        assert!(!got.is_remote_frame(), "{got:?} arrived as a remote frame");
        assert_eq!(got.data(), sent.data(), "data of {got:?} (sent {sent:?})");
        assert_eq!(got, *sent);
    }
}

#[test]
fn standard_frames_arrive_exactly() {
    let Some(_buses) = hil::exclusive("standard_frames_arrive_exactly", &["vcan0"]) else {
        return;
    };
    let tx = hil::open("vcan0");
    let rx = hil::open("vcan0");
    assert_round_trip(
        &tx,
        &rx,
        &[
            frame(std_id(0x123), &[0xde, 0xad, 0xbe, 0xef]),
            frame(std_id(0x000), &[]),
            frame(std_id(0x7ff), &[0, 1, 2, 3, 4, 5, 6, 7]),
            frame(std_id(0x555), &[0xff; 8]),
            frame(std_id(0x001), &[0x80]),
        ],
    );
}

#[test]
fn extended_frames_arrive_exactly() {
    let Some(_buses) = hil::exclusive("extended_frames_arrive_exactly", &["vcan0"]) else {
        return;
    };
    let tx = hil::open("vcan0");
    let rx = hil::open("vcan0");
    assert_round_trip(
        &tx,
        &rx,
        &[
            frame(ext_id(0x1abc_de0f), &[1, 2, 3, 4, 5, 6, 7, 8]),
            frame(ext_id(0x1fff_ffff), &[]),
            frame(ext_id(0x0000_0000), &[0x42]),
            // Same numeric value as a standard id: the format bit must survive the trip.
            frame(ext_id(0x0000_0123), &[0xde, 0xad, 0xbe, 0xef]),
            frame(std_id(0x123), &[0xde, 0xad, 0xbe, 0xef]),
        ],
    );
}

#[test]
fn every_socket_on_the_bus_receives_a_frame_but_not_its_sender() {
    let Some(_buses) = hil::exclusive(
        "every_socket_on_the_bus_receives_a_frame_but_not_its_sender",
        &["vcan0"],
    ) else {
        return;
    };
    let tx = hil::open("vcan0");
    let rx_a = hil::open("vcan0");
    let rx_b = hil::open("vcan0");
    let first = frame(std_id(0x2a0), &[1]);
    let second = frame(std_id(0x2a1), &[2]);
    hil::send(&tx, &first, deadline()).expect("send first");
    for rx in [&rx_a, &rx_b] {
        assert_eq!(hil::recv(rx, deadline()).expect("first frame"), first);
    }
    // The sender must not read its own frame back (CAN_RAW_RECV_OWN_MSGS is off by default):
    // after another socket's frame, that frame is the first thing the sender sees.
    hil::send(&rx_a, &second, deadline()).expect("send second");
    assert_eq!(
        hil::recv(&tx, deadline()).expect("second frame at the first sender"),
        second
    );
    assert_eq!(
        hil::recv(&rx_b, deadline()).expect("second frame at rx_b"),
        second
    );
}

#[test]
fn vcan0_and_vcan1_are_separate_buses() {
    let Some(_buses) = hil::exclusive("vcan0_and_vcan1_are_separate_buses", &["vcan0", "vcan1"])
    else {
        return;
    };
    let tx0 = hil::open("vcan0");
    let rx0 = hil::open("vcan0");
    let tx1 = hil::open("vcan1");
    let rx1 = hil::open("vcan1");
    let on0 = frame(std_id(0x100), &[0, 0]);
    let on1 = frame(std_id(0x101), &[1, 1]);

    // A frame on vcan0 reaches vcan0's receiver ...
    hil::send(&tx0, &on0, deadline()).expect("send on vcan0");
    assert_eq!(hil::recv(&rx0, deadline()).expect("frame on vcan0"), on0);
    // ... and not vcan1's: had it leaked, it would be queued there before this next frame.
    // (Ordering proves absence without waiting for a timeout.)
    hil::send(&tx1, &on1, deadline()).expect("send on vcan1");
    assert_eq!(
        hil::recv(&rx1, deadline()).expect("frame on vcan1"),
        on1,
        "vcan1 saw a vcan0 frame"
    );
    // And the other way round.
    let on0_again = frame(ext_id(0x100), &[0xaa]);
    hil::send(&tx0, &on0_again, deadline()).expect("send on vcan0 again");
    assert_eq!(
        hil::recv(&rx0, deadline()).expect("next frame on vcan0"),
        on0_again,
        "vcan0 saw a vcan1 frame"
    );
}

#[test]
fn burst_of_1000_frames_arrives_complete_and_in_order() {
    const N: u32 = 1000;
    const ID: u16 = 0x321;
    let Some(_buses) = hil::exclusive(
        "burst_of_1000_frames_arrives_complete_and_in_order",
        &["vcan0"],
    ) else {
        return;
    };
    let tx = hil::open("vcan0");
    let rx = hil::open("vcan0");
    // Room for the whole burst even if the receiving thread is not scheduled during it
    // (a classic CAN skb takes well under 1 KiB; where the kernel caps the buffer below that,
    // the concurrent reader below still keeps up in practice).
    let rcvbuf = hil::grow_receive_buffer(&rx, 4 << 20);
    let end = deadline();

    let reader = std::thread::spawn(move || -> (Vec<CanFrame>, Option<io::Error>) {
        let mut got = Vec::with_capacity(N as usize);
        while got.len() < N as usize {
            match hil::recv(&rx, end) {
                Ok(f) => got.push(f),
                Err(e) => return (got, Some(e)),
            }
        }
        (got, None)
    });

    for seq in 0..N {
        let s = seq.to_le_bytes();
        let f = frame(
            std_id(ID),
            &[s[0], s[1], s[2], s[3], 0x5a, 0xa5, (seq % 251) as u8, 0xff],
        );
        hil::send(&tx, &f, end).unwrap_or_else(|e| panic!("send frame {seq} of the burst: {e}"));
    }
    let (got, err) = reader.join().expect("reader thread");

    for (i, f) in got.iter().enumerate() {
        let d = f.data();
        assert_eq!(f.id(), std_id(ID), "frame {i}: {f:?}");
        assert_eq!(d.len(), 8, "frame {i}: {f:?}");
        let seq = u32::from_le_bytes([d[0], d[1], d[2], d[3]]);
        assert_eq!(
            seq, i as u32,
            "frame {i} of the burst carries sequence number {seq}: lost or reordered frames"
        );
        assert_eq!(
            &d[4..],
            &[0x5a, 0xa5, (seq % 251) as u8, 0xff],
            "payload of frame {i}"
        );
    }
    assert!(
        err.is_none() && got.len() == N as usize,
        "received {} of {N} frames (receive buffer {rcvbuf} bytes): {err:?}",
        got.len()
    );
}

#[test]
fn guest_matches_the_host_process_environment() {
    // Checks the runner's plumbing; meaningful only inside its guest.
    if !hil::in_guest() {
        println!("SKIPPED: guest_matches_the_host_process_environment: not inside the QEMU guest");
        return;
    }
    // The runner starts the binary in the directory it was started in on the host
    // (cargo: the package's directory) and says which that was.
    let cwd = std::env::current_dir().expect("cwd");
    let host_cwd =
        std::env::var_os("MARKCELL_HIL_HOST_CWD").expect("MARKCELL_HIL_HOST_CWD set by the runner");
    assert_eq!(cwd, std::path::Path::new(&host_cwd), "cwd in the guest");
    // Fresh, writable /dev/shm (iceoryx2 needs it) and /tmp.
    for dir in ["/dev/shm", "/tmp"] {
        let p =
            std::path::Path::new(dir).join(format!("markcell-hil-probe-{}", std::process::id()));
        std::fs::write(&p, b"x").unwrap_or_else(|e| panic!("{dir} not writable in the guest: {e}"));
        std::fs::remove_file(&p).expect("remove probe");
    }
    // The host's / is visible, read-only beneath a throw-away overlay: writes work and vanish.
    let exe = std::env::current_exe().expect("current_exe");
    assert!(exe.is_file(), "test binary visible at its own path {exe:?}");
}

#[test]
fn socketcan_bus_passes_the_can_conformance_suite() {
    let Some(_buses) = hil::exclusive("socketcan_bus_passes_the_can_conformance_suite", &["vcan0"])
    else {
        return;
    };
    let mut fixture = drivers::can::conformance::SocketCanFixture::new("vcan0");
    if let Err(failure) = drivers::can::conformance::run_all(&mut fixture) {
        panic!("{failure}");
    }
}

// ---- the cell's CAN protocols over SocketCAN ------------------------------------------------

/// The next frame on `bus` (the project's own SocketCAN transport, non-blocking), polled until
/// `deadline`.
fn recv_on(bus: &mut SocketCanBus, deadline: Instant) -> drivers::can::CanFrame {
    loop {
        match bus.receive() {
            Ok(Some(f)) => return f,
            Ok(None) => {}
            Err(e) => panic!("receive on {}: {e}", bus.interface()),
        }
        assert!(
            Instant::now() < deadline,
            "no frame on {} before the deadline",
            bus.interface()
        );
        std::thread::sleep(std::time::Duration::from_micros(200));
    }
}

fn open_bus(iface: &str) -> SocketCanBus {
    SocketCanBus::open(iface).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn proximity_node_emulator_frames_decode_over_vcan0() {
    let Some(_buses) = hil::exclusive(
        "proximity_node_emulator_frames_decode_over_vcan0",
        &["vcan0"],
    ) else {
        return;
    };
    const MS: u64 = 1_000_000;
    let layout = ProximityCanLayout {
        base_id: 0x180,
        count: 2,
    };
    let mut host = open_bus("vcan0");
    let mut nodes: Vec<ProximityCanNode<SocketCanBus>> = (0..2)
        .map(|sensor| {
            ProximityCanNode::new(
                open_bus("vcan0"),
                ProximityCanConfig {
                    layout,
                    sensor,
                    period_ns: MS,
                },
            )
            .expect("node configuration")
        })
        .collect();
    // Steps both nodes at (synthetic) time `t` and returns what the host decodes, in order.
    let mut t = 0;
    let mut step = |nodes: &mut Vec<ProximityCanNode<SocketCanBus>>, host: &mut SocketCanBus| {
        t += MS;
        let mut sent = 0;
        for n in nodes.iter_mut() {
            if n.step(t).expect("node step") {
                sent += 1;
            }
        }
        (0..sent)
            .map(|_| layout.decode(&recv_on(host, deadline())))
            .collect::<Vec<_>>()
    };
    let reading = |r: &Result<Option<ProximityReading>, _>| -> ProximityReading {
        match r {
            Ok(Some(r)) => *r,
            other => panic!("expected a reading, decoded {other:?}"),
        }
    };

    // Distances and "no target".
    nodes[0].set_distance(0.0421);
    let got = step(&mut nodes, &mut host);
    assert_eq!(got.len(), 2);
    let (a, b) = (reading(&got[0]), reading(&got[1]));
    assert_eq!((a.sensor, a.status, a.seq), (0, SensorStatus::Ok, 0));
    assert!((a.distance_m - 0.0421).abs() < 1e-4, "{a:?}");
    assert_eq!((b.sensor, b.status, b.seq), (1, SensorStatus::NoTarget, 0));
    assert_eq!(b.distance_m, f32::INFINITY);

    // A forced fault status, and a distance change on the other node.
    nodes[0].force_status(Some(SensorStatus::Fault));
    nodes[1].set_distance(0.0123);
    let got = step(&mut nodes, &mut host);
    let (a, b) = (reading(&got[0]), reading(&got[1]));
    assert_eq!((a.sensor, a.status, a.seq), (0, SensorStatus::Fault, 1));
    assert!(!a.status.is_trustworthy());
    assert_eq!((b.sensor, b.status, b.seq), (1, SensorStatus::Ok, 1));
    assert!((b.distance_m - 0.0123).abs() < 1e-4, "{b:?}");

    // A corrupt frame is refused with the reason, its neighbour is fine.
    nodes[0].force_status(None);
    nodes[0].corrupt_next(1);
    let got = step(&mut nodes, &mut host);
    assert_eq!(
        got[0],
        Err(drivers::protocol::proximity_can::ProximityCanError::Checksum { sensor: 0 })
    );
    assert_eq!(reading(&got[1]).seq, 2);

    // A silent node sends nothing: the next frame the host sees is the other node's.
    nodes[0].set_silent(true);
    let got = step(&mut nodes, &mut host);
    assert_eq!(got.len(), 1);
    assert_eq!(reading(&got[0]).sensor, 1);
    nodes[0].set_silent(false);
    let got = step(&mut nodes, &mut host);
    let a = reading(&got[0]);
    assert_eq!(
        (a.sensor, a.seq),
        (0, 3),
        "counter counts frames sent: {a:?}"
    );

    // The sample counter wraps at 255.
    nodes[0].set_silent(true);
    for i in 5..300u32 {
        let got = step(&mut nodes, &mut host);
        assert_eq!(reading(&got[0]).seq, (i % 256) as u8, "frame {i}");
    }
    assert_eq!(nodes[1].frames_sent(), 300);
    assert_eq!(host.malformed_frames(), 0);
}

#[test]
fn arm_commands_over_vcan1_drive_the_arm_emulator() {
    let Some(_buses) = hil::exclusive("arm_commands_over_vcan1_drive_the_arm_emulator", &["vcan1"])
    else {
        return;
    };
    const MS: u64 = 1_000_000;
    let layout = ArmCanLayout::default();
    let mut host = open_bus("vcan1");
    let mut arm = ArmEmulator::new(open_bus("vcan1"), markcell_tests::test_arm_config())
        .expect("arm configuration");
    let mut decoder = ArmReportDecoder::new(layout);
    let mut t = 0;
    // Steps the arm once and decodes everything it reported.
    let mut step = |arm: &mut ArmEmulator<SocketCanBus>, host: &mut SocketCanBus| {
        t += MS;
        arm.step(t).expect("arm step");
        let mut reports = Vec::new();
        while let Some(f) = host.receive().expect("host receive") {
            match decoder.decode(&f) {
                Ok(Some(r)) => reports.push(r),
                Ok(None) => {}
                Err(e) => panic!("arm sent a bad frame {f:?}: {e}"),
            }
        }
        reports
    };
    let send = |host: &mut SocketCanBus, f: &drivers::can::CanFrame| {
        host.transmit(f).expect("host transmit");
    };
    // A frame written on vcan1 normally reaches the arm's socket before the next step reads
    // it, but the kernel may deliver it a little later (softirq): every check below steps
    // until it holds, bounded by a deadline.
    let status_in = |reports: &[ArmReport]| {
        reports.iter().rev().find_map(|r| match r {
            ArmReport::Status {
                state, quick_stops, ..
            } => Some((*state, *quick_stops)),
            _ => None,
        })
    };

    // Power-on report: idle at the initial pose.
    let first = step(&mut arm, &mut host);
    assert_eq!(status_in(&first), Some((ArmState::Idle, 0)), "{first:?}");
    let initial = arm.config().initial_pose;
    let fb = first
        .iter()
        .find_map(|r| match r {
            ArmReport::Feedback { pose } => Some(*pose),
            _ => None,
        })
        .expect("feedback at power-on");
    for i in 0..3 {
        assert!((fb.translation_m[i] - initial.translation_m[i]).abs() < 1e-4);
    }

    // Enable streaming.
    send(
        &mut host,
        &layout
            .control(ControlCommand::EnableStreaming, 1)
            .expect("control"),
    );
    let end = deadline();
    loop {
        let r = step(&mut arm, &mut host);
        if status_in(&r).map(|s| s.0) == Some(ArmState::Streaming) {
            break;
        }
        assert!(
            Instant::now() < end,
            "arm did not report streaming: {:?}",
            arm.state()
        );
    }
    assert_eq!(arm.state(), ArmState::Streaming);

    // A corrupt command is counted and ignored.
    let mut bad = layout
        .control(ControlCommand::Halt, 2)
        .expect("control")
        .data()
        .to_vec();
    bad[7] ^= 0x5A;
    send(
        &mut host,
        &drivers::can::CanFrame::new(drivers::can::CanId::Standard(layout.base_id + 1), &bad)
            .expect("frame"),
    );
    let end = deadline();
    while arm.counters().bad_frames == 0 {
        step(&mut arm, &mut host);
        assert!(Instant::now() < end, "corrupt frame not seen by the arm");
    }
    assert_eq!(arm.counters().bad_frames, 1);
    assert_eq!(arm.state(), ArmState::Streaming);

    // Stream setpoints 5 mm along x; the arm follows and reports where it is.
    let mut target = initial;
    target.translation_m[0] += 0.005;
    let mut last_fb = None;
    for k in 0..200u32 {
        let f = (f64::from(k) / 100.0).min(1.0);
        let mut p = initial;
        p.translation_m[0] += 0.005 * f;
        for fr in layout.setpoint(&p, (k % 64) as u8).expect("setpoint") {
            send(&mut host, &fr);
        }
        for r in step(&mut arm, &mut host) {
            if let ArmReport::Feedback { pose } = r {
                last_fb = Some(pose);
            }
        }
    }
    let end = deadline();
    while arm.counters().setpoints_applied < 200 {
        step(&mut arm, &mut host);
        assert!(Instant::now() < end, "{:?}", arm.counters());
    }
    assert_eq!(arm.counters().setpoints_applied, 200);
    for _ in 0..100 {
        step(&mut arm, &mut host); // settle on the last setpoint
    }
    let tcp = arm.tcp_pose();
    assert!(
        (tcp.translation_m[0] - target.translation_m[0]).abs() < 5e-4,
        "arm at {tcp:?}, target {target:?}"
    );
    let fb = last_fb.expect("feedback while streaming");
    assert!(
        (fb.translation_m[0] - initial.translation_m[0]) > 0.004,
        "feedback shows the motion: {fb:?}"
    );

    // QUICK_STOP: stopped, and the arm says so.
    send(
        &mut host,
        &layout
            .quick_stop(StopReason::ProximityTrip as u8, 7)
            .expect("quick-stop"),
    );
    let mut seen = None;
    let end = deadline();
    while seen != Some((ArmState::Stopped, 1)) {
        let r = step(&mut arm, &mut host);
        if let Some(s) = status_in(&r) {
            seen = Some(s);
        }
        assert!(
            Instant::now() < end,
            "arm did not report Stopped after 1 quick-stop: last status {seen:?}, state {:?}",
            arm.state()
        );
    }
    let qs = arm.first_quick_stop().expect("quick-stop recorded");
    assert_eq!(
        (qs.reason, qs.seq, qs.state_before),
        (StopReason::ProximityTrip as u8, 7, ArmState::Streaming)
    );

    // A setpoint after the stop moves nothing.
    let still = arm.tcp_pose();
    for fr in layout.setpoint(&initial, 1).expect("setpoint") {
        send(&mut host, &fr);
    }
    let end = deadline();
    while arm.counters().setpoints_ignored == 0 {
        step(&mut arm, &mut host);
        assert!(Instant::now() < end, "{:?}", arm.counters());
    }
    assert_eq!(arm.counters().setpoints_ignored, 1);
    assert_eq!(arm.counters().setpoints_applied, 200);
    assert_eq!(arm.tcp_pose(), still);
}

// ---- the abort scenario with cell-controller on vcan0/vcan1 ----------------------------------

/// A rig with one sensor node on vcan0 (reading far), the arm emulator on vcan1, and
/// `cell-controller` started on both.
fn rig_on_vcan(tag: &str) -> Rig<ProximityCanNode<SocketCanBus>, SocketCanBus> {
    let instance = instance_name("hil", tag);
    let cell = open_cell(&instance, "hil-rig");
    let nodes = can_sensor_nodes(1, || open_bus("vcan0"));
    let mut rig = Rig::new(cell, nodes, open_bus("vcan1"), true);
    rig.sensors[0].set_distance(FAR_M);
    let mut opts = ControllerOptions::virtual_buses(&instance, 1);
    opts.sensor_bus = "vcan0".to_owned();
    opts.arm_bus = "vcan1".to_owned();
    rig.controller = Some(ControllerProcess::spawn(&opts));
    rig
}

#[test]
fn abort_scenario_on_vcan_quick_stops_the_arm() {
    let Some(_buses) = hil::exclusive(
        "abort_scenario_on_vcan_quick_stops_the_arm",
        &["vcan0", "vcan1"],
    ) else {
        return;
    };
    let _wd = Watchdog::arm("abort_scenario_on_vcan_quick_stops_the_arm", TEST_LIMIT);
    let mut rig = rig_on_vcan("abort");
    let ready = rig.wait_ready(1);
    assert_eq!(ready.stats.malformed_frames, 0);

    // Frames a sensor could never send, on the real socket layer: counted, not used.
    let mut injector = open_bus("vcan0");
    let id = markcell_tests::sensor_id(0).to_socketcan();
    injector
        .transmit_raw(id | 0x4000_0000, 8, [0; 8])
        .expect("remote frame");
    injector
        .transmit(
            &drivers::can::CanFrame::new(markcell_tests::sensor_id(0), &[1, 2, 3]).expect("frame"),
        )
        .expect("short frame");
    let sent = shm_schema::time::monotonic_ns();
    let after = rig.wait_state_after(sent);
    assert!(
        after.stats.malformed_frames >= 2,
        "malformed frames on vcan0 not counted\n{}",
        rig.describe()
    );

    // Approach, then a trip from the sensor node on vcan0.
    let id = rig.start_approach(0.1, 1);
    // QUICK_STOP arrives on vcan1, and the arm stops without another setpoint.
    let (abort, tripped, at) = rig.trip_and_expect_abort(0, NEAR_M, id);
    rig.wait_until("the arm to stop", |r| r.arm.state() == ArmState::Stopped);
    rig.wait_iterations(20);
    let log = rig.arm_log_since(tripped);
    assert_eq!(
        markcell_tests::setpoints_in(&log[at..]),
        0,
        "setpoints after the quick-stop"
    );
    let s = rig.latest.expect("state");
    assert_eq!(s.mode, ControllerMode::Aborted as u32, "{}", rig.describe());
    println!(
        "abort on vcan: stop sent {:.1} µs after detection (emulated guest: not a latency figure)",
        (abort.stop_sent_ns - abort.detected_ns) as f64 / 1e3
    );
}

/// The sensors' interface reports bus-off (an error frame, as a CAN controller that lost
/// the bus sends it) during an approach: the controller aborts it in that iteration
/// (`AbortCause::BusFault`), the arm gets a quick-stop, and the controller stays in `Fault`
/// naming the sensors' bus until a Reset.
#[test]
fn a_bus_off_report_on_the_sensor_bus_stops_the_approach_and_faults_until_a_reset() {
    const TEST: &str =
        "a_bus_off_report_on_the_sensor_bus_stops_the_approach_and_faults_until_a_reset";
    let Some(_buses) = hil::exclusive(TEST, &["vcan0", "vcan1"]) else {
        return;
    };
    let _wd = Watchdog::arm(TEST, TEST_LIMIT);
    let mut rig = rig_on_vcan("busoff");
    rig.wait_ready(1);
    let id = rig.start_approach(0.1, 1);
    let reported = shm_schema::time::monotonic_ns();
    // CAN_ERR_FLAG | CAN_ERR_BUSOFF, as the kernel's driver reports it.
    open_bus("vcan0")
        .transmit_raw(0x2000_0040, 8, [0; 8])
        .expect("error frame");
    let abort = rig.wait_abort("the bus-off report to abort the approach", |a| {
        a.request_id == id
    });
    assert_eq!(
        AbortCause::from_raw(abort.cause),
        Some(AbortCause::BusFault),
        "{abort:?}"
    );
    rig.wait_until("the quick-stop at the arm", |r| {
        markcell_tests::first_quick_stop(r.arm_log_since(reported)).is_some()
    });
    let s = rig.wait_state("the controller in Fault", |s| {
        s.mode == ControllerMode::Fault as u32
    });
    assert_eq!(
        s.arm_fault_cause,
        shm_schema::ArmFaultCause::SensorBus as u32,
        "{}",
        rig.describe()
    );
}

// ---- fail-stop: a controller that crashes quick-stops the arm -----------------------------

/// How the controller is made to crash.
#[derive(Debug, Clone, Copy)]
enum Crash {
    /// A fatal signal from outside; the process must die of it.
    Signal(libc::c_int),
    /// A panic (the test-only hook of debug builds), which then aborts as release builds do.
    Panic,
}

/// cell-controller with its arm on vcan1 crashes `how`; the arm's side of the bus sees a
/// QUICK_STOP with reason ControllerFailure before the process is gone, and the process
/// dies of the crash (no clean exit that could hide it).
fn crash_quick_stops_the_arm(how: Crash) {
    let layout = ArmCanLayout::default();
    let mut arm_side = open_bus("vcan1");
    let tag = match how {
        Crash::Signal(sig) => format!("crash-sig{sig}"),
        Crash::Panic => "crash-panic".to_owned(),
    };
    let mut cmd = controller_on_vcan(&tag);
    cmd.stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null());
    if let Crash::Panic = how {
        // No backtrace: symbolising a debug binary's takes more memory than the guest has
        // (the kernel killed it), and the quick-stop is sent before the report anyway.
        cmd.env("MARKCELL_TEST_PANIC_AFTER_MS", "300")
            .env("RUST_BACKTRACE", "0");
    }
    let mut child = cmd.spawn().expect("cell-controller starts");
    // Up: its first frame for the arm (the halt it sends at start, after the fail-stop is
    // armed).
    let deadline = Instant::now() + std::time::Duration::from_secs(20);
    while layout
        .offset_of(&recv_on(&mut arm_side, deadline))
        .is_none()
    {}
    if let Crash::Signal(sig) = how {
        // SAFETY: kill(2) on our own child.
        unsafe {
            libc::kill(child.id() as libc::pid_t, sig);
        }
    }
    let mut decoder = ArmCommandDecoder::new(layout);
    let deadline = Instant::now() + std::time::Duration::from_secs(10);
    loop {
        let frame = recv_on(&mut arm_side, deadline);
        if let Ok(Some(ArmCommand::QuickStop { reason, .. })) = decoder.decode(&frame) {
            assert_eq!(reason, StopReason::ControllerFailure as u8, "{how:?}");
            break;
        }
    }
    let status = child.wait().expect("wait");
    use std::os::unix::process::ExitStatusExt as _;
    let expected = match how {
        Crash::Signal(sig) => sig,
        Crash::Panic => libc::SIGABRT,
    };
    assert_eq!(status.signal(), Some(expected), "{how:?}: {status}");
}

#[test]
fn a_controller_that_crashes_quick_stops_the_arm_first() {
    let Some(_buses) = hil::exclusive(
        "a_controller_that_crashes_quick_stops_the_arm_first",
        &["vcan0", "vcan1"],
    ) else {
        return;
    };
    let _wd = Watchdog::arm(
        "a_controller_that_crashes_quick_stops_the_arm_first",
        TEST_LIMIT,
    );
    for how in [
        Crash::Signal(libc::SIGQUIT),
        Crash::Signal(libc::SIGABRT),
        Crash::Signal(libc::SIGSEGV),
        Crash::Panic,
    ] {
        crash_quick_stops_the_arm(how);
    }
}

/// `cell-controller` on vcan0 (sensors) and vcan1 (the arm) for instance `tag`.
fn controller_on_vcan(tag: &str) -> std::process::Command {
    let mut cmd = std::process::Command::new(markcell_tests::cell_controller_path());
    cmd.args(["--instance", &instance_name("hil", tag)])
        .args([
            "--sensor-bus",
            "vcan0",
            "--arm-bus",
            "vcan1",
            "--sensors",
            "1",
        ])
        .args(["--wait", "sleep", "--realtime-priority", "0"])
        .stdin(std::process::Stdio::null());
    markcell_tests::die_with_parent(&mut cmd);
    cmd
}

/// Two controllers on one SocketCAN interface would both command the arm: the second, of
/// another cell instance (which the instance's own single-controller rule cannot see), is
/// refused at start-up, told which process holds the interface.
#[test]
fn a_second_controller_on_the_same_can_interface_is_refused_naming_the_first() {
    let name = "a_second_controller_on_the_same_can_interface_is_refused_naming_the_first";
    let Some(_buses) = hil::exclusive(name, &["vcan0", "vcan1"]) else {
        return;
    };
    let _wd = Watchdog::arm(name, TEST_LIMIT);
    let layout = ArmCanLayout::default();
    let mut arm_side = open_bus("vcan1");
    let mut first = controller_on_vcan("lock-first")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("the first cell-controller starts");
    // Up: its first frame for the arm (sent once it holds its buses).
    let deadline = Instant::now() + std::time::Duration::from_secs(20);
    while layout
        .offset_of(&recv_on(&mut arm_side, deadline))
        .is_none()
    {}
    let second = controller_on_vcan("lock-second")
        .output()
        .expect("the second cell-controller runs");
    let _ = first.kill();
    let _ = first.wait();
    let stderr = String::from_utf8_lossy(&second.stderr);
    assert!(!second.status.success(), "{stderr}");
    assert!(
        stderr.contains(&format!(
            "CAN interface vcan0 is in use by process {} (cell-controller)",
            first.id()
        )),
        "{stderr}"
    );
}

/// The kernel's rule that the virtual bus must copy: a `can_id` with CAN_ERR_FLAG (bit 29) is
/// an error frame whether or not the extended flag (bit 31) is set, and a socket whose error
/// mask does not have its classes (the project's asks for bus-off and controller problems
/// only) never receives it. Counterpart of the virtual-bus test
/// `virtual_bus_drops_an_error_frame_with_the_extended_flag` in faults.rs.
#[test]
fn an_error_frame_with_the_extended_flag_never_reaches_a_socket() {
    let Some(_buses) = hil::exclusive(
        "an_error_frame_with_the_extended_flag_never_reaches_a_socket",
        &["vcan0"],
    ) else {
        return;
    };
    let mut tx = open_bus("vcan0");
    let mut rx = open_bus("vcan0");
    let marker =
        drivers::can::CanFrame::new(drivers::can::CanId::Standard(0x321), &[1]).expect("frame");
    let sent = tx.transmit_raw(0xA000_0123, 1, [0xEE; 8]);
    println!("error frame with EFF set: transmit {sent:?}");
    tx.transmit(&marker).expect("marker");
    // Ordering proves absence: had the error frame been delivered, it would come first.
    let got = recv_on(&mut rx, deadline());
    assert_eq!(got, marker, "the socket received {got:?} before the marker");
    assert_eq!(rx.malformed_frames(), 0);
}

// ---- the camera on vivid, the kernel's V4L2 test driver ------------------------------------

/// The V4L2 capture device of the guest's vivid driver, and exclusive use of it.
mod vivid {
    use std::path::PathBuf;
    use std::sync::{Mutex, MutexGuard};

    use camera::v4l2::device::Device;

    static DEVICE: Mutex<()> = Mutex::new(());

    /// The camera file written for vivid's 640x480.
    pub fn camera_file() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("hil/vivid_camera.toml")
    }

    /// The first `/dev/video*` whose driver is vivid, held for the test (one process streams
    /// a device at a time). `None`: skip (printed); a failure when the runner loaded vivid
    /// (`MARKCELL_HIL_VIVID=1`) and it is not there.
    pub fn device(test: &str) -> Option<(PathBuf, MutexGuard<'static, ()>)> {
        let guard = DEVICE.lock().unwrap_or_else(|p| p.into_inner());
        let mut seen = Vec::new();
        for i in 0..16 {
            let path = PathBuf::from(format!("/dev/video{i}"));
            match Device::open(&path).and_then(|d| d.capabilities()) {
                Ok(c) if c.driver == "vivid" && c.can_capture() => return Some((path, guard)),
                Ok(c) => seen.push(format!("{}: {} ({})", path.display(), c.card, c.driver)),
                Err(_) => {}
            }
        }
        let msg = format!(
            "{test}: no vivid capture device (found: {}); load it with `modprobe vivid n_devs=1 \
             node_types=0x1` or run tests/hil/run.sh",
            if seen.is_empty() {
                "none".to_owned()
            } else {
                seen.join(", ")
            }
        );
        assert!(
            std::env::var("MARKCELL_HIL_VIVID").as_deref() != Ok("1"),
            "the runner loaded vivid, but {msg}"
        );
        println!("SKIPPED: {msg}");
        None
    }
}

/// The camera service on a V4L2 source, on its own thread; the test plays the controller
/// (the arm standing still) and the supervisor.
struct CameraRig {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    service: Option<std::thread::JoinHandle<camera::CameraStats>>,
    controller: Option<std::thread::JoinHandle<()>>,
}

impl CameraRig {
    fn start(
        instance: &str,
        source: camera::V4l2Source,
        robot_from_flange: nalgebra::Isometry3<f64>,
        flange_from_camera: nalgebra::Isometry3<f64>,
    ) -> Self {
        use std::sync::atomic::Ordering;
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let mut config = camera::ServiceConfig::new(instance);
        config.flange_from_camera = Some(flange_from_camera);
        // The arm stands still, and the emulated guest may starve the controller thread for
        // a while: a generous bound costs nothing here.
        config.max_pose_age = std::time::Duration::from_secs(2);
        config.capture_timeout = std::time::Duration::from_secs(30);
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let flag = stop.clone();
        let service = std::thread::spawn(move || {
            let mut service = camera::CameraService::open(source, config).expect("camera ports");
            ready_tx.send(()).expect("ready");
            while !flag.load(Ordering::Relaxed) {
                service
                    .step()
                    .unwrap_or_else(|e| panic!("camera service: {e}"));
            }
            service.stats()
        });
        ready_rx
            .recv_timeout(hil::DEADLINE)
            .expect("the camera service opened its ports");
        let flag = stop.clone();
        let inst = instance.to_owned();
        let controller = std::thread::spawn(move || {
            let bus = shm_schema::CellBus::open(&inst, "hil-controller").expect("controller bus");
            let states = bus
                .publisher::<shm_schema::ControllerState>(&shm_schema::catalogue::CONTROLLER_STATE)
                .expect("state publisher");
            let mut seq = 0;
            while !flag.load(Ordering::Relaxed) {
                seq += 1;
                let now = shm_schema::time::monotonic_ns();
                let _ = states.send_copy(shm_schema::ControllerState {
                    stamp: shm_schema::Stamp { tov_ns: now, seq },
                    arm_report_ns: now,
                    measured_tcp: perception::reliability::fuser::to_shm_pose(&robot_from_flange),
                    ..Default::default()
                });
                std::thread::sleep(std::time::Duration::from_millis(2));
            }
        });
        Self {
            stop,
            service: Some(service),
            controller: Some(controller),
        }
    }

    fn stop(mut self) -> camera::CameraStats {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(c) = self.controller.take() {
            c.join().expect("controller thread");
        }
        self.service
            .take()
            .expect("running")
            .join()
            .expect("camera service thread")
    }
}

impl Drop for CameraRig {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}

/// vivid's frames through the project's V4L2 source (real ioctls, mmap streaming, buffer
/// stamps) arrive on `camera/frames` as the virtual cell's do: headers with the capture, the
/// exposure after the request, the arm's pose × the hand-eye transform; pixels that are a
/// picture (vivid's colour bars), in RGB from YUYV and in grey from GREY; and perception
/// accepts every frame (its validation against the calibration, then its reader).
#[test]
fn vivid_frames_reach_perception_on_camera_frames_through_the_v4l2_source() {
    use camera::v4l2::{FormatChoice, Layout, V4l2Options};
    use perception::reliability::fuser::from_shm_pose;
    use shm_schema::PixelFormat;

    let test = "vivid_frames_reach_perception_on_camera_frames_through_the_v4l2_source";
    let Some((device, _held)) = vivid::device(test) else {
        return;
    };
    let _watchdog = Watchdog::arm(test, TEST_LIMIT);
    let cam = perception::Camera::load(&vivid::camera_file()).expect("vivid camera file");
    let robot_from_flange = nalgebra::Isometry3::new(
        nalgebra::Vector3::new(0.35, 0.0, 0.45),
        nalgebra::Vector3::new(std::f64::consts::PI, 0.0, 0.0),
    );
    let flange_from_camera = nalgebra::Isometry3::translation(0.06, 0.0, -0.12);
    for (round, (layout, format)) in [
        (Layout::Yuyv, PixelFormat::Rgb8),
        (Layout::Grey, PixelFormat::Gray8),
    ]
    .into_iter()
    .enumerate()
    {
        let started = Instant::now();
        let inst = instance_name("hilcam", &format!("{round}"));
        let options = V4l2Options {
            format: FormatChoice::Only(layout),
            ..V4l2Options::default()
        };
        let source = camera::V4l2Source::open(&device, &cam, options)
            .unwrap_or_else(|e| panic!("{layout:?}: {e}"));
        println!("{layout:?}: {}", camera::FrameSource::describe(&source));
        let rig = CameraRig::start(&inst, source, robot_from_flange, flange_from_camera);
        // Perception on the same bus, as cell-perception runs it.
        let reliability = perception::reliability::ReliabilityConfig::default();
        let mut perception =
            perception::service::PerceptionNode::open(perception::service::PerceptionSetup {
                instance: inst.clone(),
                camera: cam,
                reader: perception::ReaderConfig::default(),
                maps: reliability.load_maps().expect("shipped StdDev maps"),
                reliability,
            })
            .expect("perception");
        let bus = shm_schema::CellBus::open(&inst, "hil-supervisor").expect("bus");
        let frames = bus.frame_subscriber().expect("frame subscriber");
        let reports = bus
            .subscriber::<shm_schema::FrameReport>(&shm_schema::catalogue::FRAME_REPORTS)
            .expect("report subscriber");
        let requests = bus
            .publisher::<shm_schema::CaptureRequest>(&shm_schema::catalogue::CAPTURE_REQUESTS)
            .expect("request publisher");
        let asked = shm_schema::time::monotonic_ns();
        requests
            .send_copy(shm_schema::CaptureRequest {
                stamp: shm_schema::Stamp {
                    tov_ns: asked,
                    seq: 1,
                },
                capture_id: 42,
                frames: 3,
                reserved: 0,
                zoom: 1.0,
            })
            .expect("capture request");

        let end = Instant::now() + hil::DEADLINE;
        let (mut got, mut read) = (Vec::new(), Vec::new());
        while read.len() < 3 {
            assert!(
                Instant::now() < end,
                "{layout:?}: {} frames, {} reports before the deadline; perception {:?}",
                got.len(),
                read.len(),
                perception.stats()
            );
            // The test's subscriber sees each frame before perception reads it.
            while let Some(s) = frames.receive().expect("frames") {
                got.push((*s.user_header(), s.payload().to_vec()));
            }
            perception.spin_once().expect("perception");
            while let Some(r) = reports.receive().expect("reports") {
                read.push(*r);
            }
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        let now = shm_schema::time::monotonic_ns();
        println!(
            "{layout:?}: 3 frames captured and read in {:?}",
            started.elapsed()
        );
        let stats = rig.stop();
        assert_eq!(stats.frames_sent, 3, "{layout:?}: {stats:?}");
        // Perception read all three (its reports, above); this test's own subscriber keeps
        // only the last few of a burst, so it checks the frames it saw, in order.
        assert!(!got.is_empty(), "{layout:?}: frames {stats:?}");
        let want_pose = robot_from_flange * flange_from_camera;
        let mut last_index = None;
        for (h, pixels) in &got {
            assert_eq!((h.capture_id, h.frames_in_capture), (42, 3));
            assert!(
                h.frame_index < 3 && last_index < Some(h.frame_index),
                "{h:?}"
            );
            last_index = Some(h.frame_index);
            assert_eq!((h.width_px, h.height_px, h.zoom), (640, 480, 1.0));
            assert_eq!(PixelFormat::from_raw(h.pixel_format), Some(format));
            assert_eq!(h.stride_bytes, 640 * format.bytes_per_pixel());
            assert_eq!(pixels.len(), 640 * 480 * format.bytes_per_pixel() as usize);
            assert!(
                h.stamp.tov_ns > asked && h.stamp.tov_ns < now,
                "{layout:?}: exposure {} outside request {asked}..{now}",
                h.stamp.tov_ns
            );
            let pose = from_shm_pose(&h.robot_from_camera).expect("a valid camera pose");
            assert!(
                (pose.translation.vector - want_pose.translation.vector).norm() < 1e-9
                    && pose.rotation.angle_to(&want_pose.rotation) < 1e-9,
                "{layout:?}: robot_from_camera {pose} != {want_pose}"
            );
            let (lo, hi) = pixels
                .iter()
                .fold((u8::MAX, 0), |(lo, hi), &p| (lo.min(p), hi.max(p)));
            assert!(
                hi - lo > 100,
                "{layout:?} frame {}: pixels {lo}..{hi}: not a picture",
                h.frame_index
            );
        }
        assert!(got.windows(2).all(|w| w[1].0.stamp.seq > w[0].0.stamp.seq));
        let p = perception.stats();
        assert_eq!(
            (p.frames, p.frames_refused),
            (3, 0),
            "{layout:?}: perception {p:?}"
        );
        for (i, r) in read.iter().enumerate() {
            assert_eq!(
                (r.capture_id, r.frame_index, r.frames_in_capture),
                (42, i as u32, 3)
            );
        }
        assert_eq!(
            (
                stats.frames_sent,
                stats.refused_pose,
                stats.refused_buffer,
                stats.captures_short
            ),
            (3, 0, 0, 0),
            "{layout:?}: {stats:?}"
        );
    }
}

/// A camera file whose size vivid cannot deliver is refused at open, naming the device, the
/// sizes it offers and the size the file states.
#[test]
fn a_camera_file_of_a_size_vivid_cannot_deliver_is_refused() {
    let test = "a_camera_file_of_a_size_vivid_cannot_deliver_is_refused";
    let Some((device, _held)) = vivid::device(test) else {
        return;
    };
    let cam = perception::Camera::pinhole(1000, 700, 800.0);
    let e = camera::V4l2Source::open(&device, &cam, camera::V4l2Options::default())
        .expect_err("vivid has no 1000x700")
        .to_string();
    println!("{e}");
    assert!(
        e.contains(&device.display().to_string())
            && e.contains("1000x700")
            && e.contains("640x480"),
        "{e}"
    );
}
