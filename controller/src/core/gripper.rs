//! The gripper's side of the core: a Gripper request started and checked against the
//! model's ranges, the driver's statuses and errors, its faults and timeouts.

use super::*;

impl ControllerCore {
    pub(super) fn start_gripper(
        &mut self,
        req: &MotionRequest,
        now_ns: u64,
    ) -> Result<(), Refusal> {
        let (Some(g), Some(gcfg)) = (self.gripper, self.cfg.gripper.as_ref()) else {
            return Err(refused(
                RefusalCode::GripperNotReady,
                format_args!("no gripper configured (gripper.serial_port)"),
            ));
        };
        if !self.heartbeat_alive(now_ns) {
            return Err(refused(
                RefusalCode::NoHeartbeat,
                format_args!("no supervisor heartbeat"),
            ));
        }
        if self.mode != ControllerMode::Holding || self.is_moving() {
            return Err(refused(
                self.mode_refusal_code(),
                format_args!(
                    "the arm must hold still for the gripper: mode {:?}",
                    self.mode
                ),
            ));
        }
        if let Some(e) = g.executing {
            return Err(refused(
                RefusalCode::Busy,
                format_args!("gripper request {} is still executing", e.request_id),
            ));
        }
        if g.activating {
            return Err(refused(
                RefusalCode::GripperNotReady,
                format_args!("gripper not ready: activation in progress"),
            ));
        }
        if !g.ready() {
            return Err(refused(
                RefusalCode::GripperNotReady,
                format_args!("gripper not ready (not activated or faulted)"),
            ));
        }
        let (opening_m, speed_m_s, force_n) = gripper_values(req, gcfg)?;
        let spec = gcfg.driver.spec;
        // What the wire will carry, for matching the gripper's echo of the request.
        let wire_opening_m = spec
            .opening_to_raw(opening_m)
            .map(|raw| spec.opening_from_raw(raw))
            .unwrap_or(opening_m);
        self.outbox.gripper = Some(GripperCommand::MoveTo {
            opening_m,
            speed_m_s,
            force_n,
        });
        if let Some(slot) = self.gripper.as_mut() {
            slot.executing = Some(GripperMove {
                request_id: req.request_id,
                opening_m: wire_opening_m,
                started_ns: now_ns,
            });
            slot.request_id = req.request_id;
            slot.request_state = GripperRequestState::Executing;
        }
        self.begin_request(req.request_id);
        Ok(())
    }

    /// A status read of the gripper was answered. `driver_ready` is the driver's
    /// [`drivers::protocol::gripper::Gripper::is_ready`]; `settled` says the read was issued
    /// after the last command was acknowledged (so it shows that command's effect).
    pub fn on_gripper_status(
        &mut self,
        status: &GripperStatus,
        driver_ready: bool,
        settled: bool,
        now_ns: u64,
    ) {
        let Some(g) = self.gripper.as_mut() else {
            return;
        };
        g.status = Some(*status);
        g.driver_ready = driver_ready;
        if g.activating {
            // Reads issued during an activation still show the state before it (a major
            // fault included); the activation deadline covers a gripper that never gets ready.
            if driver_ready {
                g.activating = false;
                g.activation_started_ns = None;
            }
            return;
        }
        if status.fault.is_major() {
            return self.gripper_fault(
                GripperFaultCause::Device,
                refusal(format_args!("gripper {}", status.fault)),
                now_ns,
            );
        }
        let Some(e) = g.executing else {
            return;
        };
        if !settled || status.object == ObjectStatus::Moving {
            return;
        }
        if matches!(
            status.fault,
            GripperFault::ActivationIncomplete | GripperFault::NotActivated
        ) {
            // The gripper ignored the command: it lost its activation (power cycle?).
            g.driver_ready = false;
            return self.fail_gripper_move(refusal(format_args!(
                "gripper ignored the move: {}",
                status.fault
            )));
        }
        let spec = self
            .cfg
            .gripper
            .as_ref()
            .map_or(drivers::protocol::gripper::GripperSpec::TWO_F_85, |c| {
                c.driver.spec
            });
        let half_count = spec.stroke_m / 510.0;
        if (status.requested_opening_m - e.opening_m).abs() > half_count {
            // Not (yet) this request's status.
            return;
        }
        g.executing = None;
        g.request_state = GripperRequestState::Completed;
        self.completed_request_id = e.request_id;
        self.outbox.request_done = true;
    }

