//! Memory-mapped streaming I/O on a V4L2 capture queue: the buffers are requested and mapped
//! once, then dequeued, read and queued again for as long as the camera runs.
//!
//! What the driver hands back is checked before it is used: the buffer index against the
//! buffers mapped, `bytesused` against the mapping. A buffer is read only while dequeued
//! (the borrow of [`MmapStream::data`] ends before [`MmapStream::queue`] can be called), and
//! `Drop` stops the stream and unmaps without panicking whatever the driver answers.

use std::io;
use std::ptr::NonNull;
use std::time::Duration;

use v4l::v4l_sys::{v4l2_buffer, v4l2_memory_V4L2_MEMORY_MMAP, v4l2_requestbuffers};
use v4l::v4l2::vidioc;

use super::device::{CAPTURE, Device};

/// Most buffers requested.
pub const MAX_BUFFERS: u32 = 32;
/// Largest buffer mapped, bytes.
const MAX_BUFFER_BYTES: usize = 512 << 20;

/// One dequeued buffer, as the driver described it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dequeued {
    pub index: usize,
    /// Bytes of frame data (never more than the mapping).
    pub bytes: usize,
    pub flags: u32,
    pub sequence: u32,
    pub timestamp_s: i64,
    pub timestamp_us: i64,
}

struct Mapping {
    ptr: NonNull<u8>,
    len: usize,
}

/// The mapped buffers of a device that owns them.
pub struct MmapStream {
    maps: Vec<Mapping>,
    streaming: bool,
    /// Last: dropped after the mappings are released.
    dev: Device,
}

// SAFETY: the mappings are plain memory owned by this value alone; moving it to another
// thread moves all of it.
unsafe impl Send for MmapStream {}

impl std::fmt::Debug for MmapStream {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MmapStream")
            .field("buffers", &self.maps.len())
            .field("streaming", &self.streaming)
            .finish()
    }
}

fn zeroed_buffer(index: u32) -> v4l2_buffer {
    // SAFETY: v4l2_buffer is plain old data; all-zero is a valid value.
    let mut b: v4l2_buffer = unsafe { std::mem::zeroed() };
    b.index = index;
    b.type_ = CAPTURE;
    b.memory = v4l2_memory_V4L2_MEMORY_MMAP;
    b
}

impl MmapStream {
    /// Requests `count` buffers (the driver may give another number, 1..=[`MAX_BUFFERS`])
    /// and maps them read-only; the stream is not started.
    pub fn new(dev: Device, count: u32) -> io::Result<Self> {
        let mut stream = Self {
            maps: Vec::new(),
            streaming: false,
            dev,
        };
        // SAFETY: plain old data.
        let mut req: v4l2_requestbuffers = unsafe { std::mem::zeroed() };
        req.count = count.clamp(1, MAX_BUFFERS);
        req.type_ = CAPTURE;
        req.memory = v4l2_memory_V4L2_MEMORY_MMAP;
        // SAFETY: VIDIOC_REQBUFS takes a v4l2_requestbuffers.
        unsafe { stream.dev.ioctl(vidioc::VIDIOC_REQBUFS, &mut req)? };
        if req.count == 0 || req.count > MAX_BUFFERS {
            return Err(io::Error::other(format!(
                "the driver granted {} buffers (1..={MAX_BUFFERS} needed)",
                req.count
            )));
        }
        for index in 0..req.count {
            let mut b = zeroed_buffer(index);
            // SAFETY: VIDIOC_QUERYBUF takes a v4l2_buffer.
            unsafe { stream.dev.ioctl(vidioc::VIDIOC_QUERYBUF, &mut b)? };
            let len = b.length as usize;
            if len == 0 || len > MAX_BUFFER_BYTES {
                return Err(io::Error::other(format!(
                    "buffer {index} is {len} bytes long (1..={MAX_BUFFER_BYTES} expected)"
                )));
            }
            // SAFETY: for MMAP buffers the driver fills `m.offset`.
            let offset = unsafe { b.m.offset };
            // SAFETY: a fresh read-only shared mapping of the driver's buffer; the result is
            // checked before use.
            let ptr = unsafe {
                libc::mmap(
                    std::ptr::null_mut(),
                    len,
                    libc::PROT_READ,
                    libc::MAP_SHARED,
                    stream.dev.raw_fd(),
                    libc::off_t::from(offset),
                )
            };
            if ptr == libc::MAP_FAILED {
                return Err(io::Error::last_os_error());
            }
            let Some(ptr) = NonNull::new(ptr.cast::<u8>()) else {
                return Err(io::Error::other("mmap returned a null mapping"));
            };
            stream.maps.push(Mapping { ptr, len });
        }
        Ok(stream)
    }

    pub fn buffers(&self) -> usize {
        self.maps.len()
    }

    pub fn device(&self) -> &Device {
        &self.dev
    }

