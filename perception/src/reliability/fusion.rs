//! Fusing an object's pose from all its mark observations (several marks, several views).
//!
//! Each observation is one mark seen from one view, already carried into the robot frame
//! and through the mark-to-object transform: a `robot_from_object` with a 6x6 covariance
//! (see [`super::propagation`] for the convention). Two methods:
//!
//! - [`FusionMethod::Wls`], the paper's Eq. 1: per component of (x, y, z, roll, pitch, yaw),
//!   `q̂ = Σ q_i/σ_i² / Σ 1/σ_i²`, `σ̂² = 1 / Σ 1/σ_i²`, with σ_i the square roots of the
//!   diagonal of the observation covariance in those components, and the angles unwrapped
//!   around the most reliable observation's angle before averaging (so 179° and −179° average
//!   to 180°, not 0°).
//! - [`FusionMethod::Se3`]: the maximum-likelihood pose on SE(3) with the full covariances:
//!   Gauss-Newton on `Σ r_iᵀ Σ_i⁻¹ r_i`, `r_i = X_i ⊟ X` (translation difference and the
//!   rotation vector of `R_i R̂ᵀ`), i.e. an information-weighted mean in the tangent space
//!   iterated to convergence; covariance `(Σ Σ_i⁻¹)⁻¹`. Then a chi-square gate: each
//!   observation is tested against the fusion of the others,
//!   `m² = rᵀ (Σ_i + P_others)⁻¹ r` (6 degrees of freedom); the worst one above the
//!   threshold is rejected and the test repeated. With two observations left that disagree
//!   there is no telling which is wrong: both are rejected and the fusion fails.

use super::propagation::{
    Cov6, covariance_from_rpy, covariance_to_rpy, difference, is_valid_covariance, perturb, rpy,
    symmetrize,
};
use crate::geometry::Pose;
use nalgebra::{Translation3, UnitQuaternion, Vector3, Vector6};
use serde::{Deserialize, Serialize};
use std::f64::consts::{PI, TAU};

/// Most observations fused into one object.
pub const MAX_OBSERVATIONS: usize = 64;
/// χ²(6) quantile at p = 0.999.
pub const CHI2_6DOF_P999: f64 = 22.458;
/// The default gate: χ²(6) at p = 0.999 on covariances inflated 4x (the maps are
/// estimated from a dozen views per cell and with a planar reference mark, so they are
/// themselves uncertain by tens of percent; a 30 mm outlier has m² in the thousands to
/// millions, so the margin costs nothing there).
pub const DEFAULT_GATE_CHI2: f64 = 4.0 * CHI2_6DOF_P999;

/// One observation of an object: one mark from one view, in the robot frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObjectObservation {
    /// Index of the mark on the object (from its payload).
    pub mark_index: u32,
    /// Which view (camera pose) it was seen from.
    pub view_index: u32,
    /// The object pose this mark gives: `robot_from_mark · mark_from_object`.
    pub robot_from_object: Pose,
    /// Its covariance, (x, y, z, rx, ry, rz) in robot axes, m² / rad².
    pub covariance: Cov6,
}

/// Which fusion.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FusionMethod {
    /// (a) The paper's Eq. 1, per component.
    Wls,
    /// (b) SE(3) with full covariances and the chi-square gate.
    #[default]
    Se3,
}

/// Fusion settings (the `[fusion]` table of the perception config).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FusionConfig {
    /// Which method.
    pub method: FusionMethod,
    /// Gate threshold on the squared Mahalanobis distance (χ², 6 dof). Only for `se3`.
    pub gate_chi2: f64,
    /// Gauss-Newton iterations at most.
    pub max_iterations: u32,
}

impl Default for FusionConfig {
    fn default() -> Self {
        FusionConfig {
            method: FusionMethod::Se3,
            gate_chi2: DEFAULT_GATE_CHI2,
            max_iterations: 50,
        }
    }
}

