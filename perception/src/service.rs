//! The `cell-perception` process: camera frames in, mark observations, fused objects and a
//! report per frame out.
//!
//! Per frame: validate the header (it comes from another process: every field is checked),
//! read every mark ([`MarkReader`]), report what was seen ([`FrameReport`], read marks with
//! their pose, refused ones with where they are, so the supervisor can centre on them).
//! Per capture (the frames of one [`shm_schema::CaptureRequest`], camera still): average the
//! readings of each mark (paper §3.2), look up σ, propagate into the robot frame, publish a
//! [`shm_schema::MarkObservation`], add it to the object's fusion and publish the new
//! [`shm_schema::ObjectEstimate`]. Commands forget objects (conveyed) or everything.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use image::RgbImage;
use shm_schema::{
    CameraFrameHeader, CellBus, FrameReport, Heartbeat, MAX_PAYLOAD_BYTES, MAX_SIGHTINGS,
    MarkSighting, Name, ObjectEstimate, PerceptionCommand, PerceptionCommandKind, PixelFormat,
    ProcessRole, Reason, Stamp, catalogue,
};

use crate::geometry::Pose;
use crate::reliability::stddev_map::from_reader_order;
use crate::reliability::{
    CameraAtExposure, Cov6, MarkMeasurement, ObjectFuser, ReliabilityConfig, StdDevMaps,
    average_poses, propagate_mark, to_object_estimate,
};
use crate::{Camera, MarkPayload, MarkReader, ReaderConfig};

/// Largest frame side the process accepts (px).
pub const MAX_SIDE_PX: u32 = 4096;
/// Zoom range the process accepts.
pub const ZOOM_RANGE: (f64, f64) = (1.0, 8.0);
/// Most zoom settings whose reader is kept.
const MAX_READERS: usize = 8;
/// Heartbeat period.
const HEARTBEAT_PERIOD: Duration = Duration::from_millis(20);

/// Everything the process needs, validated at start.
#[derive(Debug, Clone)]
pub struct PerceptionSetup {
    pub instance: String,
    pub camera: Camera,
    pub reader: ReaderConfig,
    pub reliability: ReliabilityConfig,
    pub maps: StdDevMaps,
}

/// Why a frame was refused (it never reaches the reader).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    #[error("frame {0}x{1} px does not match the camera calibration ({2}x{3} px)")]
    Size(u32, u32, u32, u32),
    #[error("pixel format {0} is not known")]
    PixelFormat(u32),
    #[error("stride {stride} bytes is too small for {width} px of {bpp} bytes")]
    Stride { stride: u32, width: u32, bpp: u32 },
    #[error("frame carries {got} bytes, its header promises {want}")]
    Short { got: usize, want: usize },
    #[error("robot_from_camera is not a finite unit pose")]
    CameraPose,
    #[error("zoom {0} is outside {min}..={max}", min = ZOOM_RANGE.0, max = ZOOM_RANGE.1)]
    Zoom(f64),
    #[error("frame {index} of a capture of {count} frames")]
    CaptureIndex { index: u32, count: u32 },
}

/// A validated frame header in this crate's types.
#[derive(Debug, Clone, Copy)]
struct FrameMeta {
    capture_id: u64,
    frame_index: u32,
    frames_in_capture: u32,
    seq: u64,
    zoom: f64,
    robot_from_camera: Pose,
    format: PixelFormat,
}

/// Checks a frame header and its pixel buffer against the calibration.
fn validate_frame(
    h: &CameraFrameHeader,
    pixels: usize,
    camera: &Camera,
) -> Result<FrameMeta, FrameError> {
    if h.width_px != camera.width_px || h.height_px != camera.height_px {
        return Err(FrameError::Size(
            h.width_px,
            h.height_px,
            camera.width_px,
            camera.height_px,
        ));
    }
    let format =
        PixelFormat::from_raw(h.pixel_format).ok_or(FrameError::PixelFormat(h.pixel_format))?;
    let bpp = format.bytes_per_pixel();
    if u64::from(h.stride_bytes) < u64::from(h.width_px) * u64::from(bpp) {
        return Err(FrameError::Stride {
            stride: h.stride_bytes,
            width: h.width_px,
            bpp,
        });
    }
    let want = h.stride_bytes as usize * h.height_px as usize;
    if pixels < want {
        return Err(FrameError::Short { got: pixels, want });
    }
    let robot_from_camera = crate::reliability::fuser::from_shm_pose(&h.robot_from_camera)
        .ok_or(FrameError::CameraPose)?;
    if !(ZOOM_RANGE.0..=ZOOM_RANGE.1).contains(&h.zoom) {
        return Err(FrameError::Zoom(h.zoom));
    }
    let count = h.frames_in_capture.max(1);
    if h.frame_index >= count || count > shm_schema::CaptureRequest::MAX_FRAMES {
        return Err(FrameError::CaptureIndex {
            index: h.frame_index,
            count: h.frames_in_capture,
        });
    }
    Ok(FrameMeta {
        capture_id: h.capture_id,
        frame_index: h.frame_index,
        frames_in_capture: count,
        seq: h.stamp.seq,
        zoom: h.zoom,
        robot_from_camera,
        format,
    })
}

