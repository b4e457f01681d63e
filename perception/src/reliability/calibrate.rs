//! `cell calibrate stddev`: build the StdDev maps by measuring a reference mark of known pose
//! at every grid pose and taking the RMS error against the ground truth (paper §3.1).
//!
//! The grid is the paper's: d 150–400 mm in 50 mm steps, |θ| 0–80° in 20° steps plus the 90°
//! edge; the rz map runs 0–180° in 30° steps (an in-plane rotation can be any angle). At each
//! grid cell one angle is set (rx for the rx map, ry for the ry map, rz for the rz map) and
//! the other components are 0, as in the paper; `views_per_cell` views are taken with the
//! sign of the angle alternating and a small seeded jitter of the mark position (so the map
//! holds the spread across nearby poses, not the bias of one exact pose), each view read
//! `frames_per_view` times and averaged, as the cell does in operation. σ_d, σ_rx and σ_ry
//! are indexed by the tilt (see [`super::stddev_map`]), which is |rx| in an rx cell and |ry|
//! in an ry cell: each of the three pools both kinds of cells (σ_ry is measured in the rx
//! cells too, where the paper has only σ_rx), `2 · min_views` readable views needed. A cell
//! with fewer than the `min_views` needed readable
//! views (edge-on, too far to decode) is filled conservatively: twice the σ of its
//! neighbour towards the face-on side, per missing step; its `samples` count is 0.
//!
//! The procedure is generic over [`ReferenceMeasurer`]: the virtual camera implements it in
//! `sim::calibrate_stddev`; on a real cell an implementation moves the arm so the camera
//! sees the fixed reference mark at the requested pose, and returns the true
//! `camera_from_mark` from the arm's actual pose and the mark's known pose.

use super::averaging::average_poses;
use super::propagation::difference;
use super::stddev_map::{
    MapError, MapKind, StdDevMap, StdDevMaps, camera_from_mark_on_axis, view_geometry,
};
use crate::geometry::Pose;
use nalgebra::{Translation3, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// The readings of one view of the reference mark.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewReadings {
    /// The true `camera_from_mark` at exposure (what the arm actually reached).
    pub truth: Pose,
    /// The poses read (frames where the mark could not be read are simply absent).
    pub readings: Vec<Pose>,
}

/// Something that can show the reference mark to the camera at a requested pose and read it.
pub trait ReferenceMeasurer {
    /// Bring the reference mark to (about) `target` (`camera_from_mark`), read it `frames`
    /// times, return the truth and what was read. `view_seed` varies the nuisance (noise,
    /// light) deterministically. An `Err` aborts the calibration (e.g. the arm faulted).
    fn measure(
        &mut self,
        target: &Pose,
        frames: u32,
        view_seed: u64,
    ) -> anyhow::Result<ViewReadings>;
}

/// The calibration grid and procedure settings.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationPlan {
    /// Grid distances, metres.
    pub distances_m: Vec<f64>,
    /// Grid angles of the position, rx and ry maps, radians.
    pub tilt_angles_rad: Vec<f64>,
    /// Grid angles of the rz map, radians.
    pub rz_angles_rad: Vec<f64>,
    /// Views per grid cell.
    pub views_per_cell: u32,
    /// Frames read and averaged per view.
    pub frames_per_view: u32,
    /// Readable views a cell needs to count as measured.
    pub min_views: u32,
    /// Seeded position jitter of each view, metres (uniform in ±jitter per axis).
    pub jitter_m: f64,
    /// Side of the reference mark, metres.
    pub reference_mark_size_m: f64,
    /// Seed of the jitter and view seeds.
    pub seed: u64,
}

impl Default for CalibrationPlan {
    fn default() -> Self {
        let deg = |v: &[f64]| v.iter().map(|a: &f64| a.to_radians()).collect();
        CalibrationPlan {
            distances_m: vec![0.150, 0.200, 0.250, 0.300, 0.350, 0.400],
            tilt_angles_rad: deg(&[0.0, 20.0, 40.0, 60.0, 80.0, 90.0]),
            rz_angles_rad: deg(&[0.0, 30.0, 60.0, 90.0, 120.0, 150.0, 180.0]),
            views_per_cell: 12,
            frames_per_view: 1,
            min_views: 3,
            jitter_m: 0.002,
            reference_mark_size_m: 0.060,
            seed: 2003,
        }
    }
}

