//! Every iceoryx2 service of the cell, in one table.
//!
//! Names are relative: [`crate::CellBus`] prefixes them with `markcell/<instance>/` so that
//! several cells (or parallel tests) on one host never meet. The creator's limits are the
//! service's limits (iceoryx2 treats the values given when opening as minimums), so every
//! process uses these same numbers.

/// What a full subscriber buffer does to the next sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Overflow {
    /// The oldest sample is dropped for the new one (iceoryx2's safe overflow): streams
    /// whose newest sample is what counts. Silent at both ends; a reader sees it only as a
    /// gap in `Stamp::seq`.
    DropOldest,
    /// Nothing is overwritten (safe overflow off): a send to a full buffer retries for up to
    /// `wait_ns`, then fails at the sender with `SendError::UnableToDeliver` and the sample
    /// is not delivered. For commands, where losing one silently is a fault.
    FailSender { wait_ns: u64 },
}

/// Quality of service of one publish-subscribe service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServiceSpec {
    /// Relative name, e.g. `controller/state`.
    pub name: &'static str,
    /// Samples a late-joining subscriber receives.
    pub history: usize,
    /// Samples a subscriber buffers; what happens when it is full is `overflow`.
    pub subscriber_buffer: usize,
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub overflow: Overflow,
}

/// One event service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EventSpec {
    pub name: &'static str,
    pub max_notifiers: usize,
    pub max_listeners: usize,
}

/// `MotionRequest`, supervisor → controller. Never overwritten: 16 deep, and a send to a
/// full queue (a controller that stopped reading) fails at the sender after 100 ms, so a
/// Stop is delivered or its sender knows. One writer (the supervisor) and one reader (the
/// controller): a second supervisor or controller on the instance is refused at start.
pub const MOTION_REQUESTS: ServiceSpec = ServiceSpec {
    name: "controller/requests",
    history: 0,
    subscriber_buffer: 16,
    max_publishers: 1,
    max_subscribers: 1,
    overflow: Overflow::FailSender {
        wait_ns: 100_000_000,
    },
};

/// `ControllerState`, every loop iteration; readers want the newest. One publisher: a
/// second controller on the instance is refused.
pub const CONTROLLER_STATE: ServiceSpec = ServiceSpec {
    name: "controller/state",
    history: 1,
    subscriber_buffer: 4,
    max_publishers: 1,
    max_subscribers: 8,
    overflow: Overflow::DropOldest,
};

/// `AbortEvent`, one per aborted motion.
pub const ABORT_EVENTS: ServiceSpec = ServiceSpec {
    name: "controller/aborts",
    history: 4,
    subscriber_buffer: 32,
    max_publishers: 1,
    max_subscribers: 8,
    overflow: Overflow::DropOldest,
};

/// Wakes the supervisor on an abort or a finished request (ids in `messages::wake`).
pub const CONTROLLER_WAKE: EventSpec = EventSpec {
    name: "controller/wake",
    max_notifiers: 2,
    max_listeners: 4,
};

/// `Heartbeat` of the supervisor (watched by the controller and perception).
pub const SUPERVISOR_HEARTBEAT: ServiceSpec = ServiceSpec {
    name: "heartbeat/supervisor",
    history: 1,
    subscriber_buffer: 8,
    max_publishers: 1,
    max_subscribers: 8,
    overflow: Overflow::DropOldest,
};

/// `Heartbeat` of the controller.
pub const CONTROLLER_HEARTBEAT: ServiceSpec = ServiceSpec {
    name: "heartbeat/controller",
    history: 1,
    subscriber_buffer: 8,
    max_publishers: 1,
    max_subscribers: 8,
    overflow: Overflow::DropOldest,
};

/// `Heartbeat` of the perception process.
pub const PERCEPTION_HEARTBEAT: ServiceSpec = ServiceSpec {
    name: "heartbeat/perception",
    history: 1,
    subscriber_buffer: 8,
    max_publishers: 1,
    max_subscribers: 8,
    overflow: Overflow::DropOldest,
};

/// Camera frames: `[u8]` pixels with a `CameraFrameHeader` user header.
pub const CAMERA_FRAMES: ServiceSpec = ServiceSpec {
    name: "camera/frames",
    history: 0,
    subscriber_buffer: 2,
    max_publishers: 1,
    max_subscribers: 4,
    overflow: Overflow::DropOldest,
};

