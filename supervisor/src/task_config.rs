//! The task's settings: what the cell file says, in the form the task uses.

use std::collections::BTreeMap;

use nalgebra::Vector3;

use crate::cell_file::Cell;
use crate::planning::frames::Transform;
use crate::planning::{PlannerConfig, Table};

/// Fixed settings of the task (the cell's configuration, not the scene's truth).
#[derive(Debug, Clone)]
pub struct TaskConfig {
    /// The hand-eye calibration `T_hand_camera`.
    pub hand_from_camera: Transform,
    /// The table (from its configuration; its marks could refine it).
    pub table: Table,
    /// Containers: name → centre of the rim (robot frame).
    pub containers: BTreeMap<String, Vector3<f64>>,
    /// Depth of the containers, rim to floor (m).
    pub container_depth_m: f64,
    /// Half of the containers' inner width (m).
    pub container_half_m: f64,
    /// Thickness of the containers' walls (m).
    pub container_wall_m: f64,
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
    /// Search and plan, print the plan, move nothing but the search views.
    pub dry_run: bool,
}

impl TaskConfig {
    /// The task's settings from a cell file: the layout, the calibrations and the tuning
    /// the cell states (the containers' common depth, half width and wall are the
    /// smallest depth and the largest half width and wall, on the safe side).
    pub fn from_cell(cell: &Cell) -> TaskConfig {
        let t = &cell.tuning;
        let planner = PlannerConfig {
            approach_speed_m_s: t.approach_speed_m_s,
            slow_speed_m_s: t.slow_speed_m_s,
            standoff_m: t.standoff_m,
            ..PlannerConfig::default()
        };
        let cs = &cell.containers;
        TaskConfig {
            hand_from_camera: cell.camera.flange_from_camera,
            table: cell.table,
            containers: cs
                .iter()
                .map(|c| (c.name.clone(), c.rim_centre()))
                .collect(),
            container_depth_m: cs.iter().map(|c| c.height_m).fold(1.0, f64::min),
            container_half_m: cs
                .iter()
                .map(|c| c.inner_size_m[0].max(c.inner_size_m[1]) / 2.0)
                .fold(0.0, f64::max),
            container_wall_m: cs.iter().map(|c| c.wall_m).fold(0.0, f64::max),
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
            dry_run: false,
        }
    }

    /// Is `p` in the space over one of the containers (with a margin), up to where what
    /// stands in it could reach? Not over the table's footprint: the containers stand
    /// beside it, and the margin round them reaches over its edge, where an unread mark of
    /// an object at the edge would be taken for something conveyed and never looked at.
    pub fn in_container(&self, p: &Vector3<f64>) -> bool {
        if self.table.over_footprint(p).is_some() {
            return false;
        }
        let half = self.container_half_m + 0.03;
        self.containers.values().any(|c| {
            (p.x - c.x).abs() < half
                && (p.y - c.y).abs() < half
                && p.z > c.z - self.container_depth_m - 0.02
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
        let rim = cfg.containers["bin_a"];
        assert!(
            (rim - Vector3::new(0.42, 0.38, 0.10)).norm() < 1e-12,
            "{rim}"
        );
        assert!((cfg.container_depth_m - 0.10).abs() < 1e-12);
        assert!((cfg.container_half_m - 0.12).abs() < 1e-12);
        assert_eq!(cfg.table_marks_m.len(), 4);
        assert!((cfg.planner.standoff_m - 0.060).abs() < 1e-12);
        assert!(!cfg.dry_run);
    }

    #[test]
    fn the_space_over_a_container_is_in_it_but_not_over_the_table_beside_it() {
        let mut cfg = paper_config();
        let t = cfg.table;
        // A container standing close beside the table's +y edge: its margin reaches over it.
        let edge = (t.robot_from_table * nalgebra::Point3::new(0.2, t.size_m[1], 0.0)).coords;
        let rim = edge + Vector3::new(0.0, cfg.container_half_m + 0.01, 0.1);
        cfg.containers = BTreeMap::from([("near".to_owned(), rim)]);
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
