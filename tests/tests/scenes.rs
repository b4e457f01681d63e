//! Scenes that failed once, replayed: each test runs one trial of a `cell demo` series alone
//! (`--first-trial`, with its scene and its noise) across the real processes, and checks
//! what that scene taught the cell. Needs the workspace's binaries built
//! (`cargo build --workspace --bins`).

use std::process::Command;

use markcell_tests::{demo_summary, target_binary};
use serde_json::Value;

/// Trial `trial` of `cell demo --scene random --seed <seed>`: its summary's one trial.
fn replay(seed: u64, trial: u32) -> Value {
    let cell = target_binary("cell").expect("the cell binary (cargo build --workspace --bins)");
    let tag = format!("{seed}-{trial}-{}", std::process::id());
    let dir = std::env::temp_dir().join(format!("markcell-scene-{tag}"));
    let out = Command::new(cell)
        .args(["demo", "--scene", "random", "--trials", "1", "--json"])
        .args(["--seed", &seed.to_string()])
        .args(["--first-trial", &trial.to_string()])
        .args(["--instance", &format!("scene-{tag}")])
        .arg("--report")
        .arg(&dir)
        .output()
        .expect("cell demo runs");
    let summary = demo_summary(&out);
    let _ = std::fs::remove_dir_all(&dir);
    let t = summary["per_trial"][0].clone();
    assert_eq!(
        t["number"], trial,
        "the trial replayed is the one asked for: {t}"
    );
    t
}

/// The replays a scene gets to be cleared in (see [`assert_cleared`]).
const REPLAYS: u32 = 3;

/// Trial `trial` of seed `seed`, replayed until one replay conveys every object, at most
/// [`REPLAYS`] times. The virtual cell runs its processes in real time (200× faster): when
/// an image is taken, and so what a mark at the edge of legibility reads as, differs from
/// run to run, and a scene that taught the cell something is one near that edge. What the
/// cell promises holds in every replay — no collision, and no table certified clear with
/// an object on it — and the scene must be cleared in one of them.
fn assert_cleared(seed: u64, trial: u32) {
    let mut replays = Vec::new();
    for _ in 0..REPLAYS {
        let t = replay(seed, trial);
        assert_eq!(t["collisions"], 0, "a collision: {t}");
        // A task that ended (not failed) says how it judged the table.
        if t["failure"].is_null() {
            assert!(t["end"]["how"].is_string(), "the end said: {t}");
        }
        assert_eq!(
            t["left_on_certified_table"], false,
            "certified clear with an object left: {t}"
        );
        if t["success"] == true {
            return;
        }
        replays.push(t);
    }
    panic!(
        "scene {seed}/{trial} not cleared in {REPLAYS} replays: {}",
        replays
            .iter()
            .map(|t| format!("{} / {}", t["failure"], t["end"]["how"]))
            .collect::<Vec<_>>()
            .join("; ")
    );
}

/// Random scene 31037: a bottle whose marks face where no view of the fixed grid looks
/// from, read only by the views aimed at what no image had shown (the trial ended "done"
/// with the bottle on the table). Its mark faces the container the other objects go into:
/// once they stand there, no view the hand may take reads it, and whether it is read before
/// depends on the order they went in (cleared in about half the replays; open, issue 22).
#[test]
#[ignore = "open: the bottle's mark faces a container that fills up before it is read (issue 22)"]
fn scene_31037_a_bottle_no_grid_view_shows_is_found_by_views_aimed_at_the_unshown() {
    assert_cleared(31, 38);
}

/// Random scene 47187: a juice pack at the table's near corner beside a container, never
/// read, and the table certified clear with it standing there. Counting the containers'
/// walls in the way of a line of sight fixed the release replay, not this one (the debug
/// build's timing and noise): what the model calls shown of that corner, the camera did
/// not see. Open (issue 22).
#[test]
#[ignore = "open: the table is certified clear with the juice pack left (issue 22)"]
fn scene_47187_a_juice_pack_behind_a_containers_wall_is_looked_for_not_certified_away() {
    assert_cleared(47, 188);
}

/// Scene 10001 (trial 2 of seed 10): an object beside a container whose mark only a view
/// aimed at what no image had shown reads.
#[test]
fn scene_10001_a_mark_beside_a_container_is_read_by_an_aimed_view() {
    assert_cleared(10, 2);
}

/// Scene 10141 (trial 142 of seed 10): an object whose marks no view of the fixed grid
/// shows, never read before the views were aimed at what no image had shown. Cleared alone;
/// beside the other tests of a run all three replays once left it unread (open, issue 22).
#[test]
#[ignore = "open: not cleared in any of three replays beside other tests once (issue 22)"]
fn scene_10141_an_object_no_grid_view_shows_is_read_by_an_aimed_view() {
    assert_cleared(10, 142);
}

/// Scene 10010 (trial 11 of seed 10): a mark seen from over the table just off it beside a
/// container is taken for something conveyed, not a column that blocks the way into it.
#[test]
fn scene_10010_a_mark_beside_a_container_does_not_block_the_way_into_it() {
    assert_cleared(10, 11);
}

/// Scenes 10029 and 10051 (trials 30 and 52 of seed 10): a mark facing a corner from the
/// middle of a side, behind where an object stood, that neither the search views nor the
/// edge views show.
#[test]
fn scenes_10029_and_10051_a_mark_facing_a_corner_behind_a_picked_object_is_found() {
    assert_cleared(10, 30);
    assert_cleared(10, 52);
}

/// Scene 10057 (trial 58 of seed 10): moving in from a search view, a turn on the way would
/// swing the fingers down into a bottle no view had read.
#[test]
fn scene_10057_the_way_in_to_a_centring_view_keeps_the_fingers_over_the_unseen() {
    assert_cleared(10, 58);
}

/// Scene 10188 (trial 189 of seed 10): the way down to a side standoff passes a bottle
/// whose one mark faced away from the four looks at the standoff.
#[test]
fn scene_10188_a_bottle_by_the_way_down_is_found_before_the_hand_goes_down() {
    assert_cleared(10, 189);
}
