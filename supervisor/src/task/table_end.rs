//! How the task judges the table clear once nothing known is left: the marks seen that never
//! read, the places a view the hand can take would show that no image has, and the places no
//! such view shows (the cell's blind spots). Certified clear only when the first two are
//! empty; the blind spots are reported either way.

use nalgebra::Vector3;

use super::{TableEnd, Task};
use crate::clearance::KnownBox;
use crate::planning::frames::Transform;
use crate::shown::{self, Facing, Seeing};
use perception::Camera;

/// Two facings this close are at one place (m): the places are 50 mm apart.
const SAME_PLACE_M: f64 = 1e-6;

impl Task<'_> {
    /// The end of the task ([`TableEnd`]), from what the images showed and the views the
    /// hand can take now ([`end_of`]).
    pub(super) fn table_end(&mut self) -> TableEnd {
        let cfg = self.cfg;
        // Ticks between the parts, as the choice of views does ([`Self::views_of_unshown`]).
        let (_, unshown) = self.unshown_now(None);
        let edges = self.edge_views_due();
        let _ = self.link.tick();
        let candidates = self.view_candidates(&unshown, &edges);
        let _ = self.link.tick();
        end_of(
            &cfg.camera,
            &cfg.seeing,
            &self.container_boxes(),
            &unshown,
            &candidates,
            self.unread_unexplained(),
            self.sights.len(),
        )
    }

    /// The marks of the last search seen but never read whose line of sight meets nothing
    /// conveyed: a mark seen on the way to a container's contents (its depth, guessed from
    /// its size, on the table) is of an object conveyed already.
    fn unread_unexplained(&self) -> usize {
        let conveyed: Vec<_> = self.placed.values().flatten().collect();
        self.unreadable_at
            .iter()
            .filter(|p| {
                !self
                    .spots
                    .iter()
                    .filter(|s| (s.point - **p).norm() < 1e-9)
                    .any(|s| conveyed.iter().any(|b| s.explained_by(b)))
            })
            .count()
    }
}

/// The end of a task that took `images`, left `unread` marks seen but never read, and ended
/// with the ways marks may face `unshown` by any image, the hand able to take `candidates`:
/// a way is in sight when one of them shows it past what stands `in_the_way` as a view is chosen for it
/// ([`shown::shows_for_choice`]), so that the views taken before the end would have taken
/// it, their budget allowing.
pub(super) fn end_of(
    camera: &Camera,
    seeing: &Seeing,
    in_the_way: &[KnownBox],
    unshown: &[Facing],
    candidates: &[Transform],
    unread: usize,
    images: usize,
) -> TableEnd {
    let (seeable, blind): (Vec<Facing>, Vec<Facing>) = unshown.iter().partition(|f| {
        candidates
            .iter()
            .any(|v| shown::shows_for_choice(camera, seeing, v, f, in_the_way))
    });
    let unseen_places_mm = places_mm(&seeable);
    let out_of_sight_places_mm = places_mm(&blind);
    let certified_clear = unread == 0 && unseen_places_mm.is_empty();
    let how = if certified_clear {
        format!(
            "certified clear: every place shown by {images} images ({} ways a mark may face, at {} places, out of every view's sight)",
            blind.len(),
            out_of_sight_places_mm.len()
        )
    } else {
        let mut why = Vec::new();
        if unread > 0 {
            why.push(format!("{unread} marks seen but never read"));
        }
        if !unseen_places_mm.is_empty() {
            why.push(format!(
                "{} places a view could show were not looked at",
                unseen_places_mm.len()
            ));
        }
        format!("not certified clear: {}", why.join("; "))
    };
    TableEnd {
        certified_clear,
        how,
        unseen_places_mm,
        out_of_sight_places_mm,
        out_of_sight_facings: blind.len(),
        images,
    }
}

/// The distinct places of `facings`, in mm.
fn places_mm(facings: &[Facing]) -> Vec<[f64; 3]> {
    let mut places: Vec<Vector3<f64>> = Vec::new();
    for f in facings {
        if !places.iter().any(|p| (p - f.point).norm() < SAME_PLACE_M) {
            places.push(f.point);
        }
    }
    places
        .iter()
        .map(|p| [p.x * 1e3, p.y * 1e3, p.z * 1e3])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use perception::geometry::look_at;

    const SEEING: Seeing = Seeing {
        cone_deg: 65.0,
        range_m: (0.15, 0.45),
        border_px: 40.0,
    };

    fn facing(x: f64, normal: Vector3<f64>) -> Facing {
        Facing {
            point: Vector3::new(x, 0.0, 0.06),
            normal,
        }
    }

    #[test]
    fn the_table_is_certified_clear_only_with_nothing_unread_and_nothing_in_sight_unshown() {
        let cam = Camera::pinhole(640, 480, 600.0);
        let up = facing(0.5, Vector3::z());
        // A facing away from the robot, low at the far side: no view below shows it.
        let away = facing(0.8, Vector3::x());
        let above_up = look_at(&Vector3::new(0.48, 0.0, 0.36), &up.point);
        let views = [above_up];
        let clear = end_of(&cam, &SEEING, &[], &[], &views, 0, 9);
        assert!(clear.certified_clear, "{}", clear.how);
        let unseen = end_of(&cam, &SEEING, &[], &[up], &views, 0, 9);
        assert!(!unseen.certified_clear);
        assert_eq!(unseen.unseen_places_mm.len(), 1);
        assert!(
            unseen.how.contains("1 places a view could show"),
            "{}",
            unseen.how
        );
        let blind = end_of(&cam, &SEEING, &[], &[away, away], &views, 0, 9);
        assert!(blind.certified_clear, "{}", blind.how);
        assert_eq!(
            blind.out_of_sight_places_mm.len(),
            1,
            "one place, two facings"
        );
        assert_eq!(blind.out_of_sight_facings, 2);
        let unread = end_of(&cam, &SEEING, &[], &[], &views, 1, 9);
        assert!(!unread.certified_clear);
        assert!(
            unread.how.contains("1 marks seen but never read"),
            "{}",
            unread.how
        );
    }
}
