//! Reading the QR code of a located mark: the module grid is sampled directly through the
//! fitted mark model (plane or cylinder, with lens distortion) — a rectification at the
//! module centres — thresholded against the local white and black levels, and decoded by
//! rqrr (`decode_to`, raw bytes). The QR version is found from the timing patterns.

use crate::camera::Camera;
use crate::geometry::Pose;
use crate::mark::{INNER, QR_HALF};
use crate::pose::{Channel, project_mark};

/// Unsharp-mask strengths tried in turn.
const ATTEMPTS: [f64; 5] = [0.5, 0.0, 1.0, 1.5, 2.0];

/// A successfully read code.
#[derive(Debug, Clone)]
pub struct QrRead {
    pub bytes: Vec<u8>,
    pub version: u8,
    pub modules: usize,
    /// Median projected module size, pixels.
    pub px_per_module: f64,
}

/// Why the code could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum QrError {
    #[error("code leaves the image")]
    OutOfImage,
    #[error("no QR timing pattern found (best match {0:.2})")]
    NoTiming(f64),
    #[error("too little contrast in the code area")]
    NoContrast,
    #[error("rqrr could not decode the sampled grid: {0}")]
    Decode(String),
}

struct Sampler<'a> {
    img: Channel<'a>,
    cam: &'a Camera,
    pose: &'a Pose,
    kappa: f64,
}

impl Sampler<'_> {
    fn at(&self, u: f64, v: f64) -> Option<f64> {
        let p = project_mark(self.cam, self.pose, u, v, self.kappa)?;
        self.img.sample(p.x, p.y)
    }
    /// Mean of 5 samples inside module (col, row) of an n-module code.
    fn module(&self, n: usize, col: usize, row: usize) -> Option<f64> {
        let m = 2.0 * QR_HALF / n as f64;
        let u = -QR_HALF + (col as f64 + 0.5) * m;
        let v = QR_HALF - (row as f64 + 0.5) * m;
        let d = 0.2 * m;
        let mut s = 0.0;
        for (du, dv) in [(0.0, 0.0), (d, 0.0), (-d, 0.0), (0.0, d), (0.0, -d)] {
            s += self.at(u + du, v + dv)?;
        }
        Some(s / 5.0)
    }
}

/// Sample all modules of an n-module code: one projection per module centre, then the
/// mean of 5 samples (centre and ±0.2 module along both grid directions).
fn sample_grid(s: &Sampler, n: usize) -> Option<Vec<f64>> {
    let m = 2.0 * QR_HALF / n as f64;
    let mut centres = Vec::with_capacity(n * n);
    for row in 0..n {
        for col in 0..n {
            let u = -QR_HALF + (col as f64 + 0.5) * m;
            let v = QR_HALF - (row as f64 + 0.5) * m;
            centres.push(project_mark(s.cam, s.pose, u, v, s.kappa)?);
        }
    }
    let mut out = Vec::with_capacity(n * n);
    for row in 0..n {
        for col in 0..n {
            let c = centres[row * n + col];
            let (c0, c1) = (col.saturating_sub(1), (col + 1).min(n - 1));
            let (r0, r1) = (row.saturating_sub(1), (row + 1).min(n - 1));
            let du = (centres[row * n + c1] - centres[row * n + c0]) / (c1 - c0) as f64 * 0.2;
            let dv = (centres[r1 * n + col] - centres[r0 * n + col]) / (r1 - r0) as f64 * 0.2;
            let mut acc = 0.0;
            for p in [c, c + du, c - du, c + dv, c - dv] {
                acc += s.img.sample(p.x, p.y)?;
            }
            out.push(acc / 5.0);
        }
    }
    Some(out)
}

fn plane_fit(pts: &[(f64, f64, f64)]) -> Option<[f64; 3]> {
    let mut a = nalgebra::Matrix3::<f64>::zeros();
    let mut b = nalgebra::Vector3::<f64>::zeros();
    for &(u, v, z) in pts {
        let r = nalgebra::Vector3::new(1.0, u, v);
        a += r * r.transpose();
        b += r * z;
    }
    let x = a.lu().solve(&b)?;
    Some([x[0], x[1], x[2]])
}