    /// The gripper driver reported an error: a command it refused (the running request
    /// fails), or a transaction that failed (a fault: see [`Self::gripper_fault`]).
    pub fn on_gripper_error(&mut self, error: &GripperError, now_ns: u64) {
        if self.gripper.is_none() {
            return;
        }
        let reason = refusal(format_args!("{error}"));
        let cause = match error {
            GripperError::OutOfRange { .. }
            | GripperError::NotActivated { .. }
            | GripperError::Busy { .. } => return self.fail_gripper_move(reason),
            GripperError::Timeout { .. } => GripperFaultCause::NoResponse,
            GripperError::Exception { .. } => GripperFaultCause::Exception,
            GripperError::Serial { .. } | GripperError::Encode { .. } | GripperError::Config(_) => {
                GripperFaultCause::Serial
            }
        };
        self.gripper_fault(cause, reason, now_ns);
    }

    /// Ends the running Gripper request as failed (refused after acceptance, with `reason`).
    pub(super) fn fail_gripper_move(&mut self, reason: Reason) {
        let Some(g) = self.gripper.as_mut() else {
            return;
        };
        let Some(e) = g.executing.take() else {
            return;
        };
        g.request_state = GripperRequestState::Failed;
        self.refused_request_id = e.request_id;
        self.refusal_code = RefusalCode::GripperFailed;
        self.refusal = reason;
        self.outbox.request_done = true;
    }

    /// A Stop request or a lost heartbeat: stop the jaws, the running request is cancelled.
    pub(super) fn cancel_gripper_move(&mut self) {
        let Some(g) = self.gripper.as_mut() else {
            return;
        };
        if g.executing.take().is_some() {
            g.request_state = GripperRequestState::Cancelled;
            self.outbox.gripper = Some(GripperCommand::Stop);
            self.outbox.request_done = true;
        }
    }

    /// Latches a gripper fault (fail safe): mode `Fault`, the arm stopped (a motion aborted
    /// with a quick-stop, a holding arm out of streaming), a running Gripper request failed.
    /// Nothing moves until a Reset, which re-activates the gripper.
    pub(super) fn gripper_fault(&mut self, cause: GripperFaultCause, reason: Reason, now_ns: u64) {
        let Some(g) = self.gripper.as_mut() else {
            return;
        };
        if g.fault_cause != GripperFaultCause::None {
            return;
        }
        g.fault_cause = cause;
        g.activating = false;
        g.activation_started_ns = None;
        if cause == GripperFaultCause::MoveTimeout {
            self.outbox.gripper = Some(GripperCommand::Stop);
        }
        self.fail_gripper_move(reason);
        if self.is_moving() {
            self.abort(AbortCause::GripperFault, NO_SENSOR, f64::NAN, now_ns);
        } else if self.arm_streaming_requested {
            self.outbox.control = Some(ControlCommand::Halt);
            self.arm_streaming_requested = false;
        }
        self.mode = ControllerMode::Fault;
    }

    pub(super) fn check_gripper_timeouts(&mut self, now_ns: u64) {
        let (Some(g), Some(gcfg)) = (self.gripper.as_mut(), self.cfg.gripper.as_ref()) else {
            return;
        };
        if g.activating {
            let started = *g.activation_started_ns.get_or_insert(now_ns);
            if now_ns.saturating_sub(started) > gcfg.activation_timeout_ns {
                let ms = gcfg.activation_timeout_ns / 1_000_000;
                return self.gripper_fault(
                    GripperFaultCause::ActivationTimeout,
                    refusal(format_args!(
                        "gripper activation did not complete within {ms} ms"
                    )),
                    now_ns,
                );
            }
        }
        if let Some(e) = g.executing
            && now_ns.saturating_sub(e.started_ns) > gcfg.move_timeout_ns
        {
            let ms = gcfg.move_timeout_ns / 1_000_000;
            self.gripper_fault(
                GripperFaultCause::MoveTimeout,
                refusal(format_args!(
                    "gripper jaws did not stop within {ms} ms (gripper.move_timeout_ms)"
                )),
                now_ns,
            );
        }
    }

    // ---- the cyclic update -------------------------------------------------------------
}

/// The values of a Gripper request checked against the model's ranges (0 speed or force =
/// the configured default), as the driver takes them.
fn gripper_values(req: &MotionRequest, cfg: &GripperResolved) -> Result<(f32, f32, f32), Refusal> {
    let spec = cfg.driver.spec;
    let pick = |v: f64, default: f64| -> f32 {
        let chosen = if v == 0.0 { default } else { v };
        chosen as f32
    };
    let opening = req.jaw_opening_m as f32;
    let speed = pick(req.speed_m_s, cfg.default_speed_m_s);
    let force = pick(req.grip_force_n, cfg.default_force_n);
    spec.opening_to_raw(opening)
        .and_then(|_| spec.speed_to_raw(speed))
        .and_then(|_| spec.force_to_raw(force))
        .map_err(|e| refused(RefusalCode::Invalid, format_args!("gripper: {e}")))?;
    Ok((opening, speed, force))
}