    /// Queues every buffer and starts streaming.
    pub fn start(&mut self) -> io::Result<()> {
        for index in 0..self.maps.len() {
            self.queue(index)?;
        }
        let mut t = CAPTURE as libc::c_int;
        // SAFETY: VIDIOC_STREAMON takes an int (the buffer type).
        unsafe { self.dev.ioctl(vidioc::VIDIOC_STREAMON, &mut t)? };
        self.streaming = true;
        Ok(())
    }

    /// Gives buffer `index` back to the driver.
    pub fn queue(&mut self, index: usize) -> io::Result<()> {
        let index = u32::try_from(index)
            .ok()
            .filter(|&i| (i as usize) < self.maps.len())
            .ok_or_else(|| io::Error::other(format!("no buffer {index}")))?;
        let mut b = zeroed_buffer(index);
        // SAFETY: VIDIOC_QBUF takes a v4l2_buffer.
        unsafe { self.dev.ioctl(vidioc::VIDIOC_QBUF, &mut b) }
    }

    /// The next filled buffer, waiting at most `timeout`; `None` when none came.
    pub fn dequeue(&mut self, timeout: Duration) -> io::Result<Option<Dequeued>> {
        let mut pfd = libc::pollfd {
            fd: self.dev.raw_fd(),
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = libc::c_int::try_from(timeout.as_millis()).unwrap_or(libc::c_int::MAX);
        // SAFETY: one pollfd we own.
        let n = unsafe { libc::poll(&mut pfd, 1, ms) };
        if n < 0 {
            let e = io::Error::last_os_error();
            return if e.kind() == io::ErrorKind::Interrupted {
                Ok(None)
            } else {
                Err(e)
            };
        }
        if n == 0 {
            return Ok(None);
        }
        if pfd.revents & (libc::POLLERR | libc::POLLHUP | libc::POLLNVAL) != 0
            && pfd.revents & libc::POLLIN == 0
        {
            return Err(io::Error::other(format!(
                "poll reports the device failed (revents {:#x})",
                pfd.revents
            )));
        }
        let mut b = zeroed_buffer(0);
        // SAFETY: VIDIOC_DQBUF takes a v4l2_buffer.
        match unsafe { self.dev.ioctl(vidioc::VIDIOC_DQBUF, &mut b) } {
            Ok(()) => {}
            Err(e) if e.raw_os_error() == Some(libc::EAGAIN) => return Ok(None),
            Err(e) => return Err(e),
        }
        let index = b.index as usize;
        let Some(map) = self.maps.get(index) else {
            return Err(io::Error::other(format!(
                "the driver returned buffer {index} of {}",
                self.maps.len()
            )));
        };
        // Some drivers leave bytesused at 0 for a full buffer.
        let bytes = match b.bytesused as usize {
            0 => map.len,
            n => n.min(map.len),
        };
        Ok(Some(Dequeued {
            index,
            bytes,
            flags: b.flags,
            sequence: b.sequence,
            timestamp_s: b.timestamp.tv_sec,
            timestamp_us: b.timestamp.tv_usec,
        }))
    }

    /// The data of a dequeued buffer.
    pub fn data(&self, d: &Dequeued) -> &[u8] {
        match self.maps.get(d.index) {
            // SAFETY: the mapping is live for `self`'s lifetime, `len` bytes long, read-only;
            // the buffer is dequeued (the driver does not write it) until `queue`, which
            // needs `&mut self` and so cannot run while this borrow lives.
            Some(m) => unsafe { std::slice::from_raw_parts(m.ptr.as_ptr(), d.bytes.min(m.len)) },
            None => &[],
        }
    }
}

impl Drop for MmapStream {
    fn drop(&mut self) {
        if self.streaming {
            let mut t = CAPTURE as libc::c_int;
            // SAFETY: VIDIOC_STREAMOFF takes an int.
            if let Err(e) = unsafe { self.dev.ioctl(vidioc::VIDIOC_STREAMOFF, &mut t) } {
                tracing::warn!("V4L2 STREAMOFF failed: {e}");
            }
        }
        for m in self.maps.drain(..) {
            // SAFETY: a mapping made in `new`, unmapped once.
            if unsafe { libc::munmap(m.ptr.as_ptr().cast(), m.len) } != 0 {
                tracing::warn!(
                    "munmap of a V4L2 buffer failed: {}",
                    io::Error::last_os_error()
                );
            }
        }
        // SAFETY: plain old data.
        let mut req: v4l2_requestbuffers = unsafe { std::mem::zeroed() };
        req.type_ = CAPTURE;
        req.memory = v4l2_memory_V4L2_MEMORY_MMAP;
        // SAFETY: VIDIOC_REQBUFS takes a v4l2_requestbuffers; count 0 frees them.
        let _ = unsafe { self.dev.ioctl(vidioc::VIDIOC_REQBUFS, &mut req) };
    }
}