/// Copies a frame into an RGB image (grey frames are expanded).
fn to_rgb(meta: &FrameMeta, h: &CameraFrameHeader, pixels: &[u8]) -> RgbImage {
    let (w, hgt, stride) = (
        h.width_px as usize,
        h.height_px as usize,
        h.stride_bytes as usize,
    );
    let mut out = Vec::with_capacity(w * hgt * 3);
    for row in 0..hgt {
        let line = &pixels[row * stride..];
        match meta.format {
            PixelFormat::Rgb8 => out.extend_from_slice(&line[..w * 3]),
            PixelFormat::Gray8 => {
                for &g in &line[..w] {
                    out.extend_from_slice(&[g, g, g]);
                }
            }
        }
    }
    // The length is exactly w * h * 3 by construction.
    RgbImage::from_raw(h.width_px, h.height_px, out).unwrap_or_default()
}

/// Readings of one mark within one capture.
#[derive(Debug, Clone)]
struct MarkReadings {
    payload: MarkPayload,
    payload_bytes: Vec<u8>,
    poses: Vec<Pose>,
    fit_covariances: Vec<Cov6>,
    reprojection_px: f64,
}

/// The capture being accumulated.
#[derive(Debug, Clone)]
struct PendingCapture {
    capture_id: u64,
    robot_from_camera: Pose,
    last_seq: u64,
    marks: BTreeMap<(String, u8), MarkReadings>,
}

/// What the process has done, for logs and tests.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PerceptionStats {
    pub frames: u64,
    pub frames_refused: u64,
    pub marks_read: u64,
    pub observations: u64,
    pub estimates: u64,
    pub fusion_refused: u64,
    pub commands: u64,
}

/// The running process: its ports, readers and the fusion state.
pub struct PerceptionNode {
    setup: PerceptionSetup,
    _bus: CellBus,
    frames: Subscriber<ipc::Service, [u8], CameraFrameHeader>,
    commands: Subscriber<ipc::Service, PerceptionCommand, ()>,
    marks: Publisher<ipc::Service, shm_schema::MarkObservation, ()>,
    objects: Publisher<ipc::Service, ObjectEstimate, ()>,
    reports: Publisher<ipc::Service, FrameReport, ()>,
    heartbeat: Publisher<ipc::Service, Heartbeat, ()>,
    readers: Vec<(u64, MarkReader)>,
    fuser: ObjectFuser,
    pending: Option<PendingCapture>,
    views: u32,
    seq: u64,
    last_heartbeat: Option<Instant>,
    stats: PerceptionStats,
}

impl std::fmt::Debug for PerceptionNode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PerceptionNode")
            .field("instance", &self.setup.instance)
            .field("stats", &self.stats)
            .finish()
    }
}

impl PerceptionNode {
    /// Opens every port of the process.
    pub fn open(setup: PerceptionSetup) -> anyhow::Result<Self> {
        let bus = CellBus::open(&setup.instance, "perception")?;
        let fuser = ObjectFuser::new(setup.reliability.fusion)?;
        Ok(Self {
            frames: bus.frame_subscriber()?,
            commands: bus.subscriber(&catalogue::PERCEPTION_COMMANDS)?,
            marks: bus.publisher(&catalogue::MARK_OBSERVATIONS)?,
            objects: bus.publisher(&catalogue::OBJECT_ESTIMATES)?,
            reports: bus.publisher(&catalogue::FRAME_REPORTS)?,
            heartbeat: bus.publisher(&catalogue::PERCEPTION_HEARTBEAT)?,
            _bus: bus,
            readers: Vec::new(),
            fuser,
            pending: None,
            views: 0,
            seq: 0,
            last_heartbeat: None,
            setup,
            stats: PerceptionStats::default(),
        })
    }

