//! Pose of a mark from its band: homography from the coarse corners, both planar
//! solutions, and model-based Gauss-Newton refinement against sub-pixel edge points of the
//! band (plane or cylinder-wrapped), undistorting through the camera model.
//!
//! All poses here are in units of the mark side S (translation / S): the mark's physical
//! size comes from its payload, after the QR code is read.

use crate::camera::Camera;
use crate::geometry::{Pose, rotation_between};
use crate::mark::{EdgeSample, surface_point};
use nalgebra::{
    Matrix3, Point2, Point3, Rotation3, SMatrix, SVector, Translation3, UnitQuaternion, Vector3,
};

/// A single image channel view over an interleaved RGB buffer.
#[derive(Clone, Copy)]
pub struct Channel<'a> {
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
    pub channel: usize,
}

/// `Channel::channel` value selecting the synthetic "anti-magenta" channel
/// G − (R + B) / 2: low on the band, about 0 on white, black and grey, so the band's edges
/// stand out and the QR modules vanish.
pub const ANTI_MAGENTA: usize = 3;

impl Channel<'_> {
    /// Bilinear sample; `None` outside the image.
    #[inline]
    pub fn sample(&self, x: f64, y: f64) -> Option<f64> {
        if !(x >= 0.0 && y >= 0.0 && x <= (self.width - 1) as f64 && y <= (self.height - 1) as f64)
        {
            return None;
        }
        let x0 = (x as usize).min(self.width - 2);
        let y0 = (y as usize).min(self.height - 2);
        let ax = x - x0 as f64;
        let ay = y - y0 as f64;
        let base = 3 * (y0 * self.width + x0);
        let s = 3 * self.width;
        let d = self.data;
        let at = |i: usize| -> f64 {
            if self.channel == ANTI_MAGENTA {
                d[i + 1] as f64 - 0.5 * (d[i] as f64 + d[i + 2] as f64)
            } else {
                d[i + self.channel] as f64
            }
        };
        let p00 = at(base);
        let p10 = at(base + 3);
        let p01 = at(base + s);
        let p11 = at(base + s + 3);
        Some((p00 * (1.0 - ax) + p10 * ax) * (1.0 - ay) + (p01 * (1.0 - ax) + p11 * ax) * ay)
    }
}

/// Homography (3x3) mapping mark (u, v, 1) to image-plane points, from 4 correspondences.
pub fn homography(src: &[(f64, f64); 4], dst: &[(f64, f64); 4]) -> Option<Matrix3<f64>> {
    let mut a = SMatrix::<f64, 8, 8>::zeros();
    let mut b = SVector::<f64, 8>::zeros();
    for i in 0..4 {
        let (u, v) = src[i];
        let (x, y) = dst[i];
        a.set_row(
            2 * i,
            &nalgebra::RowSVector::<f64, 8>::from_row_slice(&[
                u,
                v,
                1.0,
                0.0,
                0.0,
                0.0,
                -u * x,
                -v * x,
            ]),
        );
        a.set_row(
            2 * i + 1,
            &nalgebra::RowSVector::<f64, 8>::from_row_slice(&[
                0.0,
                0.0,
                0.0,
                u,
                v,
                1.0,
                -u * y,
                -v * y,
            ]),
        );
        b[2 * i] = x;
        b[2 * i + 1] = y;
    }
    let h = a.lu().solve(&b)?;
    if h.iter().any(|v| !v.is_finite()) {
        return None;
    }
    Some(Matrix3::new(
        h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0,
    ))
}

/// Apply a homography.
pub fn apply_h(h: &Matrix3<f64>, u: f64, v: f64) -> (f64, f64) {
    let p = h * Vector3::new(u, v, 1.0);
    (p.x / p.z, p.y / p.z)
}

