//! A V4L2 camera (`v4l2:/dev/videoN`) as a frame source.
//!
//! At open the device must capture by streaming I/O and deliver the camera file's size in
//! one of YUYV, MJPEG or GREY (chosen in that order, or as asked); otherwise it is refused
//! naming the device, the sizes it offers and the size the camera file states. It then
//! streams continuously into a few memory-mapped buffers; between captures they are
//! drained, so a capture gets frames exposed after it was asked for.
//!
//! **Time.** A buffer stamped `V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC` carries `CLOCK_MONOTONIC`
//! — the bus clock itself (`shm_schema::time`), so it maps one to one. Where the stamp is
//! taken (`TSTAMP_SRC`) decides the middle of the exposure:
//! * start of exposure: `stamp + exposure / 2`;
//! * end of frame (most drivers): `stamp − readout − exposure / 2`, the readout (the time
//!   from the end of exposure to the end of the frame's transfer) taken as one frame
//!   interval unless given: early rather than late, so that no frame exposed before a
//!   request counts as after it.
//!
//! The exposure is the device's `V4L2_CID_EXPOSURE_ABSOLUTE` when it has one, else the
//! configured value. A buffer without a monotonic stamp (or an implausible one) is stamped
//! when it is dequeued, and the first buffers after a request are dropped (they may have
//! waited in the queue).

pub mod device;
pub mod stream;

use std::path::Path;
use std::str::FromStr;
use std::time::{Duration, Instant};

use shm_schema::PixelFormat;
use v4l::v4l_sys::{
    V4L2_BUF_FLAG_ERROR, V4L2_BUF_FLAG_TIMESTAMP_MASK, V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC,
    V4L2_BUF_FLAG_TSTAMP_SRC_MASK, V4L2_BUF_FLAG_TSTAMP_SRC_SOE, v4l2_field_V4L2_FIELD_NONE,
};

use crate::convert::{self, ConvertError};
use crate::source::{Frame, FramePose, FrameSource, Poll, Refusal, RefusalKind, SourceError};
use device::{Device, FrameSizes, PixFormat, fourcc, fourcc_text};
use stream::{Dequeued, MmapStream};

/// Why a V4L2 device was refused or failed.
#[derive(Debug, thiserror::Error)]
pub enum V4l2Error {
    #[error("V4L2 device {device}: {what}: {source}")]
    Io {
        device: String,
        what: &'static str,
        source: std::io::Error,
    },
    #[error("V4L2 device {device}: {reason}")]
    Refused { device: String, reason: String },
}

/// The device layouts the camera reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    Yuyv,
    Mjpeg,
    Grey,
}

impl Layout {
    fn matches(self, code: u32) -> bool {
        match self {
            Self::Yuyv => code == fourcc(b"YUYV"),
            Self::Mjpeg => code == fourcc(b"MJPG") || code == fourcc(b"JPEG"),
            Self::Grey => code == fourcc(b"GREY"),
        }
    }
}

/// Which layout to ask the device for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FormatChoice {
    /// YUYV, else MJPEG, else GREY: the first the device offers at the size.
    #[default]
    Auto,
    Only(Layout),
}

impl FromStr for FormatChoice {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "yuyv" => Ok(Self::Only(Layout::Yuyv)),
            "mjpeg" | "mjpg" => Ok(Self::Only(Layout::Mjpeg)),
            "grey" | "gray" => Ok(Self::Only(Layout::Grey)),
            _ => Err(format!(
                "pixel format {s:?}: expected auto, yuyv, mjpeg or grey"
            )),
        }
    }
}

/// How to run the device.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct V4l2Options {
    /// Buffers requested (the driver may grant another number).
    pub buffers: u32,
    pub format: FormatChoice,
    /// Exposure when the device does not report one, s.
    pub exposure_s: f64,
    /// End of exposure to end-of-frame stamp, s; `None`: one frame interval.
    pub readout_s: Option<f64>,
}

impl Default for V4l2Options {
    fn default() -> Self {
        Self {
            buffers: 4,
            format: FormatChoice::Auto,
            exposure_s: 0.010,
            readout_s: None,
        }
    }
}

