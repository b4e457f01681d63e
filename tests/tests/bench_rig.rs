//! The abort benchmark's rig starts `cell-controller` with the flags the benchmark was given
//! (`--spin-fraction`, `--nap-us`, `--realtime-priority`): figures measured "with pure spin"
//! or "without SCHED_FIFO" must really be of a controller run that way.

use controller::bench::rig::{Rig, RigOptions};

fn realtime_granted(controller_args: &[&str]) -> bool {
    let rig = Rig::start(&RigOptions {
        sensor_bus: "virtual:rig-sensors".to_owned(),
        arm_bus: "virtual:rig-sensors".to_owned(),
        sensor_serial: false,
        rate_hz: 250.0,
        wait: "sleep".to_owned(),
        controller_args: controller_args.iter().map(|s| s.to_string()).collect(),
        quiet: true,
    })
    .expect("the rig starts");
    let state = rig.latest.expect("a controller state");
    state.stats.realtime_flags & 1 != 0
}

#[test]
fn the_rig_passes_the_benchmarks_controller_flags() {
    // Needs the binaries: `cargo build --bins` first, as the README's test command does.
    if !realtime_granted(&[]) {
        eprintln!(
            "SKIPPED: SCHED_FIFO is not granted to cell-controller here (not root, no \
             CAP_SYS_NICE), so --realtime-priority 0 makes no difference to observe"
        );
        return;
    }
    assert!(
        !realtime_granted(&["--realtime-priority", "0"]),
        "cell-controller ran SCHED_FIFO although the rig was told --realtime-priority 0"
    );
}
