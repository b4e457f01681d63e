//! The planner: order the objects, check every candidate of every object, rank the free
//! ones, and assemble the plan.

use super::error::SceneError;
use super::grasp::check_candidate;
use super::order::{SweepFrame, conveyance_order};
use super::scene::Scene;
use super::sensing::plan_approach;
use super::types::{ObjectPlan, ObstacleRef, OrderRule, Plan, Refusal, RefusalReason, SweepInfo};
use super::world::World;

/// Plans the scene. Pure: no I/O, deterministic, allocation only for the output.
///
/// # Errors
/// The scene fails [`Scene::validate`].
pub fn plan(scene: &Scene) -> Result<Plan, SceneError> {
    scene.validate()?;
    let world = World::build(scene);
    let frame = SweepFrame::new(&scene.table);
    let keys: Vec<(f64, f64)> = scene.objects.iter().map(|o| frame.key(o)).collect();
    let threshold = scene
        .config
        .overlap_threshold_m
        .unwrap_or_else(|| scene.hand.width_m());

    let mut objects = Vec::with_capacity(scene.objects.len());
    for (index, over) in conveyance_order(&keys, threshold) {
        let (sweep_m, top_m) = keys.get(index).copied().unwrap_or_default();
        let rule = if over.is_empty() {
            OrderRule::Nearest
        } else {
            OrderRule::HigherTop {
                over: over
                    .iter()
                    .filter_map(|&i| scene.objects.get(i))
                    .map(|o| o.name.clone())
                    .collect(),
            }
        };
        objects.push(plan_object(scene, &world, index, sweep_m, top_m, rule));
    }

    let pick_sequence: Vec<usize> = (0..objects.len())
        .filter(|&i| objects.get(i).is_some_and(|o| o.chosen.is_some()))
        .collect();
    let deferred: Vec<usize> = (0..objects.len())
        .filter(|&i| objects.get(i).is_some_and(|o| o.chosen.is_none()))
        .collect();
    // A deferred object blocked by objects taken before it can be retried after them.
    for &d in &deferred {
        let earlier: Vec<String> = objects
            .get(d)
            .map(|o| {
                o.blocked_by
                    .iter()
                    .filter_map(|b| match b {
                        ObstacleRef::Object { name, .. } => Some(name.clone()),
                        _ => None,
                    })
                    .filter(|name| {
                        pick_sequence
                            .iter()
                            .any(|&p| objects.get(p).is_some_and(|o| &o.name == name))
                    })
                    .collect()
            })
            .unwrap_or_default();
        if let Some(o) = objects.get_mut(d) {
            o.retry_after = earlier;
        }
    }
    Ok(Plan {
        scene: scene.name.clone(),
        sweep: SweepInfo {
            table_axis: frame.axis_label.to_string(),
            direction_robot: [frame.direction.x, frame.direction.y, frame.direction.z],
            overlap_threshold_m: threshold,
        },
        next_pick: pick_sequence.first().copied(),
        search_again: !scene.unseen.is_empty() || !deferred.is_empty(),
        unseen_regions: scene.unseen.iter().map(|u| u.name.clone()).collect(),
        objects,
        pick_sequence,
        deferred,
    })
}

fn plan_object(
    scene: &Scene,
    world: &World,
    index: usize,
    sweep_m: f64,
    top_m: f64,
    order_rule: OrderRule,
) -> ObjectPlan {
    let Some(object) = scene.objects.get(index) else {
        return ObjectPlan {
            object: index,
            name: String::new(),
            storage: String::new(),
            sweep_m,
            top_m,
            order_rule,
            chosen: None,
            fallbacks: Vec::new(),
            refused: Vec::new(),
            blocked_by: Vec::new(),
            retry_after: Vec::new(),
        };
    };
    let mut free = Vec::with_capacity(object.candidates.len());
    let mut refused = Vec::new();
    for (ci, candidate) in object.candidates.iter().enumerate() {
        match check_candidate(scene, world, index, candidate) {
            Ok(geom) => free.push(plan_approach(scene, world, index, ci, candidate, &geom)),
            Err(reason) => refused.push(Refusal {
                candidate: ci,
                candidate_name: candidate.name.clone(),
                reason,
            }),
        }
    }
    // Stable: within a coverage class the user's order stands.
    free.sort_by_key(|a| a.coverage_class);
    let mut free = free.into_iter();
    let chosen = free.next();
    let fallbacks: Vec<_> = free.collect();
    let mut blocked_by: Vec<ObstacleRef> = Vec::new();
    if chosen.is_none() {
        for r in &refused {
            if let RefusalReason::Collision { obstacle, .. } = &r.reason
                && !blocked_by.contains(obstacle)
            {
                blocked_by.push(obstacle.clone());
            }
        }
    }
    ObjectPlan {
        object: index,
        name: object.name.clone(),
        storage: object.storage.clone(),
        sweep_m,
        top_m,
        order_rule,
        chosen,
        fallbacks,
        refused,
        blocked_by,
        retry_after: Vec::new(),
    }
}