    pub fn stats(&self) -> PerceptionStats {
        self.stats
    }

    fn stamp(&mut self) -> Stamp {
        self.seq += 1;
        Stamp {
            tov_ns: shm_schema::time::monotonic_ns(),
            seq: self.seq,
        }
    }

    /// Beats when the last beat is a period old.
    fn beat_if_due(&mut self) -> anyhow::Result<()> {
        if self
            .last_heartbeat
            .is_none_or(|t| t.elapsed() >= HEARTBEAT_PERIOD)
        {
            self.last_heartbeat = Some(Instant::now());
            let stamp = self.stamp();
            self.heartbeat.send_copy(Heartbeat {
                stamp,
                role: ProcessRole::Perception as u32,
                pid: std::process::id(),
                schema_fingerprint: shm_schema::SCHEMA_FINGERPRINT,
            })?;
        }
        Ok(())
    }

    /// Handles everything waiting: heartbeat, commands, frames. Returns the frames handled.
    pub fn spin_once(&mut self) -> anyhow::Result<usize> {
        self.beat_if_due()?;
        while let Some(cmd) = self.commands.receive()? {
            self.stats.commands += 1;
            match PerceptionCommandKind::from_raw(cmd.kind) {
                Some(PerceptionCommandKind::Reset) => {
                    self.fuser.clear();
                    self.pending = None;
                }
                Some(PerceptionCommandKind::Forget) => self.fuser.remove(cmd.object_name.as_str()),
                None => {
                    tracing::warn!("perception command kind {} is not known: ignored", cmd.kind)
                }
            }
        }
        let mut handled = 0;
        while let Some(sample) = self.frames.receive()? {
            // Between frames too: a burst of frames is no silence (the supervisor tells a
            // hung perception by its heartbeat).
            self.beat_if_due()?;
            handled += 1;
            let header = *sample.user_header();
            match validate_frame(&header, sample.payload().len(), &self.setup.camera) {
                Ok(meta) => {
                    let img = to_rgb(&meta, &header, sample.payload());
                    drop(sample);
                    self.on_frame(&meta, &img)?;
                }
                Err(e) => {
                    self.stats.frames_refused += 1;
                    tracing::warn!("frame {} refused: {e}", header.stamp.seq);
                }
            }
        }
        Ok(handled)
    }