/// The two planar pose solutions from a homography in normalised image coordinates:
/// the direct decomposition, and its mirror about the line of sight (the classic
/// planar ambiguity).
pub fn poses_from_homography(h: &Matrix3<f64>) -> Option<[Pose; 2]> {
    let h1 = h.column(0).into_owned();
    let h2 = h.column(1).into_owned();
    let h3 = h.column(2).into_owned();
    let mut lambda = 2.0 / (h1.norm() + h2.norm());
    if !lambda.is_finite() {
        return None;
    }
    if h3.z * lambda < 0.0 {
        lambda = -lambda;
    }
    let r1 = h1 * lambda;
    let r2 = h2 * lambda;
    let r3 = r1.cross(&r2);
    let m = Matrix3::from_columns(&[r1, r2, r3]);
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        let mut u2 = u;
        u2.column_mut(2).neg_mut();
        r = u2 * vt;
    }
    let rot_a = Rotation3::from_matrix_unchecked(r);
    let t = h3 * lambda;
    if t.z <= 0.0 {
        return None;
    }
    let a = Pose::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&rot_a),
    );
    let n = rot_a * Vector3::z();
    let v = t.normalize();
    let n_b = v * (2.0 * n.dot(&v)) - n;
    let rot_b = rotation_between(&n, &n_b) * rot_a;
    let b = Pose::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&rot_b),
    );
    Some([a, b])
}

/// Project a mark-surface point (units of S) with a pose in units of S.
#[inline]
pub fn project_mark(cam: &Camera, pose: &Pose, u: f64, v: f64, kappa: f64) -> Option<Point2<f64>> {
    let p = pose * Point3::from(surface_point(u, v, kappa));
    cam.project(&p.coords)
}

/// Result of a refinement.
#[derive(Debug, Clone)]
pub struct Fit {
    /// camera_from_mark with translation in units of S.
    pub pose: Pose,
    /// Curvature S / radius (0 = plane).
    pub kappa: f64,
    /// RMS of inlier edge residuals, pixels.
    pub rms_px: f64,
    /// Fraction of edge samples found and consistent.
    pub inlier_fraction: f64,
    /// Mean edge contrast found (grey levels per pixel).
    pub mean_contrast: f64,
    /// First-order covariance of the 6 pose parameters from the inlier edge residuals:
    /// order (ω_x, ω_y, ω_z, t_x, t_y, t_z), a left perturbation in the camera frame
    /// (R = exp(ω)·R̂, t = t̂ + τ), rotation in rad², translation in (units of S)².
    pub covariance: nalgebra::Matrix6<f64>,
}

fn perturb(pose: &Pose, d: &[f64]) -> Pose {
    let w = Vector3::new(d[0], d[1], d[2]);
    let rot = UnitQuaternion::from_scaled_axis(w) * pose.rotation;
    let t = pose.translation.vector + Vector3::new(d[3], d[4], d[5]);
    Pose::from_parts(Translation3::from(t), rot)
}

/// One edge observation: the measured edge point and the image normal there.
struct EdgeObs {
    sample: EdgeSample,
    edge: Point2<f64>,
    normal: nalgebra::Vector2<f64>,
    contrast: f64,
}