impl FusionConfig {
    /// Check the values (a config file is untrusted).
    pub fn validate(&self) -> Result<(), FusionError> {
        if !(self.gate_chi2.is_finite() && self.gate_chi2 > 0.0) {
            return Err(FusionError::Config(format!(
                "fusion.gate_chi2 = {} is not a finite value > 0",
                self.gate_chi2
            )));
        }
        if self.max_iterations == 0 || self.max_iterations > 1000 {
            return Err(FusionError::Config(format!(
                "fusion.max_iterations = {} is outside 1..1000",
                self.max_iterations
            )));
        }
        Ok(())
    }
}

/// Why an observation was left out.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum RejectReason {
    /// Not a finite pose with a unit rotation.
    InvalidPose,
    /// Covariance not finite, not symmetric or not positive definite.
    InvalidCovariance,
    /// Inconsistent with the fusion of the other observations.
    Inconsistent {
        /// Its squared Mahalanobis distance to the others.
        mahalanobis_sq: f64,
        /// The gate.
        threshold: f64,
    },
    /// The last two observations disagree and there is no third to tell which is wrong.
    InconsistentPair {
        /// Index of the other observation of the pair.
        other: usize,
        /// Their squared Mahalanobis distance.
        mahalanobis_sq: f64,
        /// The gate.
        threshold: f64,
    },
}

impl std::fmt::Display for RejectReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RejectReason::InvalidPose => write!(f, "not a valid pose"),
            RejectReason::InvalidCovariance => write!(f, "covariance not positive definite"),
            RejectReason::Inconsistent {
                mahalanobis_sq,
                threshold,
            } => write!(
                f,
                "inconsistent with the other marks (m² = {mahalanobis_sq:.1} > {threshold:.1})"
            ),
            RejectReason::InconsistentPair {
                other,
                mahalanobis_sq,
                threshold,
            } => write!(
                f,
                "disagrees with observation {other} (m² = {mahalanobis_sq:.1} > {threshold:.1}) and no third observation tells which is wrong"
            ),
        }
    }
}

/// An observation left out, and why.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Rejected {
    /// Index into the input slice.
    pub observation: usize,
    /// The mark.
    pub mark_index: u32,
    /// The view.
    pub view_index: u32,
    /// Why.
    pub reason: RejectReason,
}

/// A fused object pose.
#[derive(Debug, Clone, PartialEq)]
pub struct FusedObject {
    /// `robot_from_object`.
    pub robot_from_object: Pose,
    /// Its covariance (robot axes, left perturbation), m² / rad².
    pub covariance: Cov6,
    /// Indices of the observations used.
    pub used: Vec<usize>,
    /// Observations left out, with the reason.
    pub rejected: Vec<Rejected>,
    /// The method that produced it.
    pub method: FusionMethod,
}

/// Why no pose could be fused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FusionError {
    /// Nothing to fuse.
    #[error("no observations to fuse")]
    NoObservations,
    /// More than [`MAX_OBSERVATIONS`].
    #[error("{0} observations, more than the {MAX_OBSERVATIONS} accepted")]
    TooMany(usize),
    /// Every observation was rejected.
    #[error("no consistent observations: {} rejected", .0.len())]
    NoneUsable(Vec<Rejected>),
    /// A per-component σ could not be formed (pitch at ±90°: roll and yaw undefined).
    #[error("observation {0} is at pitch ±90°, where roll-pitch-yaw is singular")]
    GimbalLock(usize),
    /// The iteration did not settle (numerically degenerate covariances).
    #[error("the SE(3) mean did not converge")]
    NoConvergence,
    /// A bad setting.
    #[error("{0}")]
    Config(String),
}

fn valid_pose(p: &Pose) -> bool {
    p.translation.vector.iter().all(|v| v.is_finite())
        && p.rotation.coords.iter().all(|v| v.is_finite())
        && (p.rotation.coords.norm() - 1.0).abs() < 1e-6
}

