//! The report of a trial: a top view (SVG) of the table with the objects where they really
//! were, where perception put them (with the 3σ ellipse of the position), the approaches
//! tried (green: done, red: aborted, with the point where the sensors tripped), and the
//! containers.

use std::fmt::Write as _;
use std::path::Path;

use sim::world::SceneSpec;

use crate::judge::{DemoTrial, failure_of};

/// Pixels per metre of the top view.
const SCALE: f64 = 900.0;

/// Writes `trial-NN.svg` into `dir`.
pub fn write_trial_svg(
    dir: &Path,
    trial: usize,
    spec: &SceneSpec,
    trial_record: &DemoTrial,
) -> anyhow::Result<()> {
    let svg = trial_svg(trial, spec, trial_record);
    supervisor::files::write_atomic(&dir.join(format!("trial-{trial:02}.svg")), svg.as_bytes())
}

/// Robot x (away from the robot) is drawn upwards, robot y to the left.
struct View {
    x0: f64,
    y0: f64,
}

impl View {
    fn px(&self, x: f64, y: f64) -> (f64, f64) {
        ((self.y0 - y) * SCALE, (self.x0 - x) * SCALE)
    }
}

fn polygon(out: &mut String, v: &View, pts: &[(f64, f64)], style: &str) {
    let mut d = String::new();
    for (x, y) in pts {
        let (a, b) = v.px(*x, *y);
        let _ = write!(d, "{a:.1},{b:.1} ");
    }
    let _ = writeln!(out, r#"<polygon points="{d}" {style}/>"#);
}

/// A box of half extents `h` centred at `c` (object frame) at `(x, y, yaw)`: its footprint.
fn footprint(x: f64, y: f64, yaw_deg: f64, c: [f64; 3], h: [f64; 3]) -> Vec<(f64, f64)> {
    let (s, co) = yaw_deg.to_radians().sin_cos();
    [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
        .iter()
        .map(|(a, b)| {
            let (px, py) = (c[0] + a * h[0], c[1] + b * h[1]);
            (x + co * px - s * py, y + s * px + co * py)
        })
        .collect()
}

/// The SVG text of one trial.
pub fn trial_svg(trial: usize, spec: &SceneSpec, trial_record: &DemoTrial) -> String {
    let rec = &trial_record.run;
    let t = &spec.table;
    let corner = t.robot_from_table.translation.vector;
    let far = t.robot_from_table * nalgebra::Point3::new(t.size_m[0], t.size_m[1], 0.0);
    let (xmax, ymax) = (corner.x.max(far.x) + 0.15, corner.y.max(far.y) + 0.35);
    let (xmin, ymin) = (corner.x.min(far.x) - 0.15, corner.y.min(far.y) - 0.35);
    let v = View { x0: xmax, y0: ymax };
    let (w, h) = ((ymax - ymin) * SCALE, (xmax - xmin) * SCALE + 60.0);
    let mut out = String::new();
    let _ = writeln!(
        out,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(
        out,
        r##"<rect width="100%" height="100%" fill="#fafafa"/>"##
    );
    // Table.
    let table: Vec<(f64, f64)> = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
        .iter()
        .map(|(a, b)| {
            let p =
                t.robot_from_table * nalgebra::Point3::new(a * t.size_m[0], b * t.size_m[1], 0.0);
            (p.x, p.y)
        })
        .collect();
    polygon(&mut out, &v, &table, r##"fill="#e8dcc8" stroke="#a08060""##);
    for c in &spec.containers {
        let p = c.robot_from_container.translation.vector;
        let yaw = c
            .robot_from_container
            .rotation
            .euler_angles()
            .2
            .to_degrees();
        let half = [c.inner_size_m[0] / 2.0, c.inner_size_m[1] / 2.0, 0.0];
        polygon(
            &mut out,
            &v,
            &footprint(p.x, p.y, yaw, [0.0; 3], half),
            r##"fill="none" stroke="#555" stroke-width="3""##,
        );
        let (a, b) = v.px(p.x, p.y);
        let _ = writeln!(
            out,
            r#"<text x="{a:.0}" y="{b:.0}" text-anchor="middle">{}</text>"#,
            c.name
        );
    }
    // True poses (grey) of every object as it started.
    for o in &spec.objects {
        let p = o.robot_from_object.translation.vector;
        let yaw = o.robot_from_object.rotation.euler_angles().2.to_degrees();
        let s = &o.description.shape;
        let c = [0, 1, 2].map(|k| (s.min[k] + s.max[k]) / 2.0);
        let hh = [0, 1, 2].map(|k| (s.max[k] - s.min[k]) / 2.0);
        polygon(
            &mut out,
            &v,
            &footprint(p.x, p.y, yaw, c, hh),
            r##"fill="#bbb" fill-opacity="0.6" stroke="#777""##,
        );
    }
    // Estimates (blue outline) with the 3σ ellipse of the position.
    for e in &rec.estimates {
        polygon(
            &mut out,
            &v,
            &footprint(
                e.estimated_m[0],
                e.estimated_m[1],
                e.estimated_yaw_deg,
                e.box_centre_m,
                e.half_extents_m,
            ),
            r##"fill="none" stroke="#1f5fbf" stroke-width="1.5" stroke-dasharray="4 2""##,
        );
        let c = e.covariance_xy_m2;
        let (a, b, d) = (c[0][0], c[0][1], c[1][1]);
        let mean = (a + d) / 2.0;
        let diff = (((a - d) / 2.0).powi(2) + b * b).sqrt();
        let (l1, l2) = ((mean + diff).max(0.0), (mean - diff).max(0.0));
        let angle = 0.5 * (2.0 * b).atan2(a - d);
        let (cx, cy) = v.px(e.estimated_m[0], e.estimated_m[1]);
        // 3σ, magnified x100 so sub-millimetre ellipses show.
        let (r1, r2) = (
            3.0 * l1.sqrt() * SCALE * 100.0,
            3.0 * l2.sqrt() * SCALE * 100.0,
        );
        let rot = -90.0 - angle.to_degrees();
        let _ = writeln!(
            out,
            r##"<ellipse cx="{cx:.1}" cy="{cy:.1}" rx="{r1:.1}" ry="{r2:.1}" transform="rotate({rot:.1} {cx:.1} {cy:.1})" fill="#1f5fbf" fill-opacity="0.25"/>"##
        );
        let error = e.judged.map_or(String::new(), |j| {
            format!(
                " {:.2} mm {:.2}°",
                j.translation_error_mm, j.rotation_error_deg
            )
        });
        let _ = writeln!(
            out,
            r##"<text x="{:.0}" y="{:.0}" fill="#1f5fbf">{}{error}</text>"##,
            cx + 8.0,
            cy - 8.0,
            e.object,
        );
    }
    // Approaches: line from standoff to grasp; trips as a cross.
    for a in &rec.approaches {
        let ok = a.outcome.starts_with("done");
        let (x1, y1) = v.px(a.from_m[0], a.from_m[1]);
        let (x2, y2) = v.px(a.to_m[0], a.to_m[1]);
        let colour = if ok { "#2a9d3a" } else { "#d62828" };
        let _ = writeln!(
            out,
            r#"<line x1="{x1:.1}" y1="{y1:.1}" x2="{x2:.1}" y2="{y2:.1}" stroke="{colour}" stroke-width="2.5" marker-end="url(#a)"/>"#
        );
        if let Some(p) = a.trip_at_m {
            let (x, y) = v.px(p[0], p[1]);
            let _ = writeln!(
                out,
                r#"<path d="M{:.1},{:.1} l10,10 m0,-10 l-10,10" stroke="{colour}" stroke-width="2"/>"#,
                x - 5.0,
                y - 5.0
            );
        }
    }
    // How the table was judged clear: places not looked at (orange), out of every view's
    // sight (grey), marks seen but never read (red ring).
    if let Some(end) = &rec.end {
        for (places, colour) in [
            (&end.unseen_places_mm, "#e07b00"),
            (&end.out_of_sight_places_mm, "#999"),
        ] {
            for p in places {
                let (x, y) = v.px(p[0] * 1e-3, p[1] * 1e-3);
                let _ = writeln!(
                    out,
                    r#"<rect x="{:.1}" y="{:.1}" width="8" height="8" fill="{colour}" fill-opacity="0.7"/>"#,
                    x - 4.0,
                    y - 4.0
                );
            }
        }
    }
    for p in &rec.unread_marks_at_end {
        let (x, y) = v.px(p[0] * 1e-3, p[1] * 1e-3);
        let _ = writeln!(
            out,
            r##"<circle cx="{x:.1}" cy="{y:.1}" r="9" fill="none" stroke="#d62828" stroke-width="2.5"/>"##
        );
    }
    let end = rec
        .end
        .as_ref()
        .map_or(String::new(), |e| format!("; {}", e.how));
    let verdict = match &failure_of(trial_record) {
        None => "succeeded".to_owned(),
        Some(f) => format!("failed: {f}"),
    };
    let _ = writeln!(
        out,
        r#"<text x="10" y="{:.0}" font-size="14">trial {trial}: {}{} — {} picked, {:.1} s cell time (search {:.1}, QR {:.2}, motion {:.1}, planning {:.3})</text>"#,
        h - 35.0,
        escape(&verdict),
        escape(&end),
        rec.picked.len(),
        rec.cell_time_s,
        rec.time.search_and_measurement_s,
        rec.time.qr_reading_s,
        rec.time.motion_s,
        rec.time.planning_s
    );
    let _ = writeln!(
        out,
        r##"<text x="10" y="{:.0}" fill="#555">grey: true poses; blue dashed: fused estimates, 3σ position ellipse ×100; green/red: approaches done/aborted, ✕ sensor trip; at the end: orange ■ place not looked at, grey ■ out of every view's sight, red ○ mark never read</text>"##,
        h - 15.0
    );
    out.push_str("</svg>\n");
    out
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}
