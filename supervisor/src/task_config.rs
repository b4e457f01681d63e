//! The task's settings: what the cell file says, in the form the task uses.

use std::collections::BTreeMap;

use nalgebra::Vector3;

use crate::cell_file::{Cell, Tuning};
pub use crate::drops::Bin;
use crate::drops::Packing;
use crate::planning::frames::Transform;
use crate::planning::{PlannerConfig, Table};
use crate::shown::Seeing;
use crate::views::FreeSpace;

/// The workspace the supervisor moves the hand origin in is the controller's less this on
/// every side (mm): a move near the edge of the controller's is not refused for the arm's
/// overshoot or the feedback's noise.
const WORKSPACE_INSET_MM: f64 = 20.0;

/// Fixed settings of the task (the cell's configuration, not the scene's truth).
#[derive(Debug, Clone)]
pub struct TaskConfig {
    /// The supervisor's tuning from the cell file (SI).
    pub tuning: Tuning,
    /// The hand-eye calibration `T_hand_camera`.
    pub hand_from_camera: Transform,
    /// The table (from its configuration; its marks could refine it).
    pub table: Table,
    /// Containers by name, each with its own geometry (square with the robot's axes).
    pub containers: BTreeMap<String, Bin>,
    /// Centres of the table's own marks (robot frame), from its description.
    pub table_marks_m: Vec<Vector3<f64>>,
    /// Where the hand starts and ends.
    pub home: Transform,
    /// Planner tunables (approach speeds).
    pub planner: PlannerConfig,
    /// Frames per measurement (paper §3.2).
    pub frames_per_view: u32,
    /// Height of every transit between poses (m).
    pub safe_z_m: f64,
    /// The camera model (to turn an unread mark's pixel into a direction).
    pub camera: perception::Camera,
    /// Cell time per wall time.
    pub time_scale: f64,
    /// The controller's workspace for the hand origin less `WORKSPACE_INSET_MM`: min and
    /// max corner (m, robot frame). A move out of it is not tried.
    pub workspace_m: ([f64; 3], [f64; 3]),
    /// Lowest hand origin of a measuring view (m).
    pub min_view_hand_z_m: f64,
    /// When an image shows a mark ([`crate::shown`]).
    pub seeing: Seeing,
    /// How objects are packed into the containers.
    pub packing: Packing,
    /// Search and plan, print the plan, move nothing but the search views.
    pub dry_run: bool,
}

impl TaskConfig {
    /// The task's settings from a cell file: the layout, the calibrations and the tuning
    /// the cell states.
    pub fn from_cell(cell: &Cell) -> TaskConfig {
        let t = &cell.tuning;
        let planner = PlannerConfig {
            approach_speed_m_s: t.approach_speed_m_s,
            slow_speed_m_s: t.slow_speed_m_s,
            standoff_m: t.standoff_m,
            ..PlannerConfig::default()
        };
        let cs = &cell.containers;
        let limits = &cell.controller.limits;
        let workspace_m = (
            limits
                .workspace_min_mm
                .map(|v| (v + WORKSPACE_INSET_MM) / 1e3),
            limits
                .workspace_max_mm
                .map(|v| (v - WORKSPACE_INSET_MM) / 1e3),
        );
        TaskConfig {
            tuning: *t,
            hand_from_camera: cell.camera.flange_from_camera,
            table: cell.table,
            containers: cs.iter().map(|c| (c.name.clone(), Bin::of(c))).collect(),
            table_marks_m: cell.table_marks_m(),
            home: cell.home,
            planner,
            frames_per_view: cell.perception.frames_per_view,
            safe_z_m: t.safe_height_m,
            camera: cell.camera.intrinsics,
            time_scale: cell.time_scale(),
            workspace_m,
            min_view_hand_z_m: t.min_view_hand_height_m,
            seeing: Seeing {
                cone_deg: t.seen_cone_deg,
                range_m: (t.seen_range_m[0], t.seen_range_m[1]),
                border_px: t.seen_border_px,
            },
            packing: Packing {
                wall_gap_m: t.drop_wall_gap_m,
                placed_gap_m: t.drop_placed_gap_m,
                over_rim_m: t.drop_over_rim_m,
                clearance_m: t.clearance_m,
            },
            dry_run: false,
        }
    }

    /// The space known free before anything is known of what stands on the table.
    pub fn free_space(&self) -> FreeSpace {
        FreeSpace {
            table: self.table,
            unknown_top_m: self.tuning.unknown_top_m,
        }
    }