/// One grid pose to measure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridView {
    /// Which map's angle is set.
    pub axis: MapKind,
    /// Distance index.
    pub i: usize,
    /// Angle index.
    pub j: usize,
    /// View number within the cell.
    pub view: u32,
    /// The requested `camera_from_mark`.
    pub target: Pose,
    /// Seed for the measurer's nuisance.
    pub seed: u64,
}

impl CalibrationPlan {
    /// Check the plan (it may come from the command line).
    pub fn validate(&self) -> Result<(), MapError> {
        let bad = |field: &str, reason: String| MapError::Field {
            field: field.to_string(),
            reason,
        };
        // The map constructor checks the axes.
        let ones = |n: usize| vec![1.0; n];
        StdDevMap::new(
            self.distances_m.clone(),
            self.tilt_angles_rad.clone(),
            ones(self.distances_m.len() * self.tilt_angles_rad.len()),
        )?;
        StdDevMap::new(
            self.distances_m.clone(),
            self.rz_angles_rad.clone(),
            ones(self.distances_m.len() * self.rz_angles_rad.len()),
        )?;
        if self.views_per_cell == 0 || self.views_per_cell > 1000 {
            return Err(bad(
                "views_per_cell",
                format!("{} is outside 1..1000", self.views_per_cell),
            ));
        }
        if self.frames_per_view == 0 || self.frames_per_view > 1000 {
            return Err(bad(
                "frames_per_view",
                format!("{} is outside 1..1000", self.frames_per_view),
            ));
        }
        if self.min_views == 0 || self.min_views > self.views_per_cell {
            return Err(bad(
                "min_views",
                format!("{} is outside 1..views_per_cell", self.min_views),
            ));
        }
        if !(self.jitter_m.is_finite() && (0.0..=0.05).contains(&self.jitter_m)) {
            return Err(bad(
                "jitter_m",
                format!("{} is outside 0..0.05", self.jitter_m),
            ));
        }
        if !(self.reference_mark_size_m.is_finite()
            && (0.001..=1.0).contains(&self.reference_mark_size_m))
        {
            return Err(bad(
                "reference_mark_size_m",
                format!("{} is outside 0.001..1", self.reference_mark_size_m),
            ));
        }
        Ok(())
    }

    /// Every view the calibration will take, in order.
    pub fn views(&self) -> Vec<GridView> {
        let mut rng = StdRng::seed_from_u64(self.seed);
        let mut out = Vec::new();
        for axis in [MapKind::Rx, MapKind::Ry, MapKind::Rz] {
            let angles = if axis == MapKind::Rz {
                &self.rz_angles_rad
            } else {
                &self.tilt_angles_rad
            };
            for (i, &d) in self.distances_m.iter().enumerate() {
                for (j, &a) in angles.iter().enumerate() {
                    for view in 0..self.views_per_cell {
                        let s = if view % 2 == 0 { a } else { -a };
                        let (rx, ry, rz) = match axis {
                            MapKind::Rx => (s, 0.0, 0.0),
                            MapKind::Ry => (0.0, s, 0.0),
                            _ => (0.0, 0.0, s),
                        };
                        let mut target = camera_from_mark_on_axis(d, rx, ry, rz);
                        let mut jit = || {
                            if self.jitter_m > 0.0 {
                                rng.random_range(-self.jitter_m..=self.jitter_m)
                            } else {
                                0.0
                            }
                        };
                        let dj = Vector3::new(jit(), jit(), jit());
                        target.translation = Translation3::from(target.translation.vector + dj);
                        out.push(GridView {
                            axis,
                            i,
                            j,
                            view,
                            target,
                            seed: rng.random(),
                        });
                    }
                }
            }
        }
        out
    }
}

/// What was measured at one grid cell.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellReport {
    /// The angle that was set.
    pub axis: MapKind,
    /// Distance index.
    pub i: usize,
    /// Angle index.
    pub j: usize,
    /// Views taken.
    pub views: u32,
    /// Views where at least one frame was read.
    pub readable_views: u32,
    /// Frames read, of `views × frames_per_view`.
    pub frames_read: u32,
}

/// The calibration's output.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationResult {
    /// The maps.
    pub maps: StdDevMaps,
    /// Per cell.
    pub cells: Vec<CellReport>,
}

#[derive(Debug, Clone, Copy, Default)]
struct Acc {
    sum_sq: f64,
    n: u32,
}

