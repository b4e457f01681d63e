//! The V4L2 ioctls the camera needs, over the `v4l` crate's generated bindings, with every
//! field the driver writes checked before it is used.
//!
//! Why not `v4l::Device` and its `Capture` trait: its conversions `unwrap` what the driver
//! returns (card and format names as UTF-8, colourspace, field and control-type values a
//! newer kernel may add) and its streams panic in `Drop` when a call fails. A driver is
//! outside input like any other, so this layer reads the same structures without those
//! assumptions; the descriptor is an `OwnedFd` (closing it cannot panic).

use std::ffi::CString;
use std::io;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::os::unix::ffi::OsStrExt;
use std::path::Path;

use v4l::v4l_sys::{
    V4L2_CAP_DEVICE_CAPS, V4L2_CAP_STREAMING, V4L2_CAP_TIMEPERFRAME, V4L2_CAP_VIDEO_CAPTURE,
    V4L2_CID_EXPOSURE_ABSOLUTE, v4l2_buf_type_V4L2_BUF_TYPE_VIDEO_CAPTURE, v4l2_capability,
    v4l2_control, v4l2_fmtdesc, v4l2_format, v4l2_frmsizeenum,
    v4l2_frmsizetypes_V4L2_FRMSIZE_TYPE_CONTINUOUS, v4l2_frmsizetypes_V4L2_FRMSIZE_TYPE_DISCRETE,
    v4l2_frmsizetypes_V4L2_FRMSIZE_TYPE_STEPWISE, v4l2_streamparm,
};
use v4l::v4l2::vidioc;

/// The capture buffer type, as the ioctls take it.
pub const CAPTURE: u32 = v4l2_buf_type_V4L2_BUF_TYPE_VIDEO_CAPTURE;

/// Most formats and frame sizes enumerated (a driver that never ends its list is cut off).
const MAX_ENUM: u32 = 256;

/// A four-character pixel format code.
pub const fn fourcc(code: &[u8; 4]) -> u32 {
    u32::from_le_bytes(*code)
}

/// The code as text (`YUYV`), non-printable bytes as `?`.
pub fn fourcc_text(code: u32) -> String {
    code.to_le_bytes()
        .iter()
        .map(|&b| {
            if b.is_ascii_graphic() || b == b' ' {
                b as char
            } else {
                '?'
            }
        })
        .collect()
}

/// What `VIDIOC_QUERYCAP` says.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Capabilities {
    pub driver: String,
    pub card: String,
    /// The device node's own capabilities (`device_caps` when given).
    pub caps: u32,
}

impl Capabilities {
    pub fn can_capture(&self) -> bool {
        self.caps & V4L2_CAP_VIDEO_CAPTURE != 0
    }

    pub fn can_stream(&self) -> bool {
        self.caps & V4L2_CAP_STREAMING != 0
    }
}

/// Frame sizes a device offers for one pixel format.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrameSizes {
    Discrete(Vec<(u32, u32)>),
    /// Any size in the ranges, on the steps (continuous: step 1).
    Stepwise {
        width: (u32, u32, u32),
        height: (u32, u32, u32),
    },
    /// The driver does not enumerate sizes: only setting the format tells.
    Unknown,
}

impl FrameSizes {
    /// Whether `width × height` is one of them (`Unknown`: maybe).
    pub fn offers(&self, width: u32, height: u32) -> bool {
        let on = |v: u32, (min, max, step): (u32, u32, u32)| {
            (min..=max).contains(&v) && (v - min).is_multiple_of(step.max(1))
        };
        match self {
            Self::Discrete(sizes) => sizes.contains(&(width, height)),
            Self::Stepwise {
                width: w,
                height: h,
            } => on(width, *w) && on(height, *h),
            Self::Unknown => true,
        }
    }
}

impl std::fmt::Display for FrameSizes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Discrete(sizes) => {
                let list: Vec<String> = sizes.iter().map(|(w, h)| format!("{w}x{h}")).collect();
                write!(f, "{}", list.join(", "))
            }
            Self::Stepwise { width, height } => write!(
                f,
                "{}..{} (step {}) x {}..{} (step {})",
                width.0, width.1, width.2, height.0, height.1, height.2
            ),
            Self::Unknown => write!(f, "sizes not listed by the driver"),
        }
    }
}

/// The format a device agreed to (`VIDIOC_S_FMT`'s answer).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixFormat {
    pub width: u32,
    pub height: u32,
    pub fourcc: u32,
    pub field: u32,
    pub bytes_per_line: u32,
    pub size_image: u32,
}

/// An open V4L2 device node.
#[derive(Debug)]
pub struct Device {
    fd: OwnedFd,
}

