//! A CAN endpoint on a Linux SocketCAN interface (`can0`, `vcan0`, ...).
//!
//! The socket is a raw `CAN_RAW` socket for classic frames, opened with the `socketcan` crate
//! and then driven with plain `read`/`write` calls on its non-blocking descriptor, so that
//! [`CanBus::transmit`] and [`CanBus::receive`] neither allocate nor block. Options are the
//! SocketCAN defaults, set explicitly: local loopback on (other sockets on this host see our
//! frames, as another node on the wire would), own frames not received
//! (`CAN_RAW_RECV_OWN_MSGS` off), no error frames, every id accepted. A remote (RTR) frame
//! from another node is dropped and counted in [`CanBus::malformed_frames`].
//!
//! A kernel without CAN (`CONFIG_CAN` unset) makes [`SocketCanBus::open`] fail with a
//! [`CanError::Open`] that says so and points at the virtual bus or the QEMU HIL runner.

use super::{BusFault, CanBus, CanError, CanFrame, CanId};
use socketcan::{CanSocket, Socket, SocketOptions};
use std::io;
use std::os::fd::AsRawFd;

/// Longest Linux interface name (`IFNAMSIZ - 1`).
pub const MAX_IFNAME_LEN: usize = 15;

/// Linux `struct can_frame` (classic CAN, `CAN_MTU` = 16 bytes).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default)]
struct RawCanFrame {
    can_id: u32,
    len: u8,
    pad: u8,
    res0: u8,
    len8_dlc: u8,
    data: [u8; 8],
}

const _: () = assert!(core::mem::size_of::<RawCanFrame>() == libc::CAN_MTU);

/// `frame` as the kernel's `struct can_frame` bytes: what one `write(2)` on a raw CAN
/// socket sends (async-signal-safe, unlike anything that allocates or locks).
pub fn frame_bytes(frame: &CanFrame) -> [u8; libc::CAN_MTU] {
    let mut out = [0u8; libc::CAN_MTU];
    out[..4].copy_from_slice(&frame.id().to_socketcan().to_ne_bytes());
    out[4] = frame.len() as u8;
    out[8..8 + frame.len()].copy_from_slice(frame.data());
    out
}

/// Whether `name` can be a Linux interface name: 1..=15 characters from `[A-Za-z0-9_.-]`.
pub fn valid_ifname(name: &str) -> bool {
    (1..=MAX_IFNAME_LEN).contains(&name.len())
        && name != "."
        && name != ".."
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_' || b == b'.')
}

/// `CAN_ERR_FLAG`: the frame is an error report of the interface, not data.
const CAN_ERR_FLAG: u32 = 0x2000_0000;
/// Error classes of `linux/can/error.h` in the id: controller problems, bus-off.
const CAN_ERR_CRTL: u32 = 0x0000_0004;
const CAN_ERR_BUSOFF: u32 = 0x0000_0040;
/// In `data[1]` of a controller-problem report: reached the error-passive level.
const CAN_ERR_CRTL_PASSIVE: u8 = 0x10 | 0x20;
/// The error classes this socket asks the kernel for (the rest are noise to the loop).
const ERROR_MASK: u32 = CAN_ERR_CRTL | CAN_ERR_BUSOFF;

/// The bus fault an error frame (`can_id` with `CAN_ERR_FLAG`, its `data`) reports, if any:
/// bus-off before error-passive.
pub fn bus_fault_of(can_id: u32, data: &[u8; 8]) -> Option<BusFault> {
    if can_id & CAN_ERR_FLAG == 0 {
        return None;
    }
    if can_id & CAN_ERR_BUSOFF != 0 {
        Some(BusFault::BusOff)
    } else if can_id & CAN_ERR_CRTL != 0 && data[1] & CAN_ERR_CRTL_PASSIVE != 0 {
        Some(BusFault::ErrorPassive)
    } else {
        None
    }
}

/// One raw CAN socket bound to one interface.
#[derive(Debug)]
pub struct SocketCanBus {
    socket: CanSocket,
    ifname: heapless::String<MAX_IFNAME_LEN>,
    malformed: u64,
    /// The worst bus fault reported since [`CanBus::take_bus_fault`] was last called.
    bus_fault: Option<BusFault>,
    /// Error frames received (the classes of [`ERROR_MASK`]).
    error_frames: u64,
}