/// Picks the format for `width × height`: the first layout of the choice that the device
/// offers at that size; else a description of what it does offer.
pub fn choose_format(
    offered: &[(u32, FrameSizes)],
    width: u32,
    height: u32,
    choice: FormatChoice,
) -> Result<(Layout, u32), String> {
    let order: &[Layout] = match choice {
        FormatChoice::Auto => &[Layout::Yuyv, Layout::Mjpeg, Layout::Grey],
        FormatChoice::Only(l) => match l {
            Layout::Yuyv => &[Layout::Yuyv],
            Layout::Mjpeg => &[Layout::Mjpeg],
            Layout::Grey => &[Layout::Grey],
        },
    };
    for &layout in order {
        if let Some((code, _)) = offered
            .iter()
            .find(|(code, sizes)| layout.matches(*code) && sizes.offers(width, height))
        {
            return Ok((layout, *code));
        }
    }
    let readable = |code: u32| {
        [Layout::Yuyv, Layout::Mjpeg, Layout::Grey]
            .iter()
            .any(|l| l.matches(code))
    };
    let mut list: Vec<String> = offered
        .iter()
        .filter(|(code, _)| readable(*code))
        .map(|(code, sizes)| format!("{}: {sizes}", fourcc_text(*code)))
        .collect();
    let others: Vec<String> = offered
        .iter()
        .filter(|(code, _)| !readable(*code))
        .map(|(code, _)| fourcc_text(*code))
        .collect();
    if !others.is_empty() {
        let shown = others
            .iter()
            .take(8)
            .cloned()
            .collect::<Vec<_>>()
            .join(", ");
        let more = if others.len() > 8 { ", ..." } else { "" };
        list.push(format!(
            "{} formats the camera does not read ({shown}{more})",
            others.len()
        ));
    }
    Err(format!(
        "it offers {}",
        if list.is_empty() {
            "no capture formats".to_owned()
        } else {
            list.join("; ")
        }
    ))
}

/// Where a buffer's stamp was taken, on the bus clock (ns).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BufferStamp {
    StartOfExposure(u64),
    EndOfFrame(u64),
}

/// A buffer's stamp on the bus clock, or `None` when it is not `CLOCK_MONOTONIC` or not
/// plausible (more than 1 s ahead of `now_ns` or 60 s behind it).
pub fn buffer_stamp(flags: u32, sec: i64, usec: i64, now_ns: u64) -> Option<BufferStamp> {
    if flags & V4L2_BUF_FLAG_TIMESTAMP_MASK != V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC {
        return None;
    }
    let sec = u64::try_from(sec).ok()?;
    let usec = u64::try_from(usec).ok().filter(|&u| u < 1_000_000)?;
    let ns = sec.checked_mul(1_000_000_000)?.checked_add(usec * 1000)?;
    if ns > now_ns.saturating_add(1_000_000_000) || ns.saturating_add(60_000_000_000) < now_ns {
        return None;
    }
    Some(
        if flags & V4L2_BUF_FLAG_TSTAMP_SRC_MASK == V4L2_BUF_FLAG_TSTAMP_SRC_SOE {
            BufferStamp::StartOfExposure(ns)
        } else {
            BufferStamp::EndOfFrame(ns)
        },
    )
}

/// The middle of the exposure (ns) of a frame stamped `stamp`.
pub fn exposure_mid_ns(stamp: BufferStamp, exposure_s: f64, readout_s: f64) -> u64 {
    let ns = |s: f64| (s.max(0.0) * 1e9) as u64;
    match stamp {
        BufferStamp::StartOfExposure(t) => t.saturating_add(ns(exposure_s / 2.0)),
        BufferStamp::EndOfFrame(t) => t.saturating_sub(ns(readout_s) + ns(exposure_s / 2.0)),
    }
}

/// A V4L2 capture device, streaming.
#[derive(Debug)]
pub struct V4l2Source {
    name: String,
    card: String,
    layout: Layout,
    code: u32,
    format: PixFormat,
    width_px: u32,
    height_px: u32,
    options: V4l2Options,
    frame_interval_s: Option<f64>,
    stream: MmapStream,
    /// The request frames are being taken for, and how many unstamped buffers to drop.
    request_ns: u64,
    skip_unstamped: usize,
    warned_clock: bool,
    stale_dropped: u64,
}