impl Acc {
    fn add(&mut self, sq: f64) {
        self.sum_sq += sq;
        self.n += 1;
    }
    fn rms(&self) -> Option<f64> {
        (self.n > 0).then(|| (self.sum_sq / f64::from(self.n)).sqrt())
    }
}

/// Run the calibration. `progress(done, total)` is called after each view.
pub fn calibrate<M: ReferenceMeasurer>(
    measurer: &mut M,
    plan: &CalibrationPlan,
    description: &str,
    mut progress: impl FnMut(usize, usize),
) -> anyhow::Result<CalibrationResult> {
    plan.validate()?;
    let views = plan.views();
    let nd = plan.distances_m.len();
    let nt = plan.tilt_angles_rad.len();
    let nz = plan.rz_angles_rad.len();
    let mut pos = vec![Acc::default(); nd * nt];
    let mut rx = vec![Acc::default(); nd * nt];
    let mut ry = vec![Acc::default(); nd * nt];
    let mut rz = vec![Acc::default(); nd * nz];
    let mut cells: Vec<CellReport> = Vec::new();
    let total = views.len();
    for (k, v) in views.iter().enumerate() {
        let r = measurer.measure(&v.target, plan.frames_per_view, v.seed)?;
        if cells
            .last()
            .is_none_or(|c| (c.axis, c.i, c.j) != (v.axis, v.i, v.j))
        {
            cells.push(CellReport {
                axis: v.axis,
                i: v.i,
                j: v.j,
                views: 0,
                readable_views: 0,
                frames_read: 0,
            });
        }
        let Some(cell) = cells.last_mut() else {
            continue;
        };
        cell.views += 1;
        cell.frames_read += u32::try_from(r.readings.len()).unwrap_or(u32::MAX);
        if let Ok(avg) = average_poses(&r.readings) {
            cell.readable_views += 1;
            let e = difference(&avg.pose, &r.truth);
            let facing = view_geometry(&r.truth).facing_from_camera;
            let er = facing * Vector3::new(e[3], e[4], e[5]);
            let et_sq = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]) / 3.0;
            match v.axis {
                // A tilt about x or about y: the tilt is |angle| either way, and the maps
                // are indexed by the tilt, so both kinds of cells measure σ_d, σ_rx, σ_ry.
                MapKind::Rx | MapKind::Ry => {
                    pos[v.i * nt + v.j].add(et_sq);
                    rx[v.i * nt + v.j].add(er.x * er.x);
                    ry[v.i * nt + v.j].add(er.y * er.y);
                }
                _ => rz[v.i * nz + v.j].add(er.z * er.z),
            }
        }
        progress(k + 1, total);
    }
    let min = plan.min_views;
    let tilt_min = 2 * min; // pooled from the rx and the ry cells
    let make = |acc: &[Acc], ncols: usize, angles: &[f64], min: u32, pos: bool| {
        let (sigma, samples) = fill_grid(acc, nd, ncols, min, &plan.distances_m, pos)?;
        StdDevMap::new(plan.distances_m.clone(), angles.to_vec(), sigma)?.with_samples(samples)
    };
    let maps = StdDevMaps {
        position: make(&pos, nt, &plan.tilt_angles_rad, tilt_min, true)?,
        rx: make(&rx, nt, &plan.tilt_angles_rad, tilt_min, false)?,
        ry: make(&ry, nt, &plan.tilt_angles_rad, tilt_min, false)?,
        rz: make(&rz, nz, &plan.rz_angles_rad, min, false)?,
        reference_mark_size_m: plan.reference_mark_size_m,
        frames_averaged: plan.frames_per_view,
        description: description.chars().take(1000).collect(),
    };
    Ok(CalibrationResult { maps, cells })
}