    /// Runs until `stop` is set.
    pub fn run(&mut self, stop: &std::sync::atomic::AtomicBool) -> anyhow::Result<()> {
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            if self.spin_once()? == 0 {
                std::thread::sleep(Duration::from_micros(500));
            }
        }
        Ok(())
    }

    fn reader_for(&mut self, zoom: f64) -> &MarkReader {
        let key = zoom.to_bits();
        if let Some(i) = self.readers.iter().position(|(k, _)| *k == key) {
            return &self.readers[i].1;
        }
        if self.readers.len() >= MAX_READERS {
            self.readers.remove(0);
        }
        let mut cam = self.setup.camera;
        cam.fx_px *= zoom;
        cam.fy_px *= zoom;
        self.readers
            .push((key, MarkReader::new(cam, self.setup.reader)));
        &self.readers[self.readers.len() - 1].1
    }

    fn on_frame(&mut self, meta: &FrameMeta, img: &RgbImage) -> anyhow::Result<()> {
        self.stats.frames += 1;
        // A new capture closes an unfinished one (its last frames were lost).
        if self
            .pending
            .as_ref()
            .is_some_and(|p| p.capture_id != meta.capture_id)
        {
            self.finish_capture()?;
        }
        let t0 = Instant::now();
        let result = self.reader_for(meta.zoom).read(img);
        let read_ns = t0.elapsed().as_nanos() as u64;
        let mut report = FrameReport {
            capture_id: meta.capture_id,
            frame_seq: meta.seq,
            frame_index: meta.frame_index,
            frames_in_capture: meta.frames_in_capture,
            read_ns,
            qr_ns: result.qr_time.as_nanos() as u64,
            robot_from_camera: crate::reliability::fuser::to_shm_pose(&meta.robot_from_camera),
            zoom: meta.zoom,
            ..FrameReport::default()
        };
        let mut sightings = Vec::with_capacity(result.marks.len() + result.rejected.len());
        let pending = self.pending.get_or_insert_with(|| PendingCapture {
            capture_id: meta.capture_id,
            robot_from_camera: meta.robot_from_camera,
            last_seq: meta.seq,
            marks: BTreeMap::new(),
        });
        pending.last_seq = meta.seq;
        for m in &result.marks {
            self.stats.marks_read += 1;
            let robot_from_mark = meta.robot_from_camera * m.camera_from_mark;
            sightings.push(MarkSighting {
                read: 1,
                mark_index: u32::from(m.payload.mark_index),
                object_name: Name::truncated(&m.payload.name),
                centre_px: centre(&m.corners_px),
                size_px: max_side(&m.corners_px),
                robot_from_mark: crate::reliability::fuser::to_shm_pose(&robot_from_mark),
                reason: Reason::EMPTY,
            });
            let key = (m.payload.name.clone(), m.payload.mark_index);
            let entry = match pending.marks.get_mut(&key) {
                Some(e) => e,
                None => {
                    let bytes = m.payload.encode().unwrap_or_default();
                    pending.marks.entry(key).or_insert(MarkReadings {
                        payload: m.payload.clone(),
                        payload_bytes: bytes,
                        poses: Vec::new(),
                        fit_covariances: Vec::new(),
                        reprojection_px: 0.0,
                    })
                }
            };
            entry.poses.push(m.camera_from_mark);
            entry.fit_covariances.push(from_reader_order(&m.covariance));
            entry.reprojection_px = entry.reprojection_px.max(m.reprojection_rms_px);
        }
        for r in &result.rejected {
            sightings.push(MarkSighting {
                read: 0,
                centre_px: r.centre_px,
                size_px: max_side(&r.corners_px),
                reason: Reason::truncated(&r.reason.to_string()),
                ..MarkSighting::default()
            });
        }
        report.truncated = u32::from(sightings.len() > MAX_SIGHTINGS);
        report.sightings_len = sightings.len().min(MAX_SIGHTINGS) as u32;
        for (slot, s) in report.sightings.iter_mut().zip(sightings) {
            *slot = s;
        }
        if meta.frame_index + 1 >= meta.frames_in_capture {
            self.finish_capture()?;
        }
        report.stamp = self.stamp();
        self.reports.send_copy(report)?;
        Ok(())
    }

    /// Averages, propagates, publishes and fuses every mark of the pending capture.
    fn finish_capture(&mut self) -> anyhow::Result<()> {
        let Some(capture) = self.pending.take() else {
            return Ok(());
        };
        let view = self.views;
        self.views = self.views.wrapping_add(1);
        let camera = CameraAtExposure::exact(capture.robot_from_camera);
        for ((name, mark_index), readings) in capture.marks {
            let averaged = match average_poses(&readings.poses) {
                Ok(a) => a,
                Err(e) => {
                    tracing::warn!("{name} mark {mark_index}: readings not averaged: {e}");
                    continue;
                }
            };
            let n = readings.fit_covariances.len() as f64;
            let fit = readings
                .fit_covariances
                .iter()
                .fold(Cov6::zeros(), |a, c| a + c)
                / n;
            let measurement = MarkMeasurement {
                mark_index: u32::from(mark_index),
                view_index: view,
                camera_from_mark: averaged.pose,
                frames: averaged.samples as u32,
                mark_size_m: readings.payload.size_m,
                object_from_mark: readings.payload.object_from_mark,
                scatter_of_mean: (averaged.samples >= 3).then_some(averaged.covariance_of_mean),
                fit_covariance: self
                    .setup
                    .reliability
                    .use_fit_shape
                    .then_some(fit / averaged.samples as f64),
            };
            let propagated = propagate_mark(&self.setup.maps, &camera, &measurement);
            let stamp = self.stamp();
            let mut payload = [0u8; MAX_PAYLOAD_BYTES];
            let len = readings.payload_bytes.len().min(MAX_PAYLOAD_BYTES);
            payload[..len].copy_from_slice(&readings.payload_bytes[..len]);
            self.marks.send_copy(shm_schema::MarkObservation {
                stamp,
                frame_seq: capture.last_seq,
                object_name: Name::truncated(&name),
                mark_index: u32::from(mark_index),
                samples: averaged.samples as u32,
                camera_from_mark: crate::reliability::fuser::to_shm_pose(&averaged.pose),
                robot_from_mark: crate::reliability::fuser::to_shm_pose(
                    &propagated.robot_from_mark.pose,
                ),
                covariance: crate::reliability::propagation::to_row_major(
                    &propagated.robot_from_mark.covariance,
                ),
                reprojection_error_px: readings.reprojection_px,
                payload_len: len as u32,
                payload,
            })?;
            self.stats.observations += 1;
            match self.fuser.add(&name, propagated.observation) {
                Ok(Ok(fused)) => {
                    let stamp = self.stamp();
                    let estimate =
                        to_object_estimate(&name, stamp, &fused, self.fuser.observations(&name));
                    self.objects.send_copy(estimate)?;
                    self.stats.estimates += 1;
                }
                Ok(Err(e)) => {
                    self.stats.fusion_refused += 1;
                    tracing::info!("{name}: no estimate yet: {e}");
                }
                Err(e) => {
                    self.stats.fusion_refused += 1;
                    tracing::warn!("{name}: observation not added: {e}");
                }
            }
        }
        Ok(())
    }
}