    /// Is the hand's origin at `hand` inside [`Self::workspace_m`] (a move there is not
    /// refused)?
    pub fn in_workspace(&self, hand: &Transform) -> bool {
        let v = hand.translation.vector;
        let (lo, hi) = self.workspace_m;
        (0..3).all(|k| v[k] >= lo[k] && v[k] <= hi[k])
    }

    /// Is `p` in the space over one of the containers (with a margin), up to where what
    /// stands in it could reach? Not over the table's footprint: the containers stand
    /// beside it, and the margin round them reaches over its edge, where an unread mark of
    /// an object at the edge would be taken for something conveyed and never looked at.
    pub fn in_container(&self, p: &Vector3<f64>) -> bool {
        if self.table.over_footprint(p).is_some() {
            return false;
        }
        self.containers.values().any(|b| {
            let c = b.rim;
            (p.x - c.x).abs() < b.half_m[0] + 0.03
                && (p.y - c.y).abs() < b.half_m[1] + 0.03
                && p.z > c.z - b.depth_m - 0.02
                && p.z < c.z + 0.25
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper_config() -> TaskConfig {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../cells/paper.toml");
        TaskConfig::from_cell(&Cell::load(&path).expect("cells/paper.toml"))
    }

    #[test]
    fn the_paper_cell_gives_the_tasks_settings() {
        let cfg = paper_config();
        assert_eq!(cfg.containers.len(), 2);
        let bin = cfg.containers["bin_a"];
        assert!(
            (bin.rim - Vector3::new(0.42, 0.38, 0.10)).norm() < 1e-12,
            "{}",
            bin.rim
        );
        assert!((bin.depth_m - 0.10).abs() < 1e-12);
        assert_eq!(bin.half_m, [0.12, 0.12]);
        assert_eq!(cfg.table_marks_m.len(), 4);
        assert!((cfg.planner.standoff_m - 0.060).abs() < 1e-12);
        assert!(!cfg.dry_run);
    }

    #[test]
    fn the_cells_tuning_reaches_the_tasks_settings() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../cells/paper.toml");
        let mut cell = Cell::load(&path).expect("cells/paper.toml");
        cell.tuning.unknown_top_m = 0.25;
        cell.tuning.seen_range_m = [0.2, 0.5];
        cell.tuning.drop_over_rim_m = 0.05;
        cell.tuning.clearance_m = 0.008;
        let cfg = TaskConfig::from_cell(&cell);
        assert_eq!(cfg.free_space().unknown_top_m, 0.25);
        assert_eq!(cfg.seeing.range_m, (0.2, 0.5));
        assert_eq!(cfg.packing.over_rim_m, 0.05);
        assert_eq!(cfg.packing.clearance_m, 0.008);
        assert_eq!(cfg.tuning.clearance_m, 0.008);
    }

    #[test]
    fn the_workspace_is_the_controllers_less_a_margin() {
        let cfg = paper_config();
        // The controller's default limits: ±900 mm, z from -50 to 1000 mm.
        assert_eq!(cfg.workspace_m, ([-0.88, -0.88, -0.03], [0.88, 0.88, 0.98]));
        let at = |x: f64, z: f64| Transform::translation(x, 0.0, z);
        assert!(cfg.in_workspace(&at(0.87, 0.5)));
        assert!(!cfg.in_workspace(&at(0.89, 0.5)));
        assert!(!cfg.in_workspace(&at(0.5, -0.04)));
    }

    #[test]
    fn the_space_over_a_container_is_in_it_but_not_over_the_table_beside_it() {
        let mut cfg = paper_config();
        let t = cfg.table;
        // A container standing close beside the table's +y edge: its margin reaches over it.
        let edge = (t.robot_from_table * nalgebra::Point3::new(0.2, t.size_m[1], 0.0)).coords;
        let mut bin = cfg.containers["bin_a"];
        let rim = edge + Vector3::new(0.0, bin.half_m[1] + 0.01, 0.1);
        bin.rim = rim;
        cfg.containers = BTreeMap::from([("near".to_owned(), bin)]);
        assert!(cfg.in_container(&rim));
        assert!(cfg.in_container(&(rim + Vector3::new(0.0, 0.0, 0.1))));
        assert!(
            !cfg.in_container(&(rim + Vector3::new(0.0, 0.0, 0.4))),
            "far above"
        );
        let beside = edge + Vector3::new(0.0, 0.005, 0.05);
        assert!(cfg.in_container(&beside), "in the margin, off the table");
        let on_table = edge + Vector3::new(0.0, -0.005, 0.05);
        assert!(
            !cfg.in_container(&on_table),
            "in the margin, but over the table"
        );
    }
}