/// Wrap an angle into (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let mut x = a.rem_euclid(TAU);
    if x > PI {
        x -= TAU;
    }
    x
}

/// Information-weighted mean on SE(3): Gauss-Newton on `Σ r_iᵀ W_i r_i` with
/// `r_i = poses[i] ⊟ X`. `weights` are the information matrices (inverse covariances).
/// Returns the mean and `(Σ W_i)⁻¹`; `None` if the information does not invert or the
/// iteration does not converge.
pub fn manifold_mean(
    poses: &[Pose],
    weights: &[Cov6],
    max_iterations: u32,
) -> Option<(Pose, Cov6)> {
    if poses.is_empty() || poses.len() != weights.len() {
        return None;
    }
    let h: Cov6 = weights.iter().sum();
    let h_inv = symmetrize(&h.cholesky()?.inverse());
    // Start at the observation with the most information.
    let start = (0..poses.len())
        .max_by(|&a, &b| weights[a].trace().total_cmp(&weights[b].trace()))
        .unwrap_or(0);
    let cost = |x: &Pose| -> f64 {
        poses
            .iter()
            .zip(weights)
            .map(|(p, w)| {
                let r = difference(p, x);
                r.dot(&(w * r))
            })
            .sum()
    };
    let mut x = poses[start];
    let mut c = cost(&x);
    let mut last = f64::INFINITY;
    for _ in 0..max_iterations.max(1) {
        let mut g = Vector6::zeros();
        for (p, w) in poses.iter().zip(weights) {
            g += w * difference(p, &x);
        }
        // Gauss-Newton step, halved until the cost does not increase (inconsistent inputs
        // with strongly correlated covariances otherwise make it oscillate).
        let mut step = h_inv * g;
        let mut accepted = false;
        for _ in 0..30 {
            let candidate = perturb(&x, &step);
            let cc = cost(&candidate);
            if cc <= c * (1.0 + 1e-12) {
                x = candidate;
                c = cc;
                accepted = true;
                break;
            }
            step *= 0.5;
        }
        last = if accepted { step.norm() } else { 0.0 };
        if last < 1e-12 {
            break;
        }
    }
    // Settled to a micrometre / microradian: good enough for a pose; otherwise refuse.
    (last < 1e-6 && x.translation.vector.iter().all(|v| v.is_finite())).then_some((x, h_inv))
}

/// Fuse with the configured method.
pub fn fuse(
    observations: &[ObjectObservation],
    config: &FusionConfig,
) -> Result<FusedObject, FusionError> {
    config.validate()?;
    match config.method {
        FusionMethod::Wls => fuse_wls(observations),
        FusionMethod::Se3 => fuse_se3(observations, config.gate_chi2, config.max_iterations),
    }
}

/// Screen the input: returns the usable indices and the rejections.
fn screen(observations: &[ObjectObservation]) -> Result<(Vec<usize>, Vec<Rejected>), FusionError> {
    if observations.is_empty() {
        return Err(FusionError::NoObservations);
    }
    if observations.len() > MAX_OBSERVATIONS {
        return Err(FusionError::TooMany(observations.len()));
    }
    let mut ok = Vec::new();
    let mut rejected = Vec::new();
    for (k, o) in observations.iter().enumerate() {
        let reason = if !valid_pose(&o.robot_from_object) {
            Some(RejectReason::InvalidPose)
        } else if !is_valid_covariance(&o.covariance) {
            Some(RejectReason::InvalidCovariance)
        } else {
            None
        };
        match reason {
            Some(reason) => rejected.push(Rejected {
                observation: k,
                mark_index: o.mark_index,
                view_index: o.view_index,
                reason,
            }),
            None => ok.push(k),
        }
    }
    if ok.is_empty() {
        return Err(FusionError::NoneUsable(rejected));
    }
    Ok((ok, rejected))
}

