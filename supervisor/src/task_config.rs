//! The task's settings: what the cell file says, in the form the task uses.

use std::collections::BTreeMap;

use nalgebra::Vector3;

use crate::cell_file::Cell;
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
    /// Free-motion speed (m/s).
    pub speed_m_s: f64,
    /// Planner tunables (approach speeds).
    pub planner: PlannerConfig,
    /// Frames per measurement (paper §3.2).
    pub frames_per_view: u32,
    /// Distance of the camera from a mark when centred on it (m).
    pub centre_distance_m: f64,
    /// Height of every transit between poses (m).
    pub safe_z_m: f64,
    /// The camera model (to turn an unread mark's pixel into a direction).
    pub camera: perception::Camera,
    /// Cell time per wall time.
    pub time_scale: f64,
    /// Exposure and transfer time charged per frame in cell time (s).
    pub frame_time_s: f64,
    /// Most search rounds (search → pick) before the trial gives up.
    pub max_rounds: usize,
    /// The controller's workspace for the hand origin less `WORKSPACE_INSET_MM`: min and
    /// max corner (m, robot frame). A move out of it is not tried.
    pub workspace_m: ([f64; 3], [f64; 3]),
    /// Elevation of the search views and of the views of a place (degrees down).
    pub search_elevation_deg: f64,
    /// Distance of the search views and the views of a place from the point looked at (m).
    pub search_distance_m: f64,
    /// Distance of the edge views from the point looked at (m).
    pub edge_view_distance_m: f64,
    /// Elevation of the edge views (degrees down).
    pub edge_view_elevation_deg: f64,
    /// Elevation of the views around an unread mark (degrees down).
    pub around_elevation_deg: f64,
    /// Distance of the views chosen to show what no image has (m).
    pub unshown_view_distance_m: f64,
    /// Elevations of those views (degrees down).
    pub unshown_view_elevations_deg: [f64; 3],
    /// Nothing on the table reaches higher than this (m, robot z).
    pub unknown_top_m: f64,
    /// Lowest hand origin of a measuring view (m).
    pub min_view_hand_z_m: f64,
    /// When an image shows a mark ([`crate::shown`]).
    pub seeing: Seeing,
    /// Zoom of the second look at a mark seen but not read.
    pub unread_zoom: f64,
    /// Views from other sides an unread mark is looked at from, at most.
    pub around_views: usize,
    /// Views to show what no image has: at most this many a search, and a trial; each
    /// showing at least this many such marks.
    pub unshown_views_per_search: usize,
    pub unshown_views_per_trial: usize,
    pub unshown_min_marks: usize,
    /// The marks no image has shown within this of a side standoff are looked for before
    /// the way down to it (m, horizontally).
    pub unshown_near_standoff_m: f64,
    /// A look at a standoff also serves standoffs this close to it (m).
    pub standoff_look_reuse_m: f64,
    /// Controller faults acknowledged within one trial, at most.
    pub max_recoveries: usize,
    /// Restarts of perception within one trial, at most.
    pub max_perception_restarts: u32,
    /// Wall-time limits: the controller ready at the start, a gripper request, a capture
    /// (and 1 s more per frame) (s).
    pub ready_timeout_s: f64,
    pub gripper_timeout_s: f64,
    pub capture_timeout_s: f64,
    /// A motion's timeout: this many times its time at its speed, plus the extra in cell
    /// time and as much again in wall time.
    pub motion_timeout_factor: f64,
    pub motion_timeout_extra_s: f64,
    /// Margin the supervisor's own moves keep from the boxes it knows (m).
    pub clearance_m: f64,
    /// A watched sensor reading within this of the trip distance at the standoff is left
    /// out (m).
    pub standoff_sensor_margin_m: f64,
    /// Speed of the watched way down to a standoff (m/s).
    pub watched_descent_speed_m_s: f64,
    /// Below the unknown top plus the trip distance plus this, the way down to a standoff
    /// is watched (m).
    pub watched_descent_extra_m: f64,
    /// Speed of the gripper's jaws, asked for in every gripper request (m/s).
    pub jaw_speed_m_s: f64,
    /// How objects are packed into the containers.
    pub packing: Packing,
    /// Half width of the column kept free around a mark seen but not read (m).
    pub unread_column_half_m: f64,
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
            hand_from_camera: cell.camera.flange_from_camera,
            table: cell.table,
            containers: cs.iter().map(|c| (c.name.clone(), Bin::of(c))).collect(),
            table_marks_m: cell.table_marks_m(),
            home: cell.home,
            speed_m_s: t.speed_m_s,
            planner,
            frames_per_view: cell.perception.frames_per_view,
            centre_distance_m: t.centre_distance_m,
            safe_z_m: t.safe_height_m,
            camera: cell.camera.intrinsics,
            time_scale: cell.time_scale(),
            frame_time_s: t.frame_time_s,
            max_rounds: t.max_rounds,
            workspace_m,
            search_elevation_deg: t.search_elevation_deg,
            search_distance_m: t.search_distance_m,
            edge_view_distance_m: t.edge_view_distance_m,
            edge_view_elevation_deg: t.edge_view_elevation_deg,
            around_elevation_deg: t.around_elevation_deg,
            unshown_view_distance_m: t.unshown_view_distance_m,
            unshown_view_elevations_deg: t.unshown_view_elevations_deg,
            unknown_top_m: t.unknown_top_m,
            min_view_hand_z_m: t.min_view_hand_height_m,
            seeing: Seeing {
                cone_deg: t.seen_cone_deg,
                range_m: (t.seen_range_m[0], t.seen_range_m[1]),
                border_px: t.seen_border_px,
            },
            unread_zoom: t.unread_zoom,
            around_views: t.around_views,
            unshown_views_per_search: t.unshown_views_per_search,
            unshown_views_per_trial: t.unshown_views_per_trial,
            unshown_min_marks: t.unshown_min_marks,
            unshown_near_standoff_m: t.unshown_near_standoff_m,
            standoff_look_reuse_m: t.standoff_look_reuse_m,
            max_recoveries: t.max_recoveries,
            max_perception_restarts: t.max_perception_restarts,
            ready_timeout_s: t.ready_timeout_s,
            gripper_timeout_s: t.gripper_timeout_s,
            capture_timeout_s: t.capture_timeout_s,
            motion_timeout_factor: t.motion_timeout_factor,
            motion_timeout_extra_s: t.motion_timeout_extra_s,
            clearance_m: t.clearance_m,
            standoff_sensor_margin_m: t.standoff_sensor_margin_m,
            watched_descent_speed_m_s: t.watched_descent_speed_m_s,
            watched_descent_extra_m: t.watched_descent_extra_m,
            jaw_speed_m_s: t.jaw_speed_m_s,
            packing: Packing {
                wall_gap_m: t.drop_wall_gap_m,
                placed_gap_m: t.drop_placed_gap_m,
                over_rim_m: t.drop_over_rim_m,
                clearance_m: t.clearance_m,
            },
            unread_column_half_m: t.unread_column_half_m,
            dry_run: false,
        }
    }

    /// The space known free before anything is known of what stands on the table.
    pub fn free_space(&self) -> FreeSpace {
        FreeSpace {
            table: self.table,
            unknown_top_m: self.unknown_top_m,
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
        assert_eq!(cfg.clearance_m, 0.008);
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