impl Device {
    /// Opens `path` read-write and non-blocking.
    pub fn open(path: &Path) -> io::Result<Self> {
        let c = CString::new(path.as_os_str().as_bytes())
            .map_err(|_| io::Error::new(io::ErrorKind::InvalidInput, "path holds a NUL byte"))?;
        // SAFETY: a valid NUL-terminated path; the flags are plain constants.
        let fd = unsafe {
            libc::open(
                c.as_ptr(),
                libc::O_RDWR | libc::O_NONBLOCK | libc::O_CLOEXEC,
            )
        };
        if fd < 0 {
            return Err(io::Error::last_os_error());
        }
        // SAFETY: `fd` was just returned by open and is owned by nobody else.
        Ok(Self {
            fd: unsafe { OwnedFd::from_raw_fd(fd) },
        })
    }

    pub fn raw_fd(&self) -> libc::c_int {
        self.fd.as_raw_fd()
    }

    /// One ioctl, retried on EINTR.
    ///
    /// # Safety
    /// `T` must be the structure `request` encodes (its size is part of the request code).
    pub unsafe fn ioctl<T>(&self, request: vidioc::_IOC_TYPE, arg: &mut T) -> io::Result<()> {
        loop {
            // SAFETY: the caller guarantees `T` matches `request`; `arg` is live and ours.
            let r = unsafe {
                v4l::v4l2::ioctl(
                    self.raw_fd(),
                    request,
                    (arg as *mut T).cast::<libc::c_void>(),
                )
            };
            match r {
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                other => return other,
            }
        }
    }

    pub fn capabilities(&self) -> io::Result<Capabilities> {
        // SAFETY: v4l2_capability is plain old data; all-zero is a valid value.
        let mut cap: v4l2_capability = unsafe { std::mem::zeroed() };
        // SAFETY: VIDIOC_QUERYCAP takes a v4l2_capability.
        unsafe { self.ioctl(vidioc::VIDIOC_QUERYCAP, &mut cap)? };
        let caps = if cap.capabilities & V4L2_CAP_DEVICE_CAPS != 0 {
            cap.device_caps
        } else {
            cap.capabilities
        };
        Ok(Capabilities {
            driver: c_text(&cap.driver),
            card: c_text(&cap.card),
            caps,
        })
    }

    /// The pixel formats of the capture queue.
    pub fn formats(&self) -> io::Result<Vec<u32>> {
        let mut out = Vec::new();
        for index in 0..MAX_ENUM {
            // SAFETY: plain old data.
            let mut desc: v4l2_fmtdesc = unsafe { std::mem::zeroed() };
            desc.index = index;
            desc.type_ = CAPTURE;
            // SAFETY: VIDIOC_ENUM_FMT takes a v4l2_fmtdesc.
            match unsafe { self.ioctl(vidioc::VIDIOC_ENUM_FMT, &mut desc) } {
                Ok(()) => out.push(desc.pixelformat),
                Err(e) if e.raw_os_error() == Some(libc::EINVAL) => break, // end of the list
                Err(e) => return Err(e),
            }
        }
        Ok(out)
    }

    /// The frame sizes offered for `fourcc`.
    pub fn frame_sizes(&self, fourcc: u32) -> io::Result<FrameSizes> {
        let mut discrete = Vec::new();
        for index in 0..MAX_ENUM {
            // SAFETY: plain old data.
            let mut e: v4l2_frmsizeenum = unsafe { std::mem::zeroed() };
            e.index = index;
            e.pixel_format = fourcc;
            // SAFETY: VIDIOC_ENUM_FRAMESIZES takes a v4l2_frmsizeenum.
            match unsafe { self.ioctl(vidioc::VIDIOC_ENUM_FRAMESIZES, &mut e) } {
                Ok(()) => {}
                Err(err)
                    if err.raw_os_error() == Some(libc::EINVAL)
                        || err.raw_os_error() == Some(libc::ENOTTY) =>
                {
                    if index == 0 {
                        return Ok(FrameSizes::Unknown);
                    }
                    break;
                }
                Err(err) => return Err(err),
            }
            match e.type_ {
                t if t == v4l2_frmsizetypes_V4L2_FRMSIZE_TYPE_DISCRETE => {
                    // SAFETY: the driver filled the union member its type names.
                    let d = unsafe { e.__bindgen_anon_1.discrete };
                    discrete.push((d.width, d.height));
                }
                t if (t == v4l2_frmsizetypes_V4L2_FRMSIZE_TYPE_STEPWISE
                    || t == v4l2_frmsizetypes_V4L2_FRMSIZE_TYPE_CONTINUOUS)
                    && index == 0 =>
                {
                    // SAFETY: as above.
                    let s = unsafe { e.__bindgen_anon_1.stepwise };
                    return Ok(FrameSizes::Stepwise {
                        width: (s.min_width, s.max_width, s.step_width.max(1)),
                        height: (s.min_height, s.max_height, s.step_height.max(1)),
                    });
                }
                _ => break, // a type this code does not know: stop trusting the list
            }
        }
        Ok(if discrete.is_empty() {
            FrameSizes::Unknown
        } else {
            FrameSizes::Discrete(discrete)
        })
    }