/// Method (a): the paper's Eq. 1, per component, angles wrapped. No gate (the paper has
/// none); invalid observations are still screened out.
pub fn fuse_wls(observations: &[ObjectObservation]) -> Result<FusedObject, FusionError> {
    let (used, rejected) = screen(observations)?;
    let mut q = Vec::with_capacity(used.len());
    let mut var = Vec::with_capacity(used.len());
    for &k in &used {
        let o = &observations[k];
        let c = covariance_to_rpy(&o.robot_from_object, &o.covariance)
            .ok_or(FusionError::GimbalLock(k))?;
        let t = o.robot_from_object.translation.vector;
        let a = rpy(&o.robot_from_object.rotation);
        q.push([t.x, t.y, t.z, a.x, a.y, a.z]);
        var.push([
            c[(0, 0)],
            c[(1, 1)],
            c[(2, 2)],
            c[(3, 3)],
            c[(4, 4)],
            c[(5, 5)],
        ]);
    }
    let mut est = [0.0; 6];
    let mut est_var = [0.0; 6];
    for comp in 0..6 {
        let reference = if comp >= 3 {
            // Unwrap around the most reliable observation's angle.
            let best = (0..q.len())
                .min_by(|&a, &b| var[a][comp].total_cmp(&var[b][comp]))
                .unwrap_or(0);
            Some(q[best][comp])
        } else {
            None
        };
        let mut sw = 0.0;
        let mut swq = 0.0;
        for (qi, vi) in q.iter().zip(&var) {
            let w = 1.0 / vi[comp].max(1e-30);
            let value = match reference {
                Some(r) => r + wrap_angle(qi[comp] - r),
                None => qi[comp],
            };
            sw += w;
            swq += w * value;
        }
        est[comp] = swq / sw;
        est_var[comp] = 1.0 / sw;
        if comp >= 3 {
            est[comp] = wrap_angle(est[comp]);
        }
    }
    let pose = Pose::from_parts(
        Translation3::new(est[0], est[1], est[2]),
        UnitQuaternion::from_euler_angles(est[3], est[4], est[5]),
    );
    let c_rpy = Cov6::from_diagonal(&Vector6::from(est_var));
    let covariance = covariance_from_rpy(&pose, &c_rpy).ok_or(FusionError::GimbalLock(0))?;
    Ok(FusedObject {
        robot_from_object: pose,
        covariance,
        used,
        rejected,
        method: FusionMethod::Wls,
    })
}

/// The squared Mahalanobis distance between two uncertain poses.
pub fn mahalanobis_sq(a: &Pose, ca: &Cov6, b: &Pose, cb: &Cov6) -> Option<f64> {
    let r = difference(a, b);
    let s = (ca + cb).cholesky()?;
    let x = s.solve(&r);
    Some(r.dot(&x))
}