/// σ per cell from the accumulators; unmeasured cells filled (see the module docs).
fn fill_grid(
    acc: &[Acc],
    nd: usize,
    na: usize,
    min: u32,
    distances: &[f64],
    position: bool,
) -> Result<(Vec<f64>, Vec<u32>), MapError> {
    let mut sigma: Vec<Option<f64>> = acc
        .iter()
        .map(|a| {
            if a.n >= min {
                a.rms().filter(|s| *s > 0.0)
            } else {
                None
            }
        })
        .collect();
    let samples: Vec<u32> = acc
        .iter()
        .zip(&sigma)
        .map(|(a, s)| if s.is_some() { a.n } else { 0 })
        .collect();
    // Whole rows missing: copy the nearest measured row, scaled with distance
    // (position σ ∝ d², angle σ ∝ d, the usual behaviour of a fixed-size target).
    let row_ok: Vec<bool> = (0..nd)
        .map(|i| (0..na).any(|j| sigma[i * na + j].is_some()))
        .collect();
    if !row_ok.iter().any(|o| *o) {
        return Err(MapError::Field {
            field: "calibration".into(),
            reason: "the reference mark was not readable at any grid pose".into(),
        });
    }
    for i in 0..nd {
        if row_ok[i] {
            continue;
        }
        let Some(src) = (0..nd)
            .filter(|&k| row_ok[k])
            .min_by_key(|&k| k.abs_diff(i))
        else {
            continue;
        };
        let ratio = distances[i] / distances[src];
        let f = if position { ratio * ratio } else { ratio };
        for j in 0..na {
            sigma[i * na + j] = sigma[src * na + j].map(|s| s * f.max(1.0));
        }
    }
    // Within a row: towards larger angles, double per missing step; before the first
    // measured angle, copy it.
    for i in 0..nd {
        let row = &mut sigma[i * na..(i + 1) * na];
        let Some(first) = row.iter().position(|s| s.is_some()) else {
            continue;
        };
        let v = row[first];
        for cell in row.iter_mut().take(first) {
            *cell = v;
        }
        for j in first + 1..na {
            if row[j].is_none() {
                row[j] = row[j - 1].map(|s| s * 2.0);
            }
        }
    }
    let out: Option<Vec<f64>> = sigma.into_iter().collect();
    let out = out.ok_or_else(|| MapError::Field {
        field: "calibration".into(),
        reason: "could not fill the grid".into(),
    })?;
    Ok((out, samples))
}

/// A heat map of one map as an SVG document (hand-written, no dependencies): distance down,
/// angle across, colour from blue (smallest σ) to red (largest), value printed in each cell
/// (mm or degrees), unmeasured (filled) cells hatched.
pub fn heat_map_svg(map: &StdDevMap, kind: MapKind) -> String {
    let (unit, scale, axis) = match kind {
        MapKind::Position => ("mm", 1e3, "tilt"),
        MapKind::Rx => ("deg", 180.0 / std::f64::consts::PI, "tilt"),
        MapKind::Ry => ("deg", 180.0 / std::f64::consts::PI, "tilt"),
        MapKind::Rz => ("deg", 180.0 / std::f64::consts::PI, "|rz|"),
    };
    let nd = map.distances_m().len();
    let na = map.angles_rad().len();
    let (cw, ch, left, top) = (70.0, 34.0, 90.0, 60.0);
    let w = left + cw * na as f64 + 20.0;
    let h = top + ch * nd as f64 + 50.0;
    let vals: Vec<f64> = (0..nd)
        .flat_map(|i| (0..na).map(move |j| (i, j)))
        .filter_map(|(i, j)| map.at(i, j))
        .map(|s| s * scale)
        .collect();
    let lo = vals.iter().copied().fold(f64::INFINITY, f64::min).ln();
    let hi = vals.iter().copied().fold(f64::NEG_INFINITY, f64::max).ln();
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w:.0}\" height=\"{h:.0}\" viewBox=\"0 0 {w:.0} {h:.0}\" font-family=\"sans-serif\" font-size=\"12\">\n\
         <defs><pattern id=\"hatch\" width=\"6\" height=\"6\" patternUnits=\"userSpaceOnUse\"><path d=\"M0,6 l6,-6\" stroke=\"#000\" stroke-opacity=\"0.35\"/></pattern></defs>\n\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n\
         <text x=\"10\" y=\"20\" font-size=\"15\">StdDev map {}: σ in {unit} (log colour scale; hatched = not measurable, filled in)</text>\n\
         <text x=\"{:.0}\" y=\"45\" text-anchor=\"middle\">{axis}, deg</text>\n",
        kind.name(),
        left + cw * na as f64 / 2.0
    );
    for j in 0..na {
        s += &format!(
            "<text x=\"{:.0}\" y=\"{:.0}\" text-anchor=\"middle\">{:.0}</text>\n",
            left + cw * (j as f64 + 0.5),
            top - 4.0,
            map.angles_rad()[j].to_degrees()
        );
    }
    for i in 0..nd {
        let y = top + ch * i as f64;
        s += &format!(
            "<text x=\"{:.0}\" y=\"{:.0}\" text-anchor=\"end\">{:.0} mm</text>\n",
            left - 6.0,
            y + ch / 2.0 + 4.0,
            map.distances_m()[i] * 1e3
        );
        for j in 0..na {
            let Some(v) = map.at(i, j).map(|v| v * scale) else {
                continue;
            };
            let t = if hi > lo {
                (v.ln() - lo) / (hi - lo)
            } else {
                0.5
            };
            let (r, g, b) = colour(t);
            let x = left + cw * j as f64;
            s += &format!(
                "<rect x=\"{x:.0}\" y=\"{y:.0}\" width=\"{cw:.0}\" height=\"{ch:.0}\" fill=\"rgb({r},{g},{b})\" stroke=\"white\"/>\n"
            );
            if map.samples_at(i, j) == Some(0) {
                s += &format!(
                    "<rect x=\"{x:.0}\" y=\"{y:.0}\" width=\"{cw:.0}\" height=\"{ch:.0}\" fill=\"url(#hatch)\"/>\n"
                );
            }
            s += &format!(
                "<text x=\"{:.0}\" y=\"{:.0}\" text-anchor=\"middle\">{}</text>\n",
                x + cw / 2.0,
                y + ch / 2.0 + 4.0,
                fmt_sig(v)
            );
        }
    }
    s += &format!(
        "<text x=\"10\" y=\"{:.0}\">distance d down, viewing angle across; bilinear in between, clamped (and flagged) outside</text>\n</svg>\n",
        h - 15.0
    );
    s
}

