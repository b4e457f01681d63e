//! The mark reader: one image in, every mark's pose and payload out — or, for each mark
//! that was seen but not accepted, the reason. A mark is accepted only when its band edges
//! fit the model tightly all round, the orientation hole is unambiguous, the planar
//! ambiguity is resolved, the code decodes, the payload passes its CRC and validation, and
//! the payload's geometry (size, surface) agrees with the fit.

use crate::camera::Camera;
use crate::detect::{Candidate, find_candidates};
use crate::geometry::Pose;
use crate::mark::{EdgeSample, HOLE_CENTRE, edge_samples};
use crate::payload::{MarkPayload, PayloadError};
use crate::pose::{
    ANTI_MAGENTA, Channel, Fit, homography, poses_from_homography, project_mark, refine,
    refine_rounds,
};
use crate::qr;
use image::RgbImage;
use nalgebra::Translation3;

/// Tunables of the reader (defaults are what the benchmark uses).
#[derive(Debug, Clone, Copy)]
pub struct ReaderConfig {
    /// Smallest magenta component considered, in half-resolution pixels.
    pub min_component_px: usize,
    /// Largest accepted RMS edge residual, pixels.
    pub max_rms_px: f64,
    /// Smallest accepted fraction of band edge samples found and fitting.
    pub min_inlier_fraction: f64,
    /// The second planar solution must fit this much worse (RMS ratio) unless both agree.
    pub ambiguity_ratio: f64,
    /// Edge samples per band side (8 sides).
    pub edge_samples_per_side: usize,
    /// Smallest edge gradient, grey levels per pixel.
    pub min_edge_contrast: f64,
}

impl Default for ReaderConfig {
    fn default() -> Self {
        ReaderConfig {
            min_component_px: 40,
            max_rms_px: 0.8,
            min_inlier_fraction: 0.85,
            ambiguity_ratio: 1.5,
            edge_samples_per_side: 8,
            min_edge_contrast: 5.0,
        }
    }
}

/// Which planar solution was kept and why.
#[derive(Debug, Clone)]
pub struct Choice {
    /// The other solution (units: metres), if it converged.
    pub alternative: Option<Pose>,
    pub alternative_rms_px: Option<f64>,
    pub reason: String,
}

/// An accepted mark.
#[derive(Debug, Clone)]
pub struct MarkObservation {
    pub payload: MarkPayload,
    /// Pose of the mark in the camera frame (metres).
    pub camera_from_mark: Pose,
    /// Outer band corners in pixels: mark (−S/2, +S/2) [top-left, with the hole], (+,+), (+,−), (−,−).
    pub corners_px: [[f64; 2]; 4],
    /// RMS edge reprojection error, pixels.
    pub reprojection_rms_px: f64,
    pub edge_inlier_fraction: f64,
    /// First-order 6x6 covariance of `camera_from_mark` from the edge fit: order
    /// (ω_x, ω_y, ω_z, t_x, t_y, t_z), left perturbation in the camera frame
    /// (R = exp(ω)·R̂, t = t̂ + τ), rad² and m². Optimistic (it knows only the edge noise);
    /// the StdDev maps are the calibrated measure.
    pub covariance: nalgebra::Matrix6<f64>,
    /// Curvature used (S / radius; 0 = flat).
    pub kappa: f64,
    pub qr_version: u8,
    pub px_per_module: f64,
    pub choice: Choice,
}