/// Sample and decode the code of a mark at `pose` (units of S) with curvature `kappa`.
pub fn read(img: Channel, cam: &Camera, pose: &Pose, kappa: f64) -> Result<QrRead, QrError> {
    let s = Sampler {
        img,
        cam,
        pose,
        kappa,
    };
    // White level: the gap between code and band.
    let g = 0.5 * (QR_HALF + INNER);
    let mut white = Vec::new();
    for i in 0..12 {
        let t = -0.33 + 0.66 * i as f64 / 11.0;
        for (u, v) in [(t, g), (t, -g), (g, t), (-g, t)] {
            if let Some(x) = s.at(u, v) {
                white.push((u, v, x));
            }
        }
    }
    if white.len() < 24 {
        return Err(QrError::OutOfImage);
    }
    let wplane = plane_fit(&white).ok_or(QrError::NoContrast)?;
    // Version from the timing patterns (row 6 and column 6 between the finders).
    let mut best = (0usize, 0.0f64, 0u8);
    let mut scores = Vec::new();
    for version in 1..=10u8 {
        let n = crate::mark::modules_of_version(version);
        let mut vals = Vec::new();
        let m = 2.0 * QR_HALF / n as f64;
        let c6 = -QR_HALF + 6.5 * m;
        for k in 8..n - 8 {
            let t = -QR_HALF + (k as f64 + 0.5) * m;
            let a = s.at(t, -c6).ok_or(QrError::OutOfImage)?; // row 6, column k
            let b = s.at(c6, -t).ok_or(QrError::OutOfImage)?; // column 6, row k
            vals.push((k, a));
            vals.push((k, b));
        }
        let mean = vals.iter().map(|v| v.1).sum::<f64>() / vals.len() as f64;
        let ok = vals
            .iter()
            .filter(|(k, x)| (k % 2 == 0) == (*x < mean))
            .count();
        let score = ok as f64 / vals.len() as f64;
        scores.push((score, n, version));
        if score > best.1 {
            best = (n, score, version);
        }
    }
    if best.1 < 0.7 {
        return Err(QrError::NoTiming(best.1));
    }
    scores.sort_by(|a, b| b.0.partial_cmp(&a.0).unwrap_or(std::cmp::Ordering::Equal));
    let mut last_err = String::new();
    let top = scores[0].0;
    for &(score, n, version) in scores.iter().take(2) {
        // A runner-up version is worth a (costly) decode only when its timing fits as well.
        if score < 0.7 || score < top - 0.1 {
            break;
        }
        // Black level: the finder cores (3x3 modules at the centre of each finder).
        let mut black = Vec::new();
        let m = 2.0 * QR_HALF / n as f64;
        for (fc, fr) in [(3usize, 3usize), (n - 4, 3), (3, n - 4)] {
            for dc in 0..3 {
                for dr in 0..3 {
                    let (c, r) = (fc + dc - 1, fr + dr - 1);
                    if let Some(x) = s.module(n, c, r) {
                        let u = -QR_HALF + (c as f64 + 0.5) * m;
                        let v = QR_HALF - (r as f64 + 0.5) * m;
                        black.push((u, v, x));
                    }
                }
            }
        }
        let bplane = plane_fit(&black).ok_or(QrError::NoContrast)?;
        let vals = sample_grid(&s, n).ok_or(QrError::OutOfImage)?;
        let mut thr = vec![0.0; n * n];
        for row in 0..n {
            for col in 0..n {
                let u = -QR_HALF + (col as f64 + 0.5) * m;
                let v = QR_HALF - (row as f64 + 0.5) * m;
                let w = wplane[0] + wplane[1] * u + wplane[2] * v;
                let b = bplane[0] + bplane[1] * u + bplane[2] * v;
                if w - b < 10.0 {
                    return Err(QrError::NoContrast);
                }
                thr[row * n + col] = 0.5 * (w + b);
            }
        }
        // Blur mixes neighbouring modules: an unsharp mask on the module grid (beta) undoes
        // part of it. Attempts are ordered by how often they succeed; a failed rqrr decode
        // costs about a millisecond.
        for beta in ATTEMPTS {
            let t0 = std::time::Instant::now();
            let sharp: Vec<f64> = (0..n * n)
                .map(|i| {
                    let (r, c) = (i / n, i % n);
                    let mut acc = 0.0;
                    let mut k = 0.0;
                    for (dr, dc) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                        let (rr, cc) = (r as i64 + dr, c as i64 + dc);
                        if rr >= 0 && cc >= 0 && (rr as usize) < n && (cc as usize) < n {
                            acc += vals[rr as usize * n + cc as usize];
                            k += 1.0;
                        }
                    }
                    vals[i] + beta * (vals[i] - acc / k)
                })
                .collect();
            let bias = 0.0;
            let grid = rqrr::SimpleGrid::from_func(n, |x, y| {
                let i = y * n + x;
                sharp[i] < thr[i] + bias
            });
            let mut out = Vec::new();
            match rqrr::Grid::new(grid).decode_to(&mut out) {
                Ok(_) => {
                    let px = module_px(&s, n);
                    return Ok(QrRead {
                        bytes: out,
                        version,
                        modules: n,
                        px_per_module: px,
                    });
                }
                Err(e) => {
                    tracing::debug!(
                        "qr decode v{version} beta {beta}: {e:?} in {:?}",
                        t0.elapsed()
                    );
                    last_err = format!("{e:?} (version {version})")
                }
            }
        }
    }
    Err(QrError::Decode(last_err))
}

fn module_px(s: &Sampler, n: usize) -> f64 {
    let m = 2.0 * QR_HALF / n as f64;
    let c = project_mark(s.cam, s.pose, 0.0, 0.0, s.kappa);
    let a = project_mark(s.cam, s.pose, m, 0.0, s.kappa);
    let b = project_mark(s.cam, s.pose, 0.0, m, s.kappa);
    match (c, a, b) {
        (Some(c), Some(a), Some(b)) => (a - c).norm().min((b - c).norm()),
        _ => 0.0,
    }
}