impl SocketCanBus {
    /// Opens a non-blocking raw socket on interface `ifname` for classic frames.
    ///
    /// Fails with [`CanError::Open`] naming the interface: an invalid name, a kernel without
    /// CAN support, an interface that does not exist or is not a CAN interface, or a socket
    /// option the kernel refused.
    pub fn open(ifname: &str) -> Result<Self, CanError> {
        let open_err = |detail: String| CanError::Open {
            interface: ifname.to_owned(),
            detail,
        };
        if !valid_ifname(ifname) {
            return Err(open_err(format!(
                "invalid interface name: use 1-{MAX_IFNAME_LEN} characters from [A-Za-z0-9_.-]"
            )));
        }
        let mut name = heapless::String::new();
        name.push_str(ifname)
            .map_err(|_| open_err("interface name too long".to_owned()))?;
        let socket = CanSocket::open(ifname).map_err(|e| open_err(explain_open_error(&e)))?;
        let option = |what: &str, e: io::Error| open_err(format!("cannot set {what}: {e}"));
        socket
            .set_nonblocking(true)
            .map_err(|e| option("non-blocking mode", e))?;
        socket
            .set_loopback(true)
            .map_err(|e| option("CAN_RAW_LOOPBACK", e))?;
        socket
            .set_recv_own_msgs(false)
            .map_err(|e| option("CAN_RAW_RECV_OWN_MSGS", e))?;
        socket
            .set_error_filter(ERROR_MASK)
            .map_err(|e| option("CAN_RAW_ERR_FILTER", e))?;
        socket
            .set_filter_accept_all()
            .map_err(|e| option("CAN_RAW_FILTER", e))?;
        Ok(Self {
            socket,
            ifname: name,
            malformed: 0,
            bus_fault: None,
            error_frames: 0,
        })
    }

    /// The interface name.
    pub fn interface(&self) -> &str {
        &self.ifname
    }

    /// Error frames received so far (bus-off and controller-problem reports).
    pub fn error_frames(&self) -> u64 {
        self.error_frames
    }

    /// Writes a raw `struct can_frame` without validation, for fault injection in tests
    /// (e.g. an RTR frame). The kernel itself refuses some frames (`len > 8`): that is an
    /// error here.
    #[doc(hidden)]
    pub fn transmit_raw(&mut self, can_id: u32, len: u8, data: [u8; 8]) -> Result<(), CanError> {
        let raw = RawCanFrame {
            can_id,
            len,
            data,
            ..RawCanFrame::default()
        };
        self.write_raw(&raw)
    }

    /// The socket's file descriptor, for a last frame written from a signal handler
    /// ([`frame_bytes`] gives what to write).
    pub fn raw_fd(&self) -> std::os::fd::RawFd {
        self.socket.as_raw_fd()
    }

    fn write_raw(&mut self, raw: &RawCanFrame) -> Result<(), CanError> {
        let fd = self.socket.as_raw_fd();
        loop {
            // SAFETY: `raw` is a fully initialised repr(C) struct of CAN_MTU bytes that lives
            // for the call; write reads exactly that many bytes from it.
            let n = unsafe {
                libc::write(
                    fd,
                    (raw as *const RawCanFrame).cast(),
                    core::mem::size_of::<RawCanFrame>(),
                )
            };
            if n == core::mem::size_of::<RawCanFrame>() as isize {
                return Ok(());
            }
            let err = io::Error::last_os_error();
            if n < 0 && err.kind() == io::ErrorKind::Interrupted {
                continue;
            }
            let detail = if n >= 0 {
                format!("short write of {n} bytes")
            } else {
                match err.raw_os_error() {
                    Some(libc::ENOBUFS) | Some(libc::EAGAIN) => {
                        format!("transmit queue full, frame dropped ({err})")
                    }
                    Some(libc::ENETDOWN) => format!("interface is down ({err})"),
                    _ => err.to_string(),
                }
            };
            return Err(CanError::Transmit {
                interface: self.ifname.as_str().to_owned(),
                detail,
            });
        }
    }
}

impl CanBus for SocketCanBus {
    fn transmit(&mut self, frame: &CanFrame) -> Result<(), CanError> {
        let mut data = [0u8; 8];
        data[..frame.len()].copy_from_slice(frame.data());
        let raw = RawCanFrame {
            can_id: frame.id().to_socketcan(),
            len: frame.len() as u8,
            data,
            ..RawCanFrame::default()
        };
        self.write_raw(&raw)
    }

    fn receive(&mut self) -> Result<Option<CanFrame>, CanError> {
        let fd = self.socket.as_raw_fd();
        loop {
            let mut raw = RawCanFrame::default();
            // SAFETY: `raw` is a repr(C) struct of CAN_MTU bytes we own; read writes at most
            // that many bytes into it, and every bit pattern is a valid RawCanFrame.
            let n = unsafe {
                libc::read(
                    fd,
                    (&mut raw as *mut RawCanFrame).cast(),
                    core::mem::size_of::<RawCanFrame>(),
                )
            };
            if n < 0 {
                let err = io::Error::last_os_error();
                match err.kind() {
                    io::ErrorKind::WouldBlock => return Ok(None),
                    io::ErrorKind::Interrupted => continue,
                    _ => {
                        return Err(CanError::Receive {
                            interface: self.ifname.as_str().to_owned(),
                            detail: err.to_string(),
                        });
                    }
                }
            }
            if n != core::mem::size_of::<RawCanFrame>() as isize {
                self.malformed = self.malformed.saturating_add(1);
                continue;
            }
            if raw.can_id & CAN_ERR_FLAG != 0 {
                // A report of the interface: kept as the bus's state, never data.
                self.error_frames = self.error_frames.saturating_add(1);
                if let Some(f) = bus_fault_of(raw.can_id, &raw.data) {
                    self.bus_fault = self.bus_fault.max(Some(f));
                }
                continue;
            }
            let len = usize::from(raw.len);
            let frame = if len <= raw.data.len() {
                CanId::from_socketcan(raw.can_id)
                    .ok()
                    .and_then(|id| CanFrame::new(id, &raw.data[..len]).ok())
            } else {
                None
            };
            match frame {
                Some(frame) => return Ok(Some(frame)),
                None => self.malformed = self.malformed.saturating_add(1),
            }
        }
    }

