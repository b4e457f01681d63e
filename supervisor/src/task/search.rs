//! The searches: the search views round the table, the low edge views from beside it, the
//! views of places felt, and the views chosen to show what no image has ([`shown`]); each
//! visited in the order of the shortest tour, every mark seen then looked at.

use std::time::Instant;

use nalgebra::Vector3;

use super::looking::Measured;
use super::sightings::{Spot, Target, collect_targets, kept_spots, refuted_by, triangulate};
use super::tour::shortest_tour;
use super::{Step, Task};
use crate::clearance;
use crate::planning::HandModel;
use crate::planning::frames::Transform;
use crate::views::{EdgeView, edge_views, raise_view, search_views, table_centre, views_of};
use crate::{next_view, shown};

impl Task<'_> {
    /// The point the search views look at.
    fn table_centre(&self) -> Vector3<f64> {
        table_centre(&self.cfg.table)
    }

    /// The edge views ([`edge_views`]) the hand can take, but those looked from since the
    /// last pick in their field.
    pub(super) fn edge_views_due(&self) -> Vec<EdgeView> {
        let cfg = self.cfg;
        let free = cfg.free_space();
        let inv = cfg.hand_from_camera.inverse();
        let moving = clearance::Moving::hand(&HandModel::paper_like(), self.opening());
        // Beside the table stand the containers: a low view there must keep the hand off
        // them too, or its move is refused and the view lost.
        let containers = self.container_boxes();
        edge_views(
            &cfg.table,
            cfg.tuning.edge_view_distance_m,
            cfg.tuning.edge_view_elevation_deg,
            &|c| {
                let hand = c * inv;
                free.contains(moving.corners_at(&hand))
                    && clearance::pose_clear(&moving, &hand, &containers, cfg.tuning.clearance_m)
            },
        )
        .into_iter()
        .filter(|e| !self.edges_seen.iter().any(|p| p.same_as(e)))
        .collect()
    }

    /// Search: every viewpoint, then centre on and measure every mark seen.
    pub(super) fn search(&mut self) -> Step<()> {
        self.search_at(Looks::Table)
    }

    /// [`Self::search`], or only the views of a place (a look before the hand goes down
    /// there) or the views given, keeping what the last search found.
    pub(super) fn search_at(&mut self, looks: Looks) -> Step<()> {
        let (elevation_deg, distance_m) = (
            self.cfg.tuning.search_elevation_deg,
            self.cfg.tuning.search_distance_m,
        );
        let unknown_top_m = self.cfg.tuning.unknown_top_m;
        tracing::debug!("timing: search at {elevation_deg}° ({looks:?})");
        let kind = match &looks {
            Looks::Table => "table",
            Looks::Around(_) => "around",
            Looks::Views(_) => "chosen views",
        };
        let spent_before = self.rec.time.search_and_measurement_s;
        let frames_before = self.rec.frames;
        let whole_table = matches!(looks, Looks::Table);
        let restarts = self.rec.perception_restarts;
        // Objects measured in an earlier search (they stand where they stood) need no more
        // looks; a search after a pick is for what it may have uncovered.
        let known_before: Vec<String> = self.estimates.keys().cloned().collect();
        let hand_lowest_z = self.hand_lowest_z();
        let mut views: Vec<Transform> = Vec::new();
        let mut edges_looked: Vec<EdgeView> = Vec::new();
        if let Looks::Around(p) = looks {
            let c = Vector3::new(p.x, p.y, p.z.min(0.1));
            views.extend(
                views_of(&p, elevation_deg, distance_m)
                    .iter()
                    .map(|v| raise_view(v, &c, &hand_lowest_z, unknown_top_m)),
            );
        } else if let Looks::Views(given) = looks {
            views = given;
        } else {
            // A mark looked at and still unread is evidence of an object until a conveyed
            // one explains it: one the table views do not see again still stands there (a
            // bottle whose one mark faced only the looks of an earlier round: forgetting it
            // took the hand down into it, `scene_10188_…` in tests/tests/scenes.rs). The
            // other spots are seen afresh (a spot's place is a guess along its line of sight).
            // Only what may stand on the table is to be found there.
            let free = self.cfg.free_space();
            let spots: Vec<Spot> = std::mem::take(&mut self.spots)
                .into_iter()
                .filter(|s| free.may_hold(&s.point))
                .collect();
            let unread: Vec<Vector3<f64>> = self.unreadable_at.drain(..).collect();
            self.spots = kept_spots(spots, &unread, &self.picked_boxes);
            // Those are unread marks still, at the end too.
            self.unreadable_at = self.spots.iter().map(|s| s.point).collect();
            views.extend(
                search_views(&self.cfg.table, elevation_deg, distance_m)
                    .iter()
                    .map(|v| raise_view(v, &self.table_centre(), &hand_lowest_z, unknown_top_m)),
            );
            // The views from the table's centre look steeply down at the strips along its
            // edges (raised over the unknown top there): a mark there facing out of the
            // table is too oblique. Low views from the free space beside the edges look at
            // them: all of them at the first search. Those where something was picked since
            // (it may have hidden a mark there) are looked from again only where they show
            // what no image has since, among the views chosen once nothing known is left
            // ([`Self::search_unshown`]): taking them all again cost 15–30 s a trial.
            if !self.edges_taken {
                for e in self.edge_views_due() {
                    views.push(e.robot_from_camera);
                    edges_looked.push(e);
                }
            }
        }
        // And of every place a sensor saw something not known.
        let felt: Vec<Vector3<f64>> = (self.felt.iter().copied())
            .filter(|p| !self.explained(p))
            .collect();
        self.felt = felt;
        for f in self.felt.iter().filter(|_| whole_table) {
            let c = Vector3::new(f.x, f.y, f.z.min(0.1));
            views.extend(
                views_of(f, elevation_deg, distance_m)
                    .iter()
                    .map(|v| raise_view(v, &c, &hand_lowest_z, unknown_top_m)),
            );
        }
        // Visited in the order of the shortest tour from where the hand is.
        let views: Vec<Transform> = match self.hand_pose() {
            Some(now) => {
                let inv = self.cfg.hand_from_camera.inverse();
                let hands: Vec<Transform> = views.iter().map(|v| v * inv).collect();
                shortest_tour(&now, &hands)
                    .into_iter()
                    .map(|k| views[k])
                    .collect()
            }
            None => views,
        };
        let mut targets: Vec<Target> = Vec::new();
        for view in &views {
            if !self.camera_to(view)? {
                continue;
            }
            let reports = self.capture(1, 1.0)?;
            self.absorb_perception();
            for r in &reports {
                let seen = &r.sightings[..(r.sightings_len as usize).min(r.sightings.len())];
                tracing::debug!(
                    "search view at {:?}: {:?}",
                    view.translation.vector.as_slice(),
                    seen.iter()
                        .map(|s| if s.read == 1 {
                            format!("{} #{}", s.object_name.as_str(), s.mark_index)
                        } else {
                            format!("unread at {:?} ({})", s.centre_px, s.reason.as_str())
                        })
                        .collect::<Vec<_>>()
                );
            }
            let mut found = Vec::new();
            let mut spots = std::mem::take(&mut self.spots);
            for r in &reports {
                let in_bin = |p: &Vector3<f64>| self.in_container(p);
                let free = self.cfg.free_space();
                let on_table = |p: &Vector3<f64>| free.may_hold(p);
                collect_targets(
                    r,
                    &self.cfg.camera,
                    &self.cfg.table_marks_m,
                    &in_bin,
                    &on_table,
                    &mut found,
                    &mut spots,
                );
            }
            // A spot kept from an earlier search that a view along its line of sight no
            // longer sees was not an object's mark (or its object is gone).
            let camera = &self.cfg.camera;
            let (kept, refuted): (Vec<Spot>, Vec<Spot>) = spots
                .into_iter()
                .partition(|s| !reports.iter().any(|r| refuted_by(s, r, camera)));
            self.spots = kept;
            if !refuted.is_empty() {
                self.unreadable_at
                    .retain(|p| !refuted.iter().any(|s| (s.point - p).norm() < 1e-9));
            }
            // What lies in a container was conveyed already.
            let in_bin = |p: &Vector3<f64>| self.in_container(p);
            targets.extend(found.into_iter().filter(|t| !in_bin(&t.point)));
            let spots = std::mem::take(&mut self.spots);
            self.spots = spots
                .into_iter()
                .filter(|p| !self.in_container(&p.point))
                .collect();
        }
        // An unread mark seen from two views is where their lines of sight meet (its depth
        // from its size is rough: a mark cut off at the image's edge, or seen obliquely,
        // looks small and far).
        let moved = triangulate(&mut targets);
        for s in &mut self.spots {
            if let Some((_, to)) = moved
                .iter()
                .find(|(from, _)| (from - s.point).norm() < 1e-9)
            {
                s.point = *to;
                s.depth_m = (to - s.eye).norm();
            }
        }
        // Centre on each target, merging duplicates; the read ones first (the objects they
        // fuse explain unread marks of theirs).
        targets.sort_by_key(|t| t.object.is_none());
        for (name, e) in &self.estimates {
            let c = &e.covariance;
            tracing::debug!(
                "estimate of {name}: σ {:.3?} mm, {:.3?}°",
                (0..3).map(|k| c[k * 7].sqrt() * 1e3).collect::<Vec<_>>(),
                (3..6)
                    .map(|k| c[k * 7].sqrt().to_degrees())
                    .collect::<Vec<_>>()
            );
        }
        let mut measured: Vec<Vector3<f64>> = Vec::new();
        for target in targets {
            let (point, object) = (target.point, &target.object);
            if measured.iter().any(|m| (m - point).norm() < 0.03) {
                tracing::debug!("target at {:?}: looked at already", point.as_slice());
                continue;
            }
            measured.push(point);
            // An object already fused from two marks or more needs no more looks.
            if object.as_ref().is_some_and(|o| {
                known_before.contains(o)
                    || self.estimates.get(o).is_some_and(|e| e.marks_used_len >= 2)
            }) {
                tracing::debug!("target at {:?}: {object:?} known", point.as_slice());
                continue;
            }
            // An unread sighting of a mark read before, of an object known precisely
            // already: nothing more to learn from it.
            if object.is_none()
                && self
                    .spots
                    .iter()
                    .any(|s| (s.point - point).norm() < 1e-9 && self.known_mark_seen(s))
            {
                tracing::debug!(
                    "unread at {:?}: a mark read before, not looked at again",
                    point.as_slice()
                );
                continue;
            }
            match self.look_at_target(&target)? {
                Measured::Unread => {
                    self.unreadable_at.push(point);
                }
                // The mark seen there is read now: what it says replaces the spot.
                Measured::Read if target.object.is_none() => {
                    self.spots.retain(|s| (s.point - point).norm() > 1e-9);
                }
                _ => {}
            }
        }
        if self.rec.perception_restarts != restarts {
            // Perception restarted mid-search: search again with a fresh fusion.
            return self.search();
        }
        self.edges_taken |= !edges_looked.is_empty();
        self.edges_seen.extend(edges_looked);
        tracing::debug!(
            "cost: search ({kind}, {elevation_deg}°): {} views, {} frames, {:.1} s cell",
            views.len(),
            self.rec.frames - frames_before,
            self.rec.time.search_and_measurement_s - spent_before
        );
        Ok(())
    }

    /// Looks from views that show marks no image has shown yet ([`shown`]): up to the cell's
    /// `unshown_views_per_search` of them, `unshown_views_per_trial` in all, each showing at
    /// least `min_gain` such marks ([`shown::facings`]: 13 a place). Were any taken?
    pub(super) fn search_unshown(&mut self, min_gain: usize) -> Step<bool> {
        let budget = self
            .cfg
            .tuning
            .unshown_views_per_trial
            .saturating_sub(self.unshown_views);
        if budget == 0 {
            return Ok(false);
        }
        // On the whole table, the low views from beside its edges due again are candidates too.
        let edges = self.edge_views_due();
        let Some(views) = self.views_of_unshown(
            None,
            &edges,
            budget.min(self.cfg.tuning.unshown_views_per_search),
            min_gain,
        ) else {
            return Ok(false);
        };
        if views.is_empty() {
            return Ok(false);
        }
        self.unshown_views += views.len();
        // An edge view chosen is looked from again: not due until the next pick in its field.
        self.edges_seen.extend(edges.into_iter().filter(|e| {
            views.iter().any(|v| {
                (v.translation.vector - e.robot_from_camera.translation.vector).norm() < 1e-9
            })
        }));
        self.search_at(Looks::Views(views))?;
        Ok(true)
    }

    /// Up to `max` views ([`next_view::next_best_views`], each showing at least `min_gain`)
    /// of the marks no image has shown — on the whole table, or within the cell's
    /// `unshown_near_standoff_m` of `near` (horizontally) — from the views the hand can
    /// take: on the grid over the table, the `edges`, and aimed at those marks
    /// ([`next_view::aimed_views`]). `None` when there are no such marks, empty when no view
    /// shows them.
    pub(super) fn views_of_unshown(
        &mut self,
        near: Option<&Vector3<f64>>,
        edges: &[EdgeView],
        max: usize,
        min_gain: usize,
    ) -> Option<Vec<Transform>> {
        let t = Instant::now();
        let cfg = self.cfg;
        // The choice takes a second or more in a debug build: the heartbeat goes on only
        // while the task ticks (`PROGRESS_BOUND`), so it ticks between its parts.
        let _ = self.link.tick();
        let (all, unshown) = self.unshown_now(near);
        let _ = self.link.tick();
        let candidates = self.view_candidates(&unshown, edges);
        let _ = self.link.tick();
        let views = if unshown.is_empty() {
            Vec::new()
        } else {
            let camera_now = self.hand_pose().map(|h| h * cfg.hand_from_camera);
            let cost = next_view::MotionCost {
                speed_m_s: cfg.tuning.speed_m_s,
                turn_rad_s: VIEW_TURN_RAD_S,
                per_view_s: VIEW_CAPTURE_S,
            };
            let walls = self.container_boxes();
            let shows = |v: &Transform, f: &shown::Facing| {
                shown::shows_for_choice(&cfg.camera, &cfg.seeing, v, f, &walls)
            };
            next_view::next_best_views(
                &unshown,
                &candidates,
                &shows,
                camera_now.as_ref(),
                &cost,
                next_view::Wanted { max, min_gain },
            )
        };
        self.rec.time.planning_s += t.elapsed().as_secs_f64();
        tracing::debug!(
            "{} of {all} marks unshown by {} images; {} candidate views, {} chosen ({:.0} ms)",
            unshown.len(),
            self.sights.len(),
            candidates.len(),
            views.len(),
            t.elapsed().as_secs_f64() * 1e3
        );
        (!unshown.is_empty()).then_some(views)
    }

    /// The places and facings a mark may have on the table ([`shown::facings`]; within the
    /// cell's `unshown_near_standoff_m` of `near`, horizontally, if given; none in a known
    /// object's box): how many, and those no image has shown.
    pub(super) fn unshown_now(&self, near: Option<&Vector3<f64>>) -> (usize, Vec<shown::Facing>) {
        let cfg = self.cfg;
        let mut all = shown::facings(&cfg.table);
        if let Some(p) = near {
            all.retain(|f| (f.point - p).xy().norm() < cfg.tuning.unshown_near_standoff_m);
        }
        let standing = self.object_boxes();
        // No other object's mark is in (or at) one that is known.
        all.retain(|f| !standing.iter().any(|b| shown::within(b, &f.point, 0.02)));
        // What stands in the way of a line of sight: the objects on the table, and the
        // containers' walls and what stands in them (a mark beside a container, seen from
        // over it, is behind its wall: random scene 47187, a juice pack never read and the
        // table certified clear).
        let mut in_the_way = standing;
        in_the_way.extend(self.container_boxes());
        let unshown = shown::unshown(
            &cfg.camera,
            &cfg.seeing,
            &all,
            &self.sights,
            &self.picked_boxes,
            &in_the_way,
        );
        (all.len(), unshown)
    }

    /// The views the hand can take that may show some of `unshown`: on the grid over the
    /// table ([`shown::candidate_views`]), the `edges`, and aimed at them
    /// ([`next_view::aimed_views`]).
    pub(super) fn view_candidates(
        &self,
        unshown: &[shown::Facing],
        edges: &[EdgeView],
    ) -> Vec<Transform> {
        let cfg = self.cfg;
        let inv = cfg.hand_from_camera.inverse();
        let moving = clearance::Moving::hand(&HandModel::paper_like(), self.opening());
        let containers = self.container_boxes();
        let free = cfg.free_space();
        let may_take = |c: &Transform| {
            let hand = c * inv;
            cfg.in_workspace(&hand)
                && hand.translation.z >= cfg.min_view_hand_z_m
                && (moving.lowest_z(&hand) >= free.unknown_top_m
                    || free.contains(moving.corners_at(&hand)))
                && clearance::pose_clear(&moving, &hand, &containers, cfg.tuning.clearance_m)
        };
        let mut candidates = shown::candidate_views(
            &cfg.table,
            cfg.tuning.unshown_view_distance_m,
            &cfg.tuning.unshown_view_elevations_deg,
            &may_take,
        );
        candidates.extend(edges.iter().map(|e| e.robot_from_camera));
        candidates.extend(next_view::aimed_views(unshown, &cfg.seeing, &may_take));
        candidates
    }
}

/// How fast the camera turns between views, for the choice of views (rad/s): the arm's
/// free moves turn the hand at about this rate while it travels.
const VIEW_TURN_RAD_S: f64 = 1.5;
/// The time a view takes besides the move to it (s): the image and its settling.
const VIEW_CAPTURE_S: f64 = 0.5;

/// What a search looks at.
#[derive(Debug)]
pub(super) enum Looks {
    /// The whole table: the search views, the edge views when due, and the places felt.
    Table,
    /// The views of one place.
    Around(Vector3<f64>),
    /// These camera poses.
    Views(Vec<Transform>),
}