fn fmt_sig(v: f64) -> String {
    if v >= 10.0 {
        format!("{v:.1}")
    } else if v >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

/// Blue → yellow → red.
fn colour(t: f64) -> (u8, u8, u8) {
    let t = t.clamp(0.0, 1.0);
    let (r, g, b) = if t < 0.5 {
        let u = t * 2.0;
        (70.0 + 185.0 * u, 130.0 + 100.0 * u, 230.0 - 150.0 * u)
    } else {
        let u = (t - 0.5) * 2.0;
        (255.0, 230.0 - 170.0 * u, 80.0 - 30.0 * u)
    };
    (r as u8, g as u8, b as u8)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reliability::propagation::perturb;
    use nalgebra::Vector6;

    /// Rotation noise about the facing x and y axes that depends only on the tilt (large
    /// face-on, small tilted), position noise none.
    struct TiltNoise {
        rng: StdRng,
    }

    impl ReferenceMeasurer for TiltNoise {
        fn measure(&mut self, target: &Pose, _: u32, _: u64) -> anyhow::Result<ViewReadings> {
            let v = view_geometry(target);
            let s = if v.tilt_rad < 0.1 { 0.01 } else { 0.001 };
            let facing = v.facing_from_camera;
            let mut draw = || -> f64 {
                let u: f64 = self.rng.random_range(-1.0..1.0);
                u * s * 3f64.sqrt()
            };
            let er = Vector3::new(draw(), draw(), 0.1 * draw());
            let ec = facing.inverse() * er;
            let d = Vector6::new(1e-7, 1e-7, 1e-7, ec.x, ec.y, ec.z);
            Ok(ViewReadings {
                truth: *target,
                readings: vec![perturb(target, &d)],
            })
        }
    }

    #[test]
    fn out_of_plane_maps_pool_the_rx_and_the_ry_cells() {
        let plan = CalibrationPlan {
            distances_m: vec![0.2, 0.3],
            tilt_angles_rad: vec![0.0, 0.7],
            rz_angles_rad: vec![0.0, 1.0],
            views_per_cell: 200,
            min_views: 2,
            ..CalibrationPlan::default()
        };
        let mut m = TiltNoise {
            rng: StdRng::seed_from_u64(3),
        };
        let r = calibrate(&mut m, &plan, "t", |_, _| {}).unwrap();
        for map in [&r.maps.rx, &r.maps.ry] {
            for i in 0..2 {
                // Both rx and ry cells counted.
                assert_eq!(map.samples_at(i, 1), Some(400));
                let face_on = map.at(i, 0).unwrap();
                let tilted = map.at(i, 1).unwrap();
                assert!((face_on / 0.01 - 1.0).abs() < 0.15, "{face_on}");
                assert!((tilted / 0.001 - 1.0).abs() < 0.15, "{tilted}");
            }
        }
    }
}