/// `MarkObservation`, perception → supervisor.
pub const MARK_OBSERVATIONS: ServiceSpec = ServiceSpec {
    name: "perception/marks",
    history: 0,
    subscriber_buffer: 64,
    max_publishers: 1,
    max_subscribers: 4,
    overflow: Overflow::DropOldest,
};

/// `ObjectEstimate`, perception → supervisor; history so a restarted supervisor catches up.
pub const OBJECT_ESTIMATES: ServiceSpec = ServiceSpec {
    name: "perception/objects",
    history: 16,
    subscriber_buffer: 32,
    max_publishers: 1,
    max_subscribers: 4,
    overflow: Overflow::DropOldest,
};

/// `FrameReport`, perception → supervisor: what each frame held, once it is read.
pub const FRAME_REPORTS: ServiceSpec = ServiceSpec {
    name: "perception/frames",
    history: 0,
    subscriber_buffer: 64,
    max_publishers: 1,
    max_subscribers: 4,
    overflow: Overflow::DropOldest,
};

/// `PerceptionCommand`, supervisor → perception.
pub const PERCEPTION_COMMANDS: ServiceSpec = ServiceSpec {
    name: "perception/commands",
    history: 0,
    subscriber_buffer: 16,
    max_publishers: 2,
    max_subscribers: 2,
    overflow: Overflow::DropOldest,
};

/// `CaptureRequest`, supervisor → camera.
pub const CAPTURE_REQUESTS: ServiceSpec = ServiceSpec {
    name: "camera/captures",
    history: 0,
    subscriber_buffer: 16,
    max_publishers: 2,
    max_subscribers: 2,
    overflow: Overflow::DropOldest,
};

/// `SimTruth`, virtual cell → reports and tests (never the planner).
pub const SIM_TRUTH: ServiceSpec = ServiceSpec {
    name: "sim/truth",
    history: 1,
    subscriber_buffer: 8,
    max_publishers: 1,
    max_subscribers: 4,
    overflow: Overflow::DropOldest,
};

/// `Heartbeat` of the virtual cell.
pub const SIM_HEARTBEAT: ServiceSpec = ServiceSpec {
    name: "heartbeat/sim",
    history: 1,
    subscriber_buffer: 8,
    max_publishers: 1,
    max_subscribers: 8,
    overflow: Overflow::DropOldest,
};

/// Quality of service of every virtual CAN bus (`vcan/<bus>`, named at run time): each
/// node publishes and subscribes raw `CanWireFrame`s, like sockets on one CAN interface.
pub const VIRTUAL_CAN_BUS: ServiceSpec = ServiceSpec {
    name: "vcan",
    history: 0,
    subscriber_buffer: 1024,
    max_publishers: 16,
    max_subscribers: 16,
    overflow: Overflow::DropOldest,
};

/// All fixed publish-subscribe services, for listings and tests.
pub const ALL: &[ServiceSpec] = &[
    MOTION_REQUESTS,
    CONTROLLER_STATE,
    ABORT_EVENTS,
    SUPERVISOR_HEARTBEAT,
    CONTROLLER_HEARTBEAT,
    PERCEPTION_HEARTBEAT,
    CAMERA_FRAMES,
    MARK_OBSERVATIONS,
    OBJECT_ESTIMATES,
    FRAME_REPORTS,
    PERCEPTION_COMMANDS,
    CAPTURE_REQUESTS,
    SIM_TRUTH,
    SIM_HEARTBEAT,
];

#[cfg(test)]
mod tests {
    #[test]
    fn names_are_unique_and_relative() {
        let mut names: Vec<_> = super::ALL.iter().map(|s| s.name).collect();
        names.sort();
        let before = names.len();
        names.dedup();
        assert_eq!(before, names.len());
        assert!(names.iter().all(|n| !n.starts_with('/') && !n.is_empty()));
    }

    #[test]
    fn requests_are_never_overwritten_and_have_one_writer_and_one_reader() {
        let r = super::MOTION_REQUESTS;
        assert!(matches!(r.overflow, super::Overflow::FailSender { .. }));
        assert_eq!((r.max_publishers, r.max_subscribers), (1, 1));
        assert_eq!(super::CONTROLLER_STATE.max_publishers, 1);
        assert_eq!(super::SUPERVISOR_HEARTBEAT.max_publishers, 1);
    }
}
