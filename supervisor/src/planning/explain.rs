//! The plan as text a person can read (`cell plan --config CELL.toml --scene SCENE.toml`).

use std::fmt::Write;

use super::types::{
    Approach, CoverageClass, ObjectPlan, OrderRule, PathPoint, Plan, RefusalReason, WorkspaceLimit,
};

fn mm(v: f64) -> String {
    format!("{:.0} mm", v * 1000.0)
}

fn point_mm(p: &[f64; 3]) -> String {
    format!(
        "({:.0}, {:.0}, {:.0}) mm",
        p[0] * 1e3,
        p[1] * 1e3,
        p[2] * 1e3
    )
}

fn at(p: &PathPoint) -> String {
    match p {
        PathPoint::Standoff => "at the standoff".to_string(),
        PathPoint::Approach { fraction } => format!("{:.0}% along the approach", fraction * 100.0),
        PathPoint::Grasp => "at the grasp pose".to_string(),
    }
}

fn sensor_list(mask: u32) -> String {
    let ids: Vec<String> = (0..32)
        .filter(|i| mask & (1 << i) != 0)
        .map(|i| i.to_string())
        .collect();
    if ids.is_empty() {
        "none".to_string()
    } else {
        ids.join(",")
    }
}

/// One line describing a refusal.
pub fn describe_refusal(reason: &RefusalReason) -> String {
    match reason {
        RefusalReason::JawOpening { opening_m, max_m } => {
            format!(
                "jaw opening {} exceeds the hand's {}",
                mm(*opening_m),
                mm(*max_m)
            )
        }
        RefusalReason::Workspace {
            limit,
            at: p,
            value,
            bound,
        } => match limit {
            WorkspaceLimit::Tilt => format!(
                "approach tilted {:.0}° from straight down; the arm allows {:.0}°",
                value.to_degrees(),
                bound.to_degrees()
            ),
            WorkspaceLimit::ReachMax => {
                format!("out of reach {}: {} > {}", at(p), mm(*value), mm(*bound))
            }
            WorkspaceLimit::ReachMin => {
                format!(
                    "too close to the robot {}: {} < {}",
                    at(p),
                    mm(*value),
                    mm(*bound)
                )
            }
            WorkspaceLimit::ZMin => format!("too low {}: z {} < {}", at(p), mm(*value), mm(*bound)),
            WorkspaceLimit::ZMax => {
                format!("too high {}: z {} > {}", at(p), mm(*value), mm(*bound))
            }
        },
        RefusalReason::Collision {
            hand_part,
            obstacle,
            at: p,
            hand_origin_m,
            only_with_uncertainty,
            inflation_m,
        } => {
            let inflation = inflation_m.iter().fold(0.0f64, |a, b| a.max(*b));
            let why = if *only_with_uncertainty {
                format!(
                    " (only its uncertainty inflation, up to {}, is hit: the nominal box is clear)",
                    mm(inflation)
                )
            } else {
                String::new()
            };
            format!(
                "{} hits {} {}, hand at {}{}",
                hand_part.label(),
                obstacle.describe(),
                at(p),
                point_mm(hand_origin_m),
                why
            )
        }
    }
}

fn describe_approach(a: &Approach) -> String {
    let p = a.robot_from_hand_grasp.translation_m;
    let coverage = match a.coverage_class {
        CoverageClass::Covered => "sensors cover the approach".to_string(),
        CoverageClass::CoveredWhenSlow => "sensors cover the approach only when slowed".to_string(),
        CoverageClass::NotCovered => format!(
            "NOT fully covered: {} of {} columns blind deeper than allowed, worst {} ahead of the {} at {} (hand frame); approach slowed",
            a.coverage.uncovered_samples,
            a.coverage.samples,
            mm(a.coverage.worst_blind_depth_m),
            a.coverage.worst_part.label(),
            point_mm(&a.coverage.worst_point_hand_m),
        ),
    };
    let mut s = format!(
        "'{}' (jaw {}): standoff → grasp at {}, {} mm/s, watch sensors {} (mask {:#04x}), trip {}; {} ({:.0}% of the volume seen in time)",
        a.candidate_name,
        mm(a.jaw_opening_m),
        point_mm(&p),
        (a.speed_m_s * 1000.0).round(),
        sensor_list(a.watched_sensors),
        a.watched_sensors,
        mm(a.trip_distance_m),
        coverage,
        a.coverage.covered_fraction * 100.0,
    );
    for u in &a.unwatched {
        let _ = write!(
            s,
            "; sensor {} '{}' not watched: it would see {}",
            u.sensor,
            u.name,
            u.sees.describe()
        );
    }
    s
}

fn describe_object(out: &mut String, rank: usize, o: &ObjectPlan) {
    let rule = match &o.order_rule {
        OrderRule::Nearest => "met first by the sweep line".to_string(),
        OrderRule::HigherTop { over } => format!(
            "overlaps {} within the threshold and its top is higher",
            over.iter()
                .map(|n| format!("'{n}'"))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let _ = writeln!(
        out,
        "{rank}. '{}' → container '{}': sweep {}, top {} ({rule})",
        o.name,
        o.storage,
        mm(o.sweep_m),
        mm(o.top_m)
    );
    match &o.chosen {
        Some(a) => {
            let _ = writeln!(out, "   chosen: {}", describe_approach(a));
        }
        None => {
            let blockers: Vec<String> = o.blocked_by.iter().map(|b| b.describe()).collect();
            let _ = writeln!(
                out,
                "   no free candidate: skipped for the next object (blocked by {})",
                if blockers.is_empty() {
                    "limits".to_string()
                } else {
                    blockers.join(", ")
                }
            );
            if !o.retry_after.is_empty() {
                let _ = writeln!(
                    out,
                    "   plan again after {} is taken",
                    o.retry_after.join(", ")
                );
            }
        }
    }
    for (i, a) in o.fallbacks.iter().enumerate() {
        let _ = writeln!(out, "   fallback {}: {}", i + 1, describe_approach(a));
    }
    for r in &o.refused {
        let _ = writeln!(
            out,
            "   refused '{}': {}",
            r.candidate_name,
            describe_refusal(&r.reason)
        );
    }
}

/// The whole plan as text.
pub fn explain(plan: &Plan) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "Plan for scene '{}': {} known object(s), {} unseen region(s).",
        plan.scene,
        plan.objects.len(),
        plan.unseen_regions.len()
    );
    let _ = writeln!(
        out,
        "Conveyance order: sweep line moving away from the robot along table {}, overlap threshold {}.",
        plan.sweep.table_axis,
        mm(plan.sweep.overlap_threshold_m)
    );
    for (i, o) in plan.objects.iter().enumerate() {
        describe_object(&mut out, i + 1, o);
    }
    match plan.next_pick.and_then(|i| plan.objects.get(i)) {
        Some(o) => {
            let _ = writeln!(
                out,
                "Next pick: '{}'. Pick sequence: {}.",
                o.name,
                plan.pick_names().join(" → ")
            );
        }
        None => {
            let _ = writeln!(out, "Nothing can be picked now.");
        }
    }
    if plan.search_again {
        let mut why = Vec::new();
        if !plan.unseen_regions.is_empty() {
            why.push(format!(
                "unseen space may hide objects ({})",
                plan.unseen_regions
                    .iter()
                    .map(|n| format!("'{n}'"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ));
        }
        if !plan.deferred.is_empty() {
            why.push(format!("{} object(s) deferred", plan.deferred.len()));
        }
        let _ = writeln!(
            out,
            "Search the table again after these picks: {}.",
            why.join("; ")
        );
    }
    out
}