/// Search for the band edge along the projected normal of each sample.
fn search_edges(
    img: &Channel,
    cam: &Camera,
    pose: &Pose,
    kappa: f64,
    samples: &[EdgeSample],
    range_px: f64,
    min_contrast: f64,
) -> Vec<Option<EdgeObs>> {
    let step = 0.5;
    let n_steps = (range_px / step).ceil() as i32;
    samples
        .iter()
        .map(|s| {
            let p0 = project_mark(cam, pose, s.u, s.v, kappa)?;
            // Image normal: perpendicular to the projected edge tangent, oriented like the
            // projected surface normal (they differ under strong perspective).
            let eps = 0.005;
            let pn = project_mark(cam, pose, s.u + eps * s.nu, s.v + eps * s.nv, kappa)?;
            let pt = project_mark(cam, pose, s.u - eps * s.nv, s.v + eps * s.nu, kappa)?;
            let t = pt - p0;
            let tl = t.norm();
            if tl < 1e-9 {
                return None;
            }
            let mut m = nalgebra::Vector2::new(-t.y, t.x) / tl;
            if m.dot(&(pn - p0)) < 0.0 {
                m = -m;
            }
            let mut vals = Vec::with_capacity((2 * n_steps + 3) as usize);
            for k in -n_steps - 1..=n_steps + 1 {
                let q = p0 + m * (k as f64 * step);
                vals.push(img.sample(q.x, q.y)?);
            }
            // Derivative (per pixel) at interior points.
            let mut best = (0usize, f64::NEG_INFINITY);
            let mut der = vec![0.0; vals.len()];
            for i in 1..vals.len() - 1 {
                der[i] = (vals[i + 1] - vals[i - 1]) / (2.0 * step);
                if der[i] > best.1 {
                    best = (i, der[i]);
                }
            }
            let (i, dmax) = best;
            if dmax < min_contrast || i == 0 || i >= vals.len() - 1 {
                return None;
            }
            let (a, b, c) = (der[i - 1], der[i], der[i + 1]);
            let denom = a - 2.0 * b + c;
            let off = if denom.abs() > 1e-12 {
                (0.5 * (a - c) / denom).clamp(-0.5, 0.5)
            } else {
                0.0
            };
            if i == 1 || i == vals.len() - 2 {
                return None; // peak at the window border: not bracketed
            }
            let s_px = ((i as f64 + off) - (n_steps + 1) as f64) * step;
            Some(EdgeObs {
                sample: *s,
                edge: p0 + m * s_px,
                normal: m,
                contrast: dmax,
            })
        })
        .collect()
}

fn residuals(cam: &Camera, pose: &Pose, kappa: f64, obs: &[&EdgeObs], out: &mut Vec<f64>) -> bool {
    out.clear();
    for o in obs {
        let Some(p) = project_mark(cam, pose, o.sample.u, o.sample.v, kappa) else {
            return false;
        };
        out.push(o.normal.dot(&(p - o.edge)));
    }
    true
}

/// Refine a pose (and optionally the curvature) against the band edges.
#[allow(clippy::too_many_arguments)]
pub fn refine(
    img: &Channel,
    cam: &Camera,
    init: &Pose,
    kappa0: f64,
    fit_kappa: bool,
    samples: &[EdgeSample],
    search_px: f64,
    min_contrast: f64,
) -> Option<Fit> {
    refine_rounds(
        img,
        cam,
        init,
        kappa0,
        fit_kappa,
        samples,
        search_px,
        min_contrast,
        4,
    )
}