/// Method (b): SE(3) fusion with full covariances and the chi-square gate.
pub fn fuse_se3(
    observations: &[ObjectObservation],
    gate_chi2: f64,
    max_iterations: u32,
) -> Result<FusedObject, FusionError> {
    let (mut used, mut rejected) = screen(observations)?;
    let info: Vec<Option<Cov6>> = observations
        .iter()
        .map(|o| o.covariance.cholesky().map(|c| symmetrize(&c.inverse())))
        .collect();
    let mean_of = |set: &[usize]| -> Option<(Pose, Cov6)> {
        let poses: Vec<Pose> = set
            .iter()
            .map(|&k| observations[k].robot_from_object)
            .collect();
        let w: Option<Vec<Cov6>> = set.iter().map(|&k| info[k]).collect();
        manifold_mean(&poses, &w?, max_iterations)
    };
    loop {
        if used.len() == 2 {
            let (a, b) = (used[0], used[1]);
            let (oa, ob) = (&observations[a], &observations[b]);
            let m = mahalanobis_sq(
                &oa.robot_from_object,
                &oa.covariance,
                &ob.robot_from_object,
                &ob.covariance,
            )
            .ok_or(FusionError::NoConvergence)?;
            if m > gate_chi2 {
                for (k, other) in [(a, b), (b, a)] {
                    rejected.push(Rejected {
                        observation: k,
                        mark_index: observations[k].mark_index,
                        view_index: observations[k].view_index,
                        reason: RejectReason::InconsistentPair {
                            other,
                            mahalanobis_sq: m,
                            threshold: gate_chi2,
                        },
                    });
                }
                rejected.sort_by_key(|r| r.observation);
                return Err(FusionError::NoneUsable(rejected));
            }
            break;
        }
        if used.len() < 3 {
            break;
        }
        // Leave-one-out test of every observation; reject the worst above the gate.
        let mut worst: Option<(usize, f64)> = None;
        for (pos, &k) in used.iter().enumerate() {
            let others: Vec<usize> = used
                .iter()
                .enumerate()
                .filter(|(p, _)| *p != pos)
                .map(|(_, &j)| j)
                .collect();
            let (x, p) = mean_of(&others).ok_or(FusionError::NoConvergence)?;
            let o = &observations[k];
            let m = mahalanobis_sq(&o.robot_from_object, &o.covariance, &x, &p)
                .ok_or(FusionError::NoConvergence)?;
            if worst.is_none_or(|(_, w)| m > w) {
                worst = Some((pos, m));
            }
        }
        match worst {
            Some((pos, m)) if m > gate_chi2 => {
                let k = used.remove(pos);
                rejected.push(Rejected {
                    observation: k,
                    mark_index: observations[k].mark_index,
                    view_index: observations[k].view_index,
                    reason: RejectReason::Inconsistent {
                        mahalanobis_sq: m,
                        threshold: gate_chi2,
                    },
                });
            }
            _ => break,
        }
    }
    let (pose, covariance) = mean_of(&used).ok_or(FusionError::NoConvergence)?;
    rejected.sort_by_key(|r| r.observation);
    Ok(FusedObject {
        robot_from_object: pose,
        covariance,
        used,
        rejected,
        method: FusionMethod::Se3,
    })
}

/// The unweighted mean of the observations (translation mean, rotation mean on the
/// manifold): the baseline the weighted methods must beat.
pub fn unweighted_mean(observations: &[ObjectObservation]) -> Option<Pose> {
    let poses: Vec<Pose> = observations.iter().map(|o| o.robot_from_object).collect();
    let w = vec![Cov6::identity(); poses.len()];
    manifold_mean(&poses, &w, 30).map(|(p, _)| p)
}

/// The single observation the covariances say is best (smallest position variance trace,
/// then rotation): the baseline "best single mark".
pub fn best_single(observations: &[ObjectObservation]) -> Option<usize> {
    (0..observations.len()).min_by(|&a, &b| {
        let key = |k: usize| {
            let c = &observations[k].covariance;
            (
                c[(0, 0)] + c[(1, 1)] + c[(2, 2)],
                c[(3, 3)] + c[(4, 4)] + c[(5, 5)],
            )
        };
        let (ka, kb) = (key(a), key(b));
        ka.0.total_cmp(&kb.0).then(ka.1.total_cmp(&kb.1))
    })
}

/// A rotation mean helper for tests and tools: the rotation of [`manifold_mean`] with equal
/// weights.
pub fn mean_rotation(rotations: &[UnitQuaternion<f64>]) -> Option<UnitQuaternion<f64>> {
    let poses: Vec<Pose> = rotations
        .iter()
        .map(|r| Pose::from_parts(Translation3::from(Vector3::zeros()), *r))
        .collect();
    let w = vec![Cov6::identity(); poses.len()];
    manifold_mean(&poses, &w, 50).map(|(p, _)| p.rotation)
}