    /// Asks for `width × height` in `fourcc`, progressive; returns what the driver set.
    pub fn set_format(&self, width: u32, height: u32, fourcc: u32) -> io::Result<PixFormat> {
        // SAFETY: plain old data.
        let mut f: v4l2_format = unsafe { std::mem::zeroed() };
        f.type_ = CAPTURE;
        // Writing a union member of plain old data is safe; the driver reads `pix`.
        f.fmt.pix.width = width;
        f.fmt.pix.height = height;
        f.fmt.pix.pixelformat = fourcc;
        f.fmt.pix.field = v4l::v4l_sys::v4l2_field_V4L2_FIELD_NONE;
        // SAFETY: VIDIOC_S_FMT takes a v4l2_format.
        unsafe { self.ioctl(vidioc::VIDIOC_S_FMT, &mut f)? };
        // SAFETY: for a capture queue the driver answers in `pix`.
        let p = unsafe { f.fmt.pix };
        Ok(PixFormat {
            width: p.width,
            height: p.height,
            fourcc: p.pixelformat,
            field: p.field,
            bytes_per_line: p.bytesperline,
            size_image: p.sizeimage,
        })
    }

    /// The time per frame, s, when the driver tells it.
    pub fn frame_interval_s(&self) -> Option<f64> {
        // SAFETY: plain old data.
        let mut p: v4l2_streamparm = unsafe { std::mem::zeroed() };
        p.type_ = CAPTURE;
        // SAFETY: VIDIOC_G_PARM takes a v4l2_streamparm.
        unsafe { self.ioctl(vidioc::VIDIOC_G_PARM, &mut p) }.ok()?;
        // SAFETY: for a capture queue the driver answers in `capture`.
        let c = unsafe { p.parm.capture };
        let t = c.timeperframe;
        let s = f64::from(t.numerator) / f64::from(t.denominator);
        (c.capability & V4L2_CAP_TIMEPERFRAME != 0 && t.denominator != 0 && s > 0.0 && s < 10.0)
            .then_some(s)
    }

    /// The exposure time, s, when the device has `V4L2_CID_EXPOSURE_ABSOLUTE` (100 µs units).
    pub fn exposure_s(&self) -> Option<f64> {
        let mut c = v4l2_control {
            id: V4L2_CID_EXPOSURE_ABSOLUTE,
            value: 0,
        };
        // SAFETY: VIDIOC_G_CTRL takes a v4l2_control.
        unsafe { self.ioctl(vidioc::VIDIOC_G_CTRL, &mut c) }.ok()?;
        (c.value > 0 && c.value <= 100_000).then(|| f64::from(c.value) * 1e-4)
    }
}

/// A NUL-padded byte array as text (lossy: a driver may put anything there).
fn c_text(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fourcc_codes_read_as_their_letters() {
        assert_eq!(fourcc(b"YUYV"), 0x5659_5559);
        assert_eq!(fourcc_text(fourcc(b"MJPG")), "MJPG");
        assert_eq!(fourcc_text(0x0001_4100), "?A??");
        assert_eq!(c_text(b"vivid\0\0garbage"), "vivid");
        assert_eq!(c_text(&[0xff, b'a', 0]), "\u{fffd}a");
    }

    #[test]
    fn frame_size_lists_tell_whether_a_size_is_offered() {
        let d = FrameSizes::Discrete(vec![(640, 360), (640, 480)]);
        assert!(d.offers(640, 480) && !d.offers(800, 600));
        assert_eq!(d.to_string(), "640x360, 640x480");
        let s = FrameSizes::Stepwise {
            width: (16, 1920, 16),
            height: (16, 1080, 2),
        };
        assert!(s.offers(640, 480) && !s.offers(650, 480) && !s.offers(1936, 480));
        assert!(FrameSizes::Unknown.offers(1, 1));
    }

    #[test]
    fn a_path_that_is_not_a_device_is_an_error() {
        assert!(Device::open(Path::new("/nonexistent/video0")).is_err());
        let dev = Device::open(Path::new("/dev/null")).unwrap();
        assert!(dev.capabilities().is_err());
        assert!(dev.exposure_s().is_none() && dev.frame_interval_s().is_none());
    }
}