    fn malformed_frames(&self) -> u64 {
        self.malformed
    }

    fn take_bus_fault(&mut self) -> Option<BusFault> {
        self.bus_fault.take()
    }
}

/// Turns an open failure into a message that says what to do about it.
fn explain_open_error(err: &io::Error) -> String {
    const NO_CAN: &str = "kernel has no CAN support (AF_CAN unavailable): use the virtual bus \
                          (virtual:<name>) or the QEMU HIL runner";
    match err.raw_os_error() {
        Some(libc::EAFNOSUPPORT) | Some(libc::EPROTONOSUPPORT) => format!("{NO_CAN} ({err})"),
        Some(libc::ENODEV) => {
            if af_can_available() {
                format!(
                    "no such CAN interface ({err}); for a virtual one: \
                     `ip link add dev <name> type vcan && ip link set up <name>`"
                )
            } else {
                format!("{NO_CAN} ({err})")
            }
        }
        Some(libc::EINVAL) => format!("not a CAN interface? ({err})"),
        _ => err.to_string(),
    }
}

/// Whether the kernel can create a raw CAN socket at all (the name lookup that fails first on
/// a kernel without CAN reports ENODEV, hiding the real cause).
fn af_can_available() -> bool {
    // SAFETY: socket takes plain integers and returns a new descriptor or -1.
    let fd = unsafe {
        libc::socket(
            libc::PF_CAN,
            libc::SOCK_RAW | libc::SOCK_CLOEXEC,
            libc::CAN_RAW,
        )
    };
    if fd < 0 {
        let errno = io::Error::last_os_error().raw_os_error();
        return !matches!(
            errno,
            Some(libc::EAFNOSUPPORT) | Some(libc::EPROTONOSUPPORT)
        );
    }
    // SAFETY: fd is a descriptor we just created and own.
    unsafe { libc::close(fd) };
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_frames_say_bus_off_or_error_passive_and_nothing_else() {
        let none = [0u8; 8];
        let mut passive = [0u8; 8];
        passive[1] = 0x20; // CAN_ERR_CRTL_TX_PASSIVE
        let mut warning = [0u8; 8];
        warning[1] = 0x04; // CAN_ERR_CRTL_RX_WARNING: not yet a fault
        assert_eq!(bus_fault_of(0x2000_0040, &none), Some(BusFault::BusOff));
        assert_eq!(bus_fault_of(0x2000_0044, &passive), Some(BusFault::BusOff));
        assert_eq!(
            bus_fault_of(0x2000_0004, &passive),
            Some(BusFault::ErrorPassive)
        );
        assert_eq!(bus_fault_of(0x2000_0004, &warning), None);
        // No error flag: data, whatever the bits.
        assert_eq!(bus_fault_of(0x0000_0040, &passive), None);
        assert!(BusFault::BusOff > BusFault::ErrorPassive);
    }

    #[test]
    fn interface_names_are_validated_before_the_kernel_sees_them() {
        assert!(valid_ifname("can0"));
        assert!(valid_ifname("vcan0"));
        assert!(valid_ifname("my.can-bus_1"));
        assert!(!valid_ifname(""));
        assert!(!valid_ifname("a/b"));
        assert!(!valid_ifname("sixteen_chars_xx"));
        assert!(!valid_ifname(".."));
        let err = SocketCanBus::open("bad/name").unwrap_err().to_string();
        assert!(err.contains("bad/name") && err.contains("invalid"), "{err}");
    }

    #[test]
    fn opening_a_missing_interface_names_it_and_explains() {
        // On this host the kernel has no CAN; in a CAN-capable guest the interface is absent.
        let err = SocketCanBus::open("nocan7").unwrap_err().to_string();
        assert!(err.contains("\"nocan7\""), "{err}");
        assert!(
            err.contains("kernel has no CAN support") || err.contains("no such CAN interface"),
            "{err}"
        );
    }

    #[test]
    fn no_can_kernel_message_points_at_the_alternatives() {
        let msg = explain_open_error(&io::Error::from_raw_os_error(libc::EAFNOSUPPORT));
        assert!(msg.contains("kernel has no CAN support (AF_CAN unavailable)"));
        assert!(msg.contains("virtual bus") && msg.contains("QEMU HIL runner"));
    }
}