impl V4l2Source {
    /// Opens `path` and sets it to the camera file's size; refuses a device that cannot.
    pub fn open(
        path: &Path,
        camera: &perception::Camera,
        options: V4l2Options,
    ) -> Result<Self, V4l2Error> {
        let name = path.display().to_string();
        let io = |what: &'static str| {
            let device = name.clone();
            move |source| V4l2Error::Io {
                device,
                what,
                source,
            }
        };
        let refused = |reason: String| V4l2Error::Refused {
            device: name.clone(),
            reason,
        };
        let (w, h) = (camera.width_px, camera.height_px);
        convert::check_size(w, h).map_err(|e| refused(format!("camera file: {e}")))?;
        let dev = Device::open(path).map_err(io("cannot open"))?;
        let caps = dev
            .capabilities()
            .map_err(io("VIDIOC_QUERYCAP failed (not a V4L2 device?)"))?;
        let what = format!("{} (driver {})", caps.card, caps.driver);
        if !caps.can_capture() {
            return Err(refused(format!(
                "{what} is not a single-planar video capture device"
            )));
        }
        if !caps.can_stream() {
            return Err(refused(format!("{what} does not support streaming I/O")));
        }
        let mut offered = Vec::new();
        for code in dev.formats().map_err(io("VIDIOC_ENUM_FMT failed"))? {
            let sizes = dev
                .frame_sizes(code)
                .map_err(io("VIDIOC_ENUM_FRAMESIZES failed"))?;
            offered.push((code, sizes));
        }
        let cannot = |why: String| {
            refused(format!(
                "{what} cannot deliver {w}x{h} px (the size the camera file states) in {}: {why}",
                match options.format {
                    FormatChoice::Auto => "YUYV, MJPEG or GREY".to_owned(),
                    FormatChoice::Only(l) => format!("{l:?}").to_uppercase(),
                }
            ))
        };
        let (layout, code) = choose_format(&offered, w, h, options.format).map_err(cannot)?;
        let format = dev
            .set_format(w, h, code)
            .map_err(io("VIDIOC_S_FMT failed"))?;
        if (format.width, format.height, format.fourcc) != (w, h, code) {
            return Err(cannot(format!(
                "asked for {w}x{h} {}, it set {}x{} {}",
                fourcc_text(code),
                format.width,
                format.height,
                fourcc_text(format.fourcc)
            )));
        }
        if format.field != v4l2_field_V4L2_FIELD_NONE {
            return Err(refused(format!(
                "{what} delivers interlaced frames (field {}): only progressive frames are read",
                format.field
            )));
        }
        let frame_interval_s = dev.frame_interval_s();
        let mut stream = MmapStream::new(dev, options.buffers).map_err(io("cannot map buffers"))?;
        stream.start().map_err(io("VIDIOC_STREAMON failed"))?;
        tracing::info!(
            "{name}: {what}, {w}x{h} {} (stride {} bytes), {} buffers, frame interval {:?} s",
            fourcc_text(code),
            format.bytes_per_line,
            stream.buffers(),
            frame_interval_s
        );
        Ok(Self {
            name,
            card: what,
            layout,
            code,
            format,
            width_px: w,
            height_px: h,
            options,
            frame_interval_s,
            stream,
            request_ns: 0,
            skip_unstamped: 0,
            warned_clock: false,
            stale_dropped: 0,
        })
    }

    /// The device and driver, as `VIDIOC_QUERYCAP` names them.
    pub fn card(&self) -> &str {
        &self.card
    }

    pub fn layout(&self) -> Layout {
        self.layout
    }

    /// Frames dropped because they were exposed before the capture was asked for.
    pub fn stale_dropped(&self) -> u64 {
        self.stale_dropped
    }

    /// Converts a dequeued buffer into `frame`'s pixels.
    fn convert(&self, d: &Dequeued, pixels: &mut Vec<u8>) -> Result<PixelFormat, Refusal> {
        let refuse = |kind, message: String| Refusal {
            kind,
            message: format!("{} buffer {}: {message}", self.name, d.sequence),
        };
        if d.flags & V4L2_BUF_FLAG_ERROR != 0 {
            return Err(refuse(
                RefusalKind::Buffer,
                "the driver flagged it as corrupted".into(),
            ));
        }
        let data = self.stream.data(d);
        let (w, h) = (self.width_px, self.height_px);
        // A driver that leaves bytesperline at 0 packs its rows.
        let stride = |bpp: u32| match self.format.bytes_per_line {
            0 => w * bpp,
            s => s,
        };
        let r = match self.layout {
            Layout::Yuyv => convert::yuyv_to_rgb(data, w, h, stride(2), pixels),
            Layout::Grey => convert::grey_to_gray8(data, w, h, stride(1), pixels),
            Layout::Mjpeg => convert::decode_mjpeg(data, w, h, pixels),
        };
        r.map_err(|e| match e {
            ConvertError::Jpeg(_) | ConvertError::JpegSize { .. } => {
                refuse(RefusalKind::Decode, e.to_string())
            }
            e => refuse(RefusalKind::Buffer, e.to_string()),
        })
    }
}