/// Why a seen mark was not accepted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RejectReason {
    #[error("magenta region is not a mark band (fill ratio {0:.2})")]
    NotABand(f64),
    #[error("orientation hole not found or ambiguous (corner scores {0:?})")]
    OrientationUnclear([f64; 4]),
    #[error("no pose from the coarse corners")]
    NoInitialPose,
    #[error(
        "band edges not found all round (fraction {inlier_fraction:.2}, rms {rms_px:.2} px): occluded, out of view or blurred"
    )]
    EdgesNotFound { inlier_fraction: f64, rms_px: f64 },
    #[error("band edges fit poorly (rms {0:.2} px)")]
    PoorFit(f64),
    #[error("pose ambiguous: both planar solutions fit (rms {best:.3} vs {other:.3} px)")]
    Ambiguous { best: f64, other: f64 },
    #[error("QR code unreadable: {0}")]
    Qr(#[from] qr::QrError),
    #[error("payload rejected: {0}")]
    Payload(#[from] PayloadError),
    #[error("payload geometry disagrees with the image: {0}")]
    Geometry(String),
}

/// A seen but rejected mark.
#[derive(Debug, Clone)]
pub struct Rejection {
    pub centre_px: [f64; 2],
    pub corners_px: [[f64; 2]; 4],
    pub reason: RejectReason,
}

/// All marks of one frame.
#[derive(Debug, Clone, Default)]
pub struct FrameResult {
    pub marks: Vec<MarkObservation>,
    pub rejected: Vec<Rejection>,
    /// Wall time spent decoding QR codes (part of the reading time; the paper reports it
    /// apart).
    pub qr_time: std::time::Duration,
}

/// The reader.
#[derive(Debug, Clone)]
pub struct MarkReader {
    pub camera: Camera,
    pub config: ReaderConfig,
    samples: Vec<EdgeSample>,
}

/// The classic planar-ambiguity partner of a pose: the mark normal reflected about the line
/// of sight through the mark's origin, same position.
fn mirror_about_line_of_sight(pose: &Pose) -> Pose {
    let n = pose.rotation * nalgebra::Vector3::z();
    let v = pose.translation.vector.normalize();
    let n_b = v * (2.0 * n.dot(&v)) - n;
    let r = crate::geometry::rotation_between(&n, &n_b);
    Pose::from_parts(
        pose.translation,
        nalgebra::UnitQuaternion::from_rotation_matrix(&r) * pose.rotation,
    )
}

fn better(a: &Fit, b: &Fit) -> bool {
    // More of the band found wins by a clear margin; otherwise the tighter fit.
    if (a.inlier_fraction - b.inlier_fraction).abs() > 0.05 {
        return a.inlier_fraction > b.inlier_fraction;
    }
    a.rms_px < b.rms_px
}

impl MarkReader {
    pub fn new(camera: Camera, config: ReaderConfig) -> Self {
        let samples = edge_samples(config.edge_samples_per_side);
        MarkReader {
            camera,
            config,
            samples,
        }
    }

    /// Read every mark in an image. The image must match the camera's size (otherwise the
    /// result is empty; `cli::read_image_file` turns that into an error).
    pub fn read(&self, img: &RgbImage) -> FrameResult {
        let mut res = FrameResult::default();
        if img.width() != self.camera.width_px
            || img.height() != self.camera.height_px
            || img.width() < 16
            || img.height() < 16
        {
            return res;
        }
        for cand in find_candidates(img, self.config.min_component_px) {
            let corners = cand.quad.map(|p| [p.x, p.y]);
            match self.read_candidate(img, &cand, &mut res.qr_time) {
                Ok(obs) => res.marks.push(obs),
                Err(reason) => res.rejected.push(Rejection {
                    centre_px: [cand.centre.x, cand.centre.y],
                    corners_px: corners,
                    reason,
                }),
            }
        }
        res
    }

    /// Which corner of the band (0 TL, 1 TR, 2 BR, 3 BL in the fit's mark frame) holds the
    /// orientation hole, measured on the anti-magenta channel with a refined pose.
    fn hole_corner(&self, ch: &Channel, fit: &Fit) -> Result<usize, RejectReason> {
        let cam = &self.camera;
        let avg = |pts: &[(f64, f64)], d: f64| -> Option<f64> {
            let mut acc = 0.0;
            let mut n = 0.0;
            for &(u, v) in pts {
                for (du, dv) in [(0.0, 0.0), (d, 0.0), (-d, 0.0), (0.0, d), (0.0, -d)] {
                    let p = project_mark(cam, &fit.pose, u + du, v + dv, fit.kappa)?;
                    acc += ch.sample(p.x, p.y)?;
                    n += 1.0;
                }
            }
            Some(acc / n)
        };
        let g = 0.5 * (crate::mark::QR_HALF + crate::mark::INNER);
        let b = 0.5 * (crate::mark::OUTER + crate::mark::INNER);
        let unclear = |s| RejectReason::OrientationUnclear(s);
        let white = avg(&[(0.0, g), (0.0, -g), (g, 0.0), (-g, 0.0)], 0.005)
            .ok_or(unclear([f64::NAN; 4]))?;
        let band =
            avg(&[(0.0, b), (0.0, -b), (b, 0.0), (-b, 0.0)], 0.01).ok_or(unclear([f64::NAN; 4]))?;
        if white - band < 20.0 {
            return Err(unclear([f64::NAN; 4]));
        }
        let mut scores = [0.0; 4];
        for (j, (su, sv)) in [(-1.0, 1.0), (1.0, 1.0), (1.0, -1.0), (-1.0, -1.0)]
            .iter()
            .enumerate()
        {
            let v =
                avg(&[(su * HOLE_CENTRE, sv * HOLE_CENTRE)], 0.01).ok_or(unclear([f64::NAN; 4]))?;
            scores[j] = (v - band) / (white - band);
        }
        let mut idx = [0usize, 1, 2, 3];
        idx.sort_by(|a, b| {
            scores[*b]
                .partial_cmp(&scores[*a])
                .unwrap_or(std::cmp::Ordering::Equal)
        });
        if scores[idx[0]] < 0.55 || scores[idx[1]] > 0.45 || scores[idx[0]] - scores[idx[1]] < 0.35
        {
            return Err(unclear(scores));
        }
        Ok(idx[0])
    }

    fn read_candidate(
        &self,
        img: &RgbImage,
        cand: &Candidate,
        qr_time: &mut std::time::Duration,
    ) -> Result<MarkObservation, RejectReason> {
        if !(0.12..=0.75).contains(&cand.fill_ratio) {
            return Err(RejectReason::NotABand(cand.fill_ratio));
        }
        let quad = cand.quad;
        let cam = &self.camera;
        let src = [(-0.5, 0.5), (0.5, 0.5), (0.5, -0.5), (-0.5, -0.5)];
        let dst = quad.map(|p| cam.undistort_px(p.x, p.y));
        let h = homography(&src, &dst).ok_or(RejectReason::NoInitialPose)?;
        let [pa, pb] = poses_from_homography(&h).ok_or(RejectReason::NoInitialPose)?;
        let side_px = (0..4)
            .map(|i| (quad[i] - quad[(i + 1) % 4]).norm())
            .fold(f64::INFINITY, f64::min);
        let range = (0.05 * side_px).clamp(2.0, 8.0);
        let g = Channel {
            data: img.as_raw(),
            width: img.width() as usize,
            height: img.height() as usize,
            channel: 1,
        };
        let e = Channel {
            channel: ANTI_MAGENTA,
            ..g
        };
        let c = &self.config;
        let t0 = std::time::Instant::now();
        let fa = refine(
            &e,
            cam,
            &pa,
            0.0,
            false,
            &self.samples,
            range,
            c.min_edge_contrast,
        );
        // Near a frontal view both homography solutions coincide: refine the second only
        // when it is a distinct start.
        let distinct = (pa.rotation.inverse() * pb.rotation).angle() > 1f64.to_radians();
        let fb = if distinct {
            refine(
                &e,
                cam,
                &pb,
                0.0,
                false,
                &self.samples,
                range,
                c.min_edge_contrast,
            )
        } else {
            None
        };
        let good = |f: &Fit| f.inlier_fraction >= c.min_inlier_fraction && f.rms_px <= c.max_rms_px;
        let mut fits: Vec<Fit> = [fa, fb].into_iter().flatten().collect();
        if fits.is_empty() {
            return Err(RejectReason::NoInitialPose);
        }
        fits.sort_by(|a, b| {
            if better(a, b) {
                std::cmp::Ordering::Less
            } else {
                std::cmp::Ordering::Greater
            }
        });
        {
            tracing::debug!("planar refines {:?}", t0.elapsed());
            for f in &fits {
                tracing::debug!(
                    "planar fit: t {:?} rms {:.3} inl {:.2} contrast {:.1} view {:.1}",
                    f.pose.translation.vector,
                    f.rms_px,
                    f.inlier_fraction,
                    f.mean_contrast,
                    crate::geometry::view_angle(&f.pose).to_degrees()
                );
            }
            tracing::debug!(
                "init A {:?} view {:.1}; B view {:.1}",
                pa.translation.vector,
                crate::geometry::view_angle(&pa).to_degrees(),
                crate::geometry::view_angle(&pb).to_degrees()
            );
        }
        // If no planar fit is good, or the best one shows no clear orientation hole (a
        // wrapped mark fitted as flat misplaces its corners), fit the cylinder-wrapped model
        // (curvature free). The cylinder axis is the mark's y axis, so try both in-plane axis
        // assignments.
        let planar_hole = if fits.iter().any(good) {
            self.hole_corner(&e, &fits[0]).ok()
        } else {
            None
        };
        if planar_hole.is_none() {
            // The four outer corners of a wrapped mark are coplanar, at (±a, ±0.5, z0) with
            // a = sin(k/2)/k, z0 = -(1 - cos(k/2))/k: a homography per curvature hypothesis
            // gives a close start for each axis assignment.
            let mut extra: Vec<Fit> = Vec::new();
            let worth_it = fits.iter().any(|f| f.inlier_fraction >= 0.15);
            'hyp: for k0 in [1.4f64, 0.7, 2.1] {
                if !worth_it {
                    break;
                }
                for shift in [0usize, 1] {
                    let q: [(f64, f64); 4] = [0, 1, 2, 3].map(|i| dst[(i + shift) % 4]);
                    let a = (k0 / 2.0).sin() / k0;
                    let z0 = -(1.0 - (k0 / 2.0).cos()) / k0;
                    let src_c = [(-a, 0.5), (a, 0.5), (a, -0.5), (-a, -0.5)];
                    let Some(hc) = homography(&src_c, &q) else {
                        continue;
                    };
                    let Some(sols) = poses_from_homography(&hc) else {
                        continue;
                    };
                    for sol in sols {
                        let p0 = sol * Pose::translation(0.0, 0.0, -z0);
                        if let Some(fc) = refine(
                            &e,
                            cam,
                            &p0,
                            k0,
                            true,
                            &self.samples,
                            range,
                            c.min_edge_contrast,
                        ) {
                            let done = good(&fc);
                            extra.push(fc);
                            if done {
                                break 'hyp;
                            }
                        }
                    }
                }
            }
            fits.extend(extra);
        }
        fits.sort_by(|a, b| {
            if better(a, b) {
                std::cmp::Ordering::Less
            } else {
                std::cmp::Ordering::Greater
            }
        });
        // Turn the mark frame so the orientation hole is at the top-left corner (a wrapped
        // mark may only turn by 180 degrees: its y axis is the cylinder axis).
        let j = match planar_hole {
            Some(j) => j,
            None => self.hole_corner(&e, &fits[0])?,
        };
        if fits[0].kappa.abs() > 0.05 && j % 2 == 1 {
            return Err(RejectReason::Geometry(
                "orientation hole says the cylinder axis is the mark's x axis".into(),
            ));
        }
        let alpha = [0.0, 270.0, 180.0, 90.0][j] * std::f64::consts::PI / 180.0;
        let turn = Pose::rotation(nalgebra::Vector3::z() * alpha);
        for f in fits.iter_mut() {
            f.pose *= turn;
        }
        let best = fits[0].clone();
        if best.inlier_fraction < c.min_inlier_fraction {
            return Err(RejectReason::EdgesNotFound {
                inlier_fraction: best.inlier_fraction,
                rms_px: best.rms_px,
            });
        }
        tracing::debug!("before qr {:?} ({} fits)", t0.elapsed(), fits.len());
        let t_qr = std::time::Instant::now();
        let read = qr::read(g, cam, &best.pose, best.kappa);
        *qr_time += t_qr.elapsed();
        tracing::debug!("after qr {:?}", t0.elapsed());
        let read = read?;
        let payload = MarkPayload::decode(&read.bytes)?;
        // The payload's surface fixes the curvature: refit with it and check the geometry.
        let kappa_p = payload.surface.curvature_per_side(payload.size_m);
        let mut fit = best.clone();
        if (kappa_p - best.kappa).abs() > 1e-9 {
            fit = refine(
                &e,
                cam,
                &best.pose,
                kappa_p,
                false,
                &self.samples,
                3.0,
                c.min_edge_contrast,
            )
            .ok_or(RejectReason::Geometry(format!(
                "no fit with the payload's curvature {kappa_p:.3} (image suggested {:.3})",
                best.kappa
            )))?;
        }
        if fit.inlier_fraction < c.min_inlier_fraction {
            return Err(RejectReason::EdgesNotFound {
                inlier_fraction: fit.inlier_fraction,
                rms_px: fit.rms_px,
            });
        }
        if fit.rms_px > c.max_rms_px {
            return Err(if (kappa_p - best.kappa).abs() > 0.3 {
                RejectReason::Geometry(format!(
                    "payload curvature {kappa_p:.3} vs fitted {:.3} (rms {:.2} px)",
                    best.kappa, fit.rms_px
                ))
            } else {
                RejectReason::PoorFit(fit.rms_px)
            });
        }
        // The planar ambiguity, judged with the payload's own surface model: start from the
        // fit mirrored about the line of sight; if that converges to a distinct pose that fits
        // nearly as well, refuse rather than guess.
        let mirrored = mirror_about_line_of_sight(&fit.pose);
        // For a flat mark the homography's second solution, already refined, is that partner.
        let planar_partner = if kappa_p == 0.0 && best.kappa == 0.0 {
            fits.iter()
                .skip(1)
                .find(|f| {
                    f.kappa == 0.0
                        && (f.pose.rotation.inverse() * fit.pose.rotation).angle()
                            > 3f64.to_radians()
                })
                .cloned()
        } else {
            None
        };
        let other = if planar_partner.is_some() {
            planar_partner
        } else if (mirrored.rotation.inverse() * fit.pose.rotation).angle() > 1f64.to_radians() {
            // Three rounds: the partner starts close to its own minimum if it has one.
            refine_rounds(
                &e,
                cam,
                &mirrored,
                kappa_p,
                false,
                &self.samples,
                range,
                c.min_edge_contrast,
                3,
            )
            .filter(|o| (o.pose.rotation.inverse() * fit.pose.rotation).angle() > 3f64.to_radians())
        } else {
            None
        };
        let reason = match &other {
            Some(o)
                if o.inlier_fraction >= c.min_inlier_fraction
                    && o.rms_px < c.ambiguity_ratio * fit.rms_px =>
            {
                return Err(RejectReason::Ambiguous {
                    best: fit.rms_px,
                    other: o.rms_px,
                });
            }
            Some(o) => format!(
                "kept the solution with {:.0}% of edges at rms {:.3} px; the mirrored one had {:.0}% at {:.3} px",
                fit.inlier_fraction * 100.0,
                fit.rms_px,
                o.inlier_fraction * 100.0,
                o.rms_px
            ),
            None if (mirrored.rotation.inverse() * fit.pose.rotation).angle()
                <= 1f64.to_radians() =>
            {
                "near-frontal view: the two planar solutions coincide".to_string()
            }
            None => "the mirrored solution converged back to this one (or not at all)".to_string(),
        };
        let scale = |p: &Pose| {
            Pose::from_parts(
                Translation3::from(p.translation.vector * payload.size_m),
                p.rotation,
            )
        };
        let corners_px = [(-0.5, 0.5), (0.5, 0.5), (0.5, -0.5), (-0.5, -0.5)].map(|(u, v)| {
            project_mark(cam, &fit.pose, u, v, fit.kappa)
                .map(|p| [p.x, p.y])
                .unwrap_or([f64::NAN; 2])
        });
        Ok(MarkObservation {
            camera_from_mark: scale(&fit.pose),
            corners_px,
            reprojection_rms_px: fit.rms_px,
            edge_inlier_fraction: fit.inlier_fraction,
            covariance: {
                let mut c = fit.covariance;
                let s = payload.size_m;
                for a in 0..6 {
                    for b in 0..6 {
                        let fa = if a >= 3 { s } else { 1.0 };
                        let fb = if b >= 3 { s } else { 1.0 };
                        c[(a, b)] *= fa * fb;
                    }
                }
                c
            },
            kappa: fit.kappa,
            qr_version: read.version,
            px_per_module: read.px_per_module,
            choice: Choice {
                alternative: other.as_ref().map(|o| scale(&o.pose)),
                alternative_rms_px: other.as_ref().map(|o| o.rms_px),
                reason,
            },
            payload,
        })
    }
}