/// [`refine`] with a chosen number of search-and-fit rounds (each halves the search range).
#[allow(clippy::too_many_arguments)]
pub fn refine_rounds(
    img: &Channel,
    cam: &Camera,
    init: &Pose,
    kappa0: f64,
    fit_kappa: bool,
    samples: &[EdgeSample],
    search_px: f64,
    min_contrast: f64,
    rounds: usize,
) -> Option<Fit> {
    let mut pose = *init;
    let mut kappa = kappa0;
    let np = if fit_kappa { 7 } else { 6 };
    let mut range = search_px;
    let mut r = Vec::new();
    let mut r2 = Vec::new();
    let mut last_obs_count = 0;
    for round in 0..rounds {
        let found = search_edges(img, cam, &pose, kappa, samples, range, min_contrast);
        let obs: Vec<&EdgeObs> = found.iter().flatten().collect();
        last_obs_count = obs.len();
        if obs.len() < 12 {
            return None;
        }
        let huber = if round == 0 { range } else { 1.0 };
        for _ in 0..3 {
            if !residuals(cam, &pose, kappa, &obs, &mut r) {
                return None;
            }
            let mut jtj = SMatrix::<f64, 7, 7>::zeros();
            let mut jtr = SVector::<f64, 7>::zeros();
            let h = 1e-6;
            let mut jac = vec![[0.0f64; 7]; obs.len()];
            for k in 0..np {
                let mut d = [0.0; 6];
                let (p2, k2) = if k < 6 {
                    d[k] = h;
                    (perturb(&pose, &d), kappa)
                } else {
                    (pose, kappa + h)
                };
                if !residuals(cam, &p2, k2, &obs, &mut r2) {
                    return None;
                }
                for i in 0..obs.len() {
                    jac[i][k] = (r2[i] - r[i]) / h;
                }
            }
            for i in 0..obs.len() {
                let a = r[i].abs();
                let w = if a <= huber { 1.0 } else { huber / a };
                for a in 0..np {
                    jtr[a] += w * jac[i][a] * r[i];
                    for b in 0..np {
                        jtj[(a, b)] += w * jac[i][a] * jac[i][b];
                    }
                }
            }
            for a in 0..7 {
                if a >= np {
                    jtj[(a, a)] = 1.0;
                    jtr[a] = 0.0;
                }
                jtj[(a, a)] *= 1.0 + 1e-6;
                jtj[(a, a)] += 1e-9;
            }
            let delta = jtj.lu().solve(&(-jtr))?;
            if delta.iter().any(|v| !v.is_finite()) {
                return None;
            }
            let d6: Vec<f64> = delta.iter().take(6).copied().collect();
            pose = perturb(&pose, &d6);
            if fit_kappa {
                kappa = (kappa + delta[6]).clamp(-3.0, 3.0);
            }
            if delta.norm() < 1e-6 {
                break;
            }
        }
        range = (range * 0.5).max(1.5);
    }
    // Final statistics with a fresh search at the smallest range.
    let found = search_edges(img, cam, &pose, kappa, samples, 2.0, min_contrast);
    let obs: Vec<&EdgeObs> = found.iter().flatten().collect();
    let _ = last_obs_count;
    if !residuals(cam, &pose, kappa, &obs, &mut r) {
        return None;
    }
    // Inliers: within 3 robust sigmas (1.4826 x median |r|), but never tighter than 1 px nor
    // looser than 1.5 px, so image noise does not reject good marks and a wrong fit cannot
    // buy itself inliers.
    let mut abs: Vec<f64> = r.iter().map(|v| v.abs()).collect();
    abs.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    let mad_sigma = abs.get(abs.len() / 2).copied().unwrap_or(f64::INFINITY) * 1.4826;
    let gate = (3.0 * mad_sigma).clamp(1.0, 1.5);
    let inliers: Vec<f64> = r.iter().copied().filter(|v| v.abs() < gate).collect();
    let rms = if inliers.is_empty() {
        f64::INFINITY
    } else {
        (inliers.iter().map(|v| v * v).sum::<f64>() / inliers.len() as f64).sqrt()
    };
    let mean_contrast = if obs.is_empty() {
        0.0
    } else {
        obs.iter().map(|o| o.contrast).sum::<f64>() / obs.len() as f64
    };
    // Covariance: rms² (JᵀJ)⁻¹ over the inliers (curvature held fixed).
    let inlier_obs: Vec<&EdgeObs> = obs
        .iter()
        .zip(r.iter())
        .filter(|(_, v)| v.abs() < gate)
        .map(|(o, _)| *o)
        .collect();
    let mut jtj = nalgebra::Matrix6::<f64>::zeros();
    let mut r0 = Vec::new();
    if residuals(cam, &pose, kappa, &inlier_obs, &mut r0) {
        let h = 1e-6;
        let mut cols = Vec::with_capacity(6);
        for k in 0..6 {
            let mut d = [0.0; 6];
            d[k] = h;
            if !residuals(cam, &perturb(&pose, &d), kappa, &inlier_obs, &mut r2) {
                break;
            }
            cols.push(
                r2.iter()
                    .zip(&r0)
                    .map(|(a, b)| (a - b) / h)
                    .collect::<Vec<f64>>(),
            );
        }
        if cols.len() == 6 {
            for a in 0..6 {
                for b in 0..6 {
                    jtj[(a, b)] = cols[a].iter().zip(&cols[b]).map(|(x, y)| x * y).sum();
                }
            }
        }
    }
    let covariance = jtj
        .try_inverse()
        .map(|m| m * rms.min(1.0).powi(2).max(1e-4))
        .unwrap_or(nalgebra::Matrix6::from_diagonal_element(f64::INFINITY));
    Some(Fit {
        pose,
        kappa,
        rms_px: rms,
        inlier_fraction: inliers.len() as f64 / samples.len() as f64,
        mean_contrast,
        covariance,
    })
}