impl FrameSource for V4l2Source {
    fn describe(&self) -> String {
        format!(
            "v4l2:{} {}x{} {} ({})",
            self.name,
            self.width_px,
            self.height_px,
            fourcc_text(self.code),
            self.card
        )
    }

    fn size(&self) -> (u32, u32) {
        (self.width_px, self.height_px)
    }

    fn needs_arm_pose(&self) -> bool {
        true
    }

    fn next_frame(
        &mut self,
        not_before_ns: u64,
        timeout: Duration,
        frame: &mut Frame,
    ) -> Result<Poll, SourceError> {
        let io = |what: &'static str| {
            let device = self.name.clone();
            move |source| V4l2Error::Io {
                device,
                what,
                source,
            }
        };
        if not_before_ns != self.request_ns {
            self.request_ns = not_before_ns;
            self.skip_unstamped = self.stream.buffers();
        }
        let end = Instant::now() + timeout;
        loop {
            let left = end.saturating_duration_since(Instant::now());
            let Some(d) = self
                .stream
                .dequeue(left)
                .map_err(io("VIDIOC_DQBUF failed"))?
            else {
                return Ok(Poll::NotYet);
            };
            let now = shm_schema::time::monotonic_ns();
            let exposure_s = self
                .stream
                .device()
                .exposure_s()
                .unwrap_or(self.options.exposure_s);
            let readout_s = self
                .options
                .readout_s
                .or(self.frame_interval_s)
                .unwrap_or(0.0);
            let stamp = buffer_stamp(d.flags, d.timestamp_s, d.timestamp_us, now);
            let stale = match stamp {
                Some(s) => {
                    let mid = exposure_mid_ns(s, exposure_s, readout_s);
                    mid.saturating_sub((exposure_s.max(0.0) * 0.5e9) as u64) < not_before_ns
                }
                None => {
                    if !self.warned_clock {
                        self.warned_clock = true;
                        tracing::warn!(
                            "{}: buffers carry no CLOCK_MONOTONIC stamp (flags {:#x}): frames \
                             are stamped when dequeued, and the first {} after each request \
                             are dropped",
                            self.name,
                            d.flags,
                            self.stream.buffers()
                        );
                    }
                    if self.skip_unstamped > 0 {
                        self.skip_unstamped -= 1;
                        true
                    } else {
                        false
                    }
                }
            };
            if stale {
                self.stale_dropped += 1;
                self.stream
                    .queue(d.index)
                    .map_err(io("VIDIOC_QBUF failed"))?;
                continue;
            }
            let converted = self.convert(&d, &mut frame.pixels);
            self.stream
                .queue(d.index)
                .map_err(io("VIDIOC_QBUF failed"))?;
            let format = match converted {
                Ok(f) => f,
                Err(r) => return Ok(Poll::Refused(r)),
            };
            let stamp = stamp.unwrap_or(BufferStamp::EndOfFrame(now));
            frame.width_px = self.width_px;
            frame.height_px = self.height_px;
            frame.format = format;
            frame.exposure_mid_ns = exposure_mid_ns(stamp, exposure_s, readout_s);
            frame.exposure_s = exposure_s;
            frame.pose = FramePose::AtExposure;
            frame.origin = format!("{} buffer {}", self.name, d.sequence);
            return Ok(Poll::Frame);
        }
    }

    fn idle(&mut self, timeout: Duration) -> Result<(), SourceError> {
        let io = |source| V4l2Error::Io {
            device: self.name.clone(),
            what: "draining the queue failed",
            source,
        };
        let mut wait = timeout;
        // Hand every filled buffer straight back: the next capture gets fresh ones.
        while let Some(d) = self.stream.dequeue(wait).map_err(io)? {
            self.stream.queue(d.index).map_err(io)?;
            wait = Duration::ZERO;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn the_format_is_the_first_layout_offered_at_the_camera_files_size() {
        let yuyv = fourcc(b"YUYV");
        let mjpg = fourcc(b"MJPG");
        let grey = fourcc(b"GREY");
        let offered = vec![
            (fourcc(b"RGB3"), FrameSizes::Discrete(vec![(640, 480)])),
            (mjpg, FrameSizes::Discrete(vec![(1280, 720), (640, 480)])),
            (yuyv, FrameSizes::Discrete(vec![(640, 480)])),
            (
                grey,
                FrameSizes::Stepwise {
                    width: (16, 4096, 16),
                    height: (16, 4096, 16),
                },
            ),
        ];
        assert_eq!(
            choose_format(&offered, 640, 480, FormatChoice::Auto),
            Ok((Layout::Yuyv, yuyv))
        );
        assert_eq!(
            choose_format(&offered, 1280, 720, FormatChoice::Auto),
            Ok((Layout::Mjpeg, mjpg))
        );
        assert_eq!(
            choose_format(&offered, 800, 608, FormatChoice::Auto),
            Ok((Layout::Grey, grey))
        );
        assert_eq!(
            choose_format(&offered, 640, 480, FormatChoice::Only(Layout::Grey)),
            Ok((Layout::Grey, grey))
        );
        let e = choose_format(&offered, 1920, 1080, FormatChoice::Only(Layout::Yuyv)).unwrap_err();
        assert!(
            e.contains("YUYV: 640x480") && e.contains("MJPG: 1280x720, 640x480"),
            "{e}"
        );
        assert!(
            e.contains("1 formats the camera does not read (RGB3)"),
            "{e}"
        );
        assert!(
            choose_format(&[], 640, 480, FormatChoice::Auto)
                .unwrap_err()
                .contains("no capture formats")
        );
        assert_eq!(
            "MJPEG".parse::<FormatChoice>(),
            Ok(FormatChoice::Only(Layout::Mjpeg))
        );
        assert!("rgb".parse::<FormatChoice>().is_err());
    }

    #[test]
    fn monotonic_buffer_stamps_map_onto_the_bus_clock() {
        let mono = V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC;
        let now = 100_000 * MS;
        assert_eq!(
            buffer_stamp(mono, 99, 500_000, now),
            Some(BufferStamp::EndOfFrame(99_500 * MS))
        );
        assert_eq!(
            buffer_stamp(mono | V4L2_BUF_FLAG_TSTAMP_SRC_SOE, 99, 0, now),
            Some(BufferStamp::StartOfExposure(99_000 * MS))
        );
        // Not monotonic, broken or implausible: none.
        assert_eq!(buffer_stamp(0, 99, 0, now), None);
        assert_eq!(
            buffer_stamp(v4l::v4l_sys::V4L2_BUF_FLAG_TIMESTAMP_COPY, 99, 0, now),
            None
        );
        assert_eq!(buffer_stamp(mono, -1, 0, now), None);
        assert_eq!(buffer_stamp(mono, 99, 1_000_000, now), None);
        assert_eq!(buffer_stamp(mono, 102, 0, now), None);
        assert_eq!(buffer_stamp(mono, 10, 0, now), None);
        assert_eq!(buffer_stamp(mono, i64::MAX, 0, u64::MAX), None);
    }

    #[test]
    fn the_middle_of_the_exposure_is_before_an_end_of_frame_stamp_and_after_a_start_stamp() {
        let t = 1_000 * MS;
        assert_eq!(
            exposure_mid_ns(BufferStamp::StartOfExposure(t), 0.010, 0.033),
            t + 5 * MS
        );
        assert_eq!(
            exposure_mid_ns(BufferStamp::EndOfFrame(t), 0.010, 0.033),
            t - 38 * MS
        );
        assert_eq!(
            exposure_mid_ns(BufferStamp::EndOfFrame(3 * MS), 0.010, 0.033),
            0
        );
        assert_eq!(
            exposure_mid_ns(BufferStamp::EndOfFrame(t), f64::NAN, -1.0),
            t
        );
    }

    #[test]
    fn a_path_that_is_not_a_capture_device_is_refused_naming_it() {
        let cam = perception::Camera::pinhole(640, 480, 500.0);
        for path in ["/nonexistent/video9", "/dev/null"] {
            let e = V4l2Source::open(Path::new(path), &cam, V4l2Options::default()).unwrap_err();
            assert!(e.to_string().contains(path), "{e}");
        }
    }
}