fn centre(c: &[[f64; 2]; 4]) -> [f64; 2] {
    let (x, y) = c
        .iter()
        .fold((0.0, 0.0), |(x, y), p| (x + p[0] / 4.0, y + p[1] / 4.0));
    [x, y]
}

/// The longest side of a mark's image (px): the least foreshortened one, so that the depth
/// a mark's size gives is not twice too far for a mark seen 60° off head-on.
fn max_side(c: &[[f64; 2]; 4]) -> f64 {
    (0..4)
        .map(|i| {
            let (a, b) = (c[i], c[(i + 1) % 4]);
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
        })
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_marks_size_is_its_least_foreshortened_side() {
        // A 40 px mark seen 60° off head-on about its vertical axis: 20 px wide, 40 px tall
        // (slightly tapered by perspective).
        let corners = [
            [100.0, 100.0],
            [120.0, 101.0],
            [120.0, 139.0],
            [100.0, 140.0],
        ];
        assert!((max_side(&corners) - 40.0).abs() < 1e-9);
    }

    fn header(camera: &Camera) -> CameraFrameHeader {
        CameraFrameHeader {
            width_px: camera.width_px,
            height_px: camera.height_px,
            stride_bytes: camera.width_px * 3,
            pixel_format: PixelFormat::Rgb8 as u32,
            zoom: 1.0,
            frames_in_capture: 1,
            robot_from_camera: shm_schema::Pose::IDENTITY,
            ..CameraFrameHeader::default()
        }
    }

    #[test]
    fn frame_headers_from_another_process_are_checked_field_by_field() {
        let camera = Camera::pinhole(64, 48, 60.0);
        let bytes = 64 * 48 * 3;
        assert!(validate_frame(&header(&camera), bytes, &camera).is_ok());
        let mut h = header(&camera);
        h.width_px = 65;
        assert!(matches!(
            validate_frame(&h, bytes, &camera),
            Err(FrameError::Size(..))
        ));
        let mut h = header(&camera);
        h.pixel_format = 9;
        assert_eq!(
            validate_frame(&h, bytes, &camera).unwrap_err(),
            FrameError::PixelFormat(9)
        );
        let mut h = header(&camera);
        h.stride_bytes = 10;
        assert!(matches!(
            validate_frame(&h, bytes, &camera),
            Err(FrameError::Stride { .. })
        ));
        assert!(matches!(
            validate_frame(&header(&camera), bytes - 1, &camera),
            Err(FrameError::Short { .. })
        ));
        let mut h = header(&camera);
        h.robot_from_camera.rotation_xyzw = [0.0, 0.0, 0.0, 3.0];
        assert_eq!(
            validate_frame(&h, bytes, &camera).unwrap_err(),
            FrameError::CameraPose
        );
        let mut h = header(&camera);
        h.zoom = f64::NAN;
        assert!(matches!(
            validate_frame(&h, bytes, &camera),
            Err(FrameError::Zoom(_))
        ));
        let mut h = header(&camera);
        h.frame_index = 3;
        h.frames_in_capture = 2;
        assert!(matches!(
            validate_frame(&h, bytes, &camera),
            Err(FrameError::CaptureIndex { .. })
        ));
    }

    #[test]
    fn grey_frames_are_expanded_with_their_stride() {
        let camera = Camera::pinhole(4, 2, 10.0);
        let mut h = header(&camera);
        h.pixel_format = PixelFormat::Gray8 as u32;
        h.stride_bytes = 6;
        let pixels = [1u8, 2, 3, 4, 0, 0, 5, 6, 7, 8, 0, 0];
        let meta = validate_frame(&h, pixels.len(), &camera).unwrap();
        let img = to_rgb(&meta, &h, &pixels);
        assert_eq!(img.get_pixel(3, 1).0, [8, 8, 8]);
        assert_eq!(img.get_pixel(0, 0).0, [1, 1, 1]);
    }
}
