//! The control tick, stage by stage: watch the inputs, take the depth frame, engage,
//! decide (policy, explanation, supervisor), send, escalate, tell the GCS, keep the
//! engagement, log transitions, account the time, record. Each stage is a method on the
//! loop working on the buffers [`ControlLoop::new`] allocated and on this tick's [`Facts`];
//! none waits, holds a lock across its work or allocates.

use std::sync::atomic::Ordering;

use crate::handshake::Step;
use crate::vehicle::{age_us, fresh};
use xnav_policy::preprocess::depth_to_input;
use xnav_policy::{state_features, DEPTH_LEN};

use super::{goal_distance, goal_from, Anchor, ControlLoop, TickOutcome};
use crate::camera::{NoReturn, WatchdogEvent};
use crate::engagement::{Engagement, Status};
use crate::handshake::Handover;
use crate::ports::{Clock, DepthSource, FlightLink};
use crate::safety::{
    compose_sentence, override_clause, FailsafeAction, Rule, SafetyInput, SafetyVerdict, Setpoint,
};
use crate::streams::StreamEvent;
use crate::ticker::TickInfo;
use crate::vehicle::VehicleSnapshot;
use xnav_proto::mav;

/// What the stages of one tick have established, handed from one to the next.
#[derive(Clone, Copy, Debug)]
struct Facts {
    /// The tick's time (the loop's clock, µs).
    now: u64,
    /// Age of the telemetry (µs); `None` if there is none or the link task is stuck.
    telemetry_age_us: Option<u64>,
    /// Telemetry fresh by the supervisor's rule, and finite: the only "is it fresh" the
    /// stages ask (goal test, anchoring, blank frames).
    telemetry_fresh: bool,
    /// Age of the depth input (µs); `None` if there is none or the camera thread is stuck.
    depth_age_us: Option<u64>,
    /// The autopilot's boot instant on the companion's uptime clock (ms), when known.
    autopilot_boot_ms: Option<i64>,
}

/// Our HEARTBEAT's `MAV_STATE`: EMERGENCY while a failsafe (land, return, stop) runs,
/// CRITICAL while the supervisor forces a hold, STANDBY while the vehicle is not ours,
/// ACTIVE while we fly it.
fn health(mode: &str, verdict: SafetyVerdict) -> u8 {
    const STANDBY: u8 = 3;
    const ACTIVE: u8 = 4;
    const CRITICAL: u8 = 5;
    const EMERGENCY: u8 = 6;
    if matches!(mode, "failsafe_land" | "failsafe_rtl" | "failsafe_stop")
        || verdict.escalated.is_some_and(|a| a != FailsafeAction::Hold)
    {
        EMERGENCY
    } else if matches!(
        mode,
        "navigate" | "goal_hold" | "goal_handover" | "handover"
    ) {
        if verdict.rule.is_hold() {
            CRITICAL
        } else {
            ACTIVE
        }
    } else {
        STANDBY
    }
}

/// What this tick would fly and why: the supervisor's setpoint and its verdict.
#[derive(Clone, Copy, Debug)]
struct Decision {
    /// The setpoint after the supervisor (the policy's command, or its override).
    setpoint: Setpoint,
    /// The rule that chose it.
    verdict: SafetyVerdict,
}

/// What the send stage did.
#[derive(Clone, Copy, Debug)]
struct Sent {
    /// The setpoint chosen for the link (`None`: nothing sent on purpose).
    out: Option<Setpoint>,
    /// The link took it.
    sent: bool,
}

impl<C: Clock, D: DepthSource, L: FlightLink> ControlLoop<C, D, L> {
    /// One tick at the time `info` released it. Public so tests and the zero-allocation
    /// proof can drive the loop with a mock clock.
    pub fn tick(&mut self, info: &TickInfo) -> TickOutcome {
        let t0 = self.clock.now_us();
        let snap: VehicleSnapshot = self.link.snapshot();
        let mut facts = self.watch_inputs(info.now_us, &snap);
        self.take_depth(&facts, &snap);
        facts.depth_age_us =
            age_us(facts.now, self.input_received_us).filter(|_| !self.camera_beat.stalled());
        let step = self.engage(&mut facts, &snap);
        let decision = self.decide(&facts, &snap, &step);
        let sent = self.send(&facts, &snap, &step, &decision);
        let mode = self.escalate(facts.now, &decision, step.state);
        self.tell_gcs(facts.now, &decision, &snap);
        self.keep_engagement(mode, facts.autopilot_boot_ms);
        self.publish_hand_back();
        self.link.set_status(health(mode, decision.verdict));
        self.log_transitions(facts.now, mode, &decision, &snap);
        let (tick_us, overrun) = self.account_time(t0, info);
        self.record(&facts, &snap, &decision, sent, mode, tick_us, overrun);
        if let Some(hb) = &self.heartbeat {
            hb.beat();
        }
        self.tick += 1;
        TickOutcome {
            sent: sent.sent,
            setpoint: sent.out.unwrap_or(Setpoint::HOLD),
            verdict: decision.verdict,
            mode,
            tick_us,
        }
    }

    /// Input threads and telemetry age: a stuck thread's input is stale, whatever its
    /// slot holds.
    fn watch_inputs(&mut self, now: u64, snap: &VehicleSnapshot) -> Facts {
        let limit = self.settings.thread_stall_us;
        let src = self.depth.name();
        match self.camera_beat.observe(now, self.depth.beats(), limit) {
            Some(true) => self.event(
                now,
                "thread_stalled",
                format_args!(
                    "camera thread ({src}) stuck for {} ms: depth counts as stale",
                    limit / 1000
                ),
            ),
            Some(false) => self.event(
                now,
                "thread_resumed",
                format_args!("camera thread ({src}) runs again"),
            ),
            None => {}
        }
        let link_beats = self.link.io_beats().filter(|_| snap.connected);
        match self.link_beat.observe(now, link_beats, limit) {
            Some(true) => self.event(
                now,
                "thread_stalled",
                format_args!(
                    "MAVLink link task stuck for {} ms: telemetry counts as stale, nothing reaches the autopilot (its own failsafe acts)",
                    limit / 1000
                ),
            ),
            Some(false) => self.event(now, "thread_resumed", format_args!("MAVLink link task runs again")),
            None => {}
        }
        let tel = &snap.telemetry;
        let telemetry_age_us = age_us(now, snap.telemetry_us).filter(|_| !self.link_beat.stalled());
        let telemetry_fresh = fresh(telemetry_age_us, self.settings.safety.telemetry_stale_us)
            && tel.pos_ned.iter().all(|v| v.is_finite())
            && tel.yaw.is_finite();
        Facts {
            now,
            telemetry_age_us,
            telemetry_fresh,
            depth_age_us: None,
            autopilot_boot_ms: self.autopilot_boot_ms(snap),
        }
    }

    /// The newest depth frame, preprocessed once when it is new; the camera watchdog's
    /// events. A frame without a single return, or mostly without (whole frame or its
    /// central third), is a covered or failed sensor, not open space (the ground is in
    /// view): not flown on, unless the vehicle is above `blank_frame_min_height_m` on
    /// fresh telemetry.
    fn take_depth(&mut self, facts: &Facts, snap: &VehicleSnapshot) {
        let now = facts.now;
        let height_m = -snap.telemetry.pos_ned[2];
        let blank_is_open = self
            .settings
            .blank_frame_min_height_m
            .is_some_and(|h0| facts.telemetry_fresh && height_m > h0);
        let frame = self.depth.latest();
        let status = self.watchdog.observe(now, frame);
        if status.new_frame {
            if let Some(f) = frame {
                let df = f.as_frame();
                let nr = NoReturn::measure(df.width, df.height, df.data);
                let too_blank = nr.whole > self.settings.max_no_return_fraction
                    || nr.centre > self.settings.max_no_return_fraction_centre;
                match depth_to_input(&df, self.depth_max_m, &mut self.input) {
                    Ok(d)
                        if (!too_blank || blank_is_open)
                            && (d.is_finite() || (d == f32::INFINITY && blank_is_open)) =>
                    {
                        // Nearer than the sensor's minimum range: something right at the
                        // lens, an obstacle at that range, never open space.
                        self.depth_min_m = d.max(self.settings.min_range_m);
                        self.depth_ahead_m = crate::camera::nearest_ahead_m(
                            df.width,
                            df.height,
                            df.data,
                            df.depth_scale_m,
                        )
                        .max(self.depth_min_m);
                        self.input_received_us = Some(f.age_origin_us());
                        self.input_frame_id = f.frame_id;
                        self.depth_mean = self.input.iter().sum::<f32>() / DEPTH_LEN as f32;
                    }
                    _ => {
                        self.counters
                            .frames_rejected
                            .fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
        }
        let src = self.depth.name();
        match status.event {
            Some(WatchdogEvent::FirstFrame) => {
                self.event(now, "camera_first_frame", format_args!("{src}"))
            }
            Some(WatchdogEvent::Stalled { since_ms }) => self.event(
                now,
                "camera_stalled",
                format_args!("{src}: no new frame for {since_ms} ms"),
            ),
            Some(WatchdogEvent::Resumed { after_ms }) => self.event(
                now,
                "camera_resumed",
                format_args!("{src}: frames back after {after_ms} ms"),
            ),
            None => {}
        }
        let rejected = self.counters.frames_rejected.load(Ordering::Relaxed);
        if rejected != self.frames_rejected_logged
            && (self.frames_rejected_logged == 0 || rejected.is_power_of_two())
        {
            self.frames_rejected_logged = rejected;
            self.event(
                now,
                "frame_rejected",
                format_args!(
                    "{rejected} depth frames rejected (bad size/scale, or too many pixels without a return)"
                ),
            );
        }
    }

    /// Telemetry, handshake and anchor: what the handshake allows this tick, and the goal
    /// fixed at the moment navigation starts (or kept from a previous run).
    fn engage(&mut self, facts: &mut Facts, snap: &VehicleSnapshot) -> Step {
        let now = facts.now;
        let tel = snap.telemetry;
        let at_goal = match self.anchor {
            // 3-D, the harness's and the paper's rule: a horizontal test let a vehicle
            // arriving high stop short of what the evaluation counts as reached.
            Some(a) if facts.telemetry_fresh => {
                goal_distance(a.goal_ned, tel.pos_ned) <= self.settings.goal.tolerance_m
            }
            _ => false,
        };
        self.handshake.set_autopilot_boot(facts.autopilot_boot_ms);
        let step = self.handshake.step(now, snap, at_goal);
        if step.may_navigate && self.anchor.is_none() && self.handshake.resumed() {
            if let Some(a) = self.resume_anchor.take() {
                self.anchor = Some(a);
                self.event(
                    now,
                    "navigation_resumed",
                    format_args!(
                        "control kept from a previous run: goal N{:.1} E{:.1} D{:.1}",
                        a.goal_ned[0], a.goal_ned[1], a.goal_ned[2]
                    ),
                );
            }
        }
        if step.may_navigate && self.anchor.is_none() && facts.telemetry_fresh {
            let a = Anchor {
                home_ned: tel.pos_ned,
                goal_ned: goal_from(&self.settings.goal, tel.pos_ned, tel.yaw),
            };
            self.anchor = Some(a);
            self.event(
                now,
                "navigation_start",
                format_args!(
                    "home N{:.1} E{:.1} D{:.1}, goal N{:.1} E{:.1} D{:.1}",
                    a.home_ned[0],
                    a.home_ned[1],
                    a.home_ned[2],
                    a.goal_ned[0],
                    a.goal_ned[1],
                    a.goal_ned[2]
                ),
            );
        }
        step
    }

    /// Policy, explanation and supervisor: the setpoint this tick would fly and why.
    fn decide(&mut self, facts: &Facts, snap: &VehicleSnapshot, step: &Step) -> Decision {
        let now = facts.now;
        let tel = snap.telemetry;
        // Before anchoring the goal moves with the vehicle (the policy still runs and
        // explains, so its output can be watched before it flies).
        let goal_ned = match self.anchor {
            Some(a) => a.goal_ned,
            None => goal_from(&self.settings.goal, tel.pos_ned, tel.yaw),
        };
        self.state = state_features(&tel, goal_ned, &self.policy.meta().state_scale);
        self.policy
            .explain(&self.input, &self.state, &mut self.expl);
        // Height above the local origin (the take-off point) for a 2-action model's hold.
        let c = self.policy.command(&self.expl.action, -tel.pos_ned[2]);
        let command = [c.v_xy, c.v_z_up, c.yaw_rate];
        let explanation_finite = self.expl.head_features.iter().all(|v| v.is_finite())
            && self.expl.head_shap.iter().flatten().all(|v| v.is_finite());
        if let Some(lane) = &mut self.exact {
            lane.post(self.tick, &self.expl.head_features, &self.reference_head);
        }
        // Height above the ground for the floor: the downward rangefinder when the link
        // has a fresh in-range reading, else height above the local origin.
        let height_m = snap
            .rangefinder
            .and_then(|r| r.height_m(now, self.settings.safety.telemetry_stale_us))
            .unwrap_or(-tel.pos_ned[2]);
        // Only a hold we fly counts towards escalation.
        if !step.may_navigate {
            self.supervisor.reset_hold();
        }
        let (setpoint, verdict) = self.supervisor.check(&SafetyInput {
            now_us: now,
            depth_age_us: facts.depth_age_us,
            telemetry_age_us: facts.telemetry_age_us,
            telemetry: &tel,
            home_ned: self.anchor.map(|a| a.home_ned),
            action: &self.expl.action,
            command,
            state: &self.state,
            explanation_finite,
            depth_min_m: self.depth_min_m,
            depth_ahead_m: self.depth_ahead_m,
            height_m,
        });
        if verdict.rule != Rule::Nominal {
            self.counters.overrides.fetch_add(1, Ordering::Relaxed);
        }
        Decision { setpoint, verdict }
    }

    /// The setpoint, fresh, handed over once as a typed [`mav::Setpoint`] (the link
    /// encodes it as it leaves); the handshake's command; the stream requests for messages
    /// the autopilot does not send on its own (ArduCopter: EXTENDED_SYS_STATE).
    fn send(
        &mut self,
        facts: &Facts,
        snap: &VehicleSnapshot,
        step: &Step,
        &Decision { setpoint, verdict }: &Decision,
    ) -> Sent {
        let now = facts.now;
        // Our `time_boot_ms`: the loop's clock in ms (as the GCS explainer stamps its own).
        let time_boot_ms = (now / 1000) as u32;
        if self.tick == 0 {
            // Ties the setpoints' time_boot_ms to this log's tick clock (for matching
            // what the autopilot received with the ticks that made it): both from the
            // release time, so the offset is exact however long the tick's work took
            // (the first tick on a slow CPU or under emulation takes tens of ms).
            let t = now.saturating_sub(self.start_us);
            self.event(
                now,
                xnav_proto::record::CLOCK_SYNC_EVENT,
                format_args!("time_boot_ms={time_boot_ms} t_us={t}"),
            );
        }
        let out = if verdict.rule == Rule::FailsafeStop {
            // Zero setpoints while the hand-back is under way, then silence, so that a
            // refused one ends in the autopilot's own failsafe.
            (step.stream_zero || step.may_navigate).then_some(Setpoint::HOLD)
        } else if step.may_navigate {
            Some(setpoint)
        } else if step.stream_zero {
            Some(Setpoint::HOLD)
        } else {
            None
        };
        let mut sent = false;
        if let Some(sp) = out {
            let sp = mav::Setpoint::body(sp.vx_fwd, 0.0, sp.vz_down, sp.yaw_rate, time_boot_ms);
            sent = self.link.send_setpoint(&sp);
            if sent {
                self.counters.setpoints_sent.fetch_add(1, Ordering::Relaxed);
            } else {
                self.counters
                    .setpoints_refused
                    .fetch_add(1, Ordering::Relaxed);
            }
        }
        if let Some(cmd) = step.command {
            self.encoder
                .command_long(cmd.command, cmd.params, 0, &mut self.frame);
            let ok = self.link.try_send(&self.frame);
            self.event(
                now,
                "command",
                format_args!(
                    "{} ({})",
                    cmd.what,
                    if ok { "sent" } else { "link queue full" }
                ),
            );
        }
        let streams = self.streams.step(now, snap);
        if let Some(cmd) = streams.command {
            self.encoder
                .command_long(cmd.command, cmd.params, 0, &mut self.frame);
            self.link.try_send(&self.frame);
        }
        match streams.event {
            Some(StreamEvent::Requested { name, hz, n }) => self.event(
                now,
                "stream_request",
                format_args!("asked the autopilot for {name} at {hz} Hz (request {n})"),
            ),
            Some(StreamEvent::Missing { name, n }) => self.event(
                now,
                "stream_missing",
                format_args!("the autopilot does not send {name} after {n} requests; still asking"),
            ),
            Some(StreamEvent::Arriving { name }) => {
                self.event(now, "stream_arriving", format_args!("{name} arriving"))
            }
            None => {}
        }
        Sent { out, sent }
    }

    /// Escalation of a forced hold: stop streaming (the autopilot's own offboard-loss
    /// failsafe acts), or hand the vehicle over to land/return through the handshake,
    /// which repeats the request until the autopilot has switched and then stops all
    /// commanding; the switch reads as ours (`failsafe_land` / `failsafe_rtl`, then
    /// `done`), never as a pilot override. Returns the mode after it.
    fn escalate(
        &mut self,
        now: u64,
        &Decision { verdict, .. }: &Decision,
        mode: &'static str,
    ) -> &'static str {
        let mut mode = mode;
        if verdict.escalated == Some(FailsafeAction::Stop) {
            // The end of a failsafe hold: the vehicle goes back to the autopilot's own
            // position hold (`handshake.hand_back`), as at the goal, never an endless
            // hover in our mode; a refused hand-back escalates like any hand-over and,
            // with nothing left to ask for, the setpoints stop.
            if let Some(cmd) = self.handshake.hand_back(now) {
                mode = self.handshake.state();
                self.encoder
                    .command_long(cmd.command, cmd.params, 0, &mut self.frame);
                let ok = self.link.try_send(&self.frame);
                let to = self.handshake.config().hand_back;
                self.event(
                    now,
                    "failsafe_stop",
                    format_args!(
                        "hand-back ({:?}) requested after {:.1} s of forced hold ({}); the setpoints end once the autopilot has it",
                        to,
                        verdict.hold_ms / 1000.0,
                        if ok { "sent" } else { "link queue full" }
                    ),
                );
            } else if !self.handshake.handing_over() && self.handshake.stop_streaming() {
                mode = self.handshake.state();
                self.event(
                    now,
                    "failsafe_stop",
                    format_args!(
                        "no more setpoints after {:.1} s of forced hold: the autopilot's offboard-loss failsafe takes over",
                        verdict.hold_ms / 1000.0
                    ),
                );
            }
        }
        if let Some(action @ (FailsafeAction::Land | FailsafeAction::Return)) = verdict.escalated {
            let (to, name, what) = match action {
                FailsafeAction::Land => (Handover::Land, "failsafe_land", "land"),
                _ => (Handover::Return, "failsafe_rtl", "return to launch"),
            };
            if let Some(cmd) = self.handshake.hand_over(now, to) {
                mode = self.handshake.state();
                self.encoder
                    .command_long(cmd.command, cmd.params, 0, &mut self.frame);
                let ok = self.link.try_send(&self.frame);
                self.event(
                    now,
                    name,
                    format_args!(
                        "{what} requested after {:.1} s of forced hold ({})",
                        verdict.hold_ms / 1000.0,
                        if ok { "sent" } else { "link queue full" }
                    ),
                );
            }
        }
        mode
    }

    /// The explanation to the GCS, and a pending notice once the autopilot is heard.
    fn tell_gcs(&mut self, now: u64, &Decision { verdict, .. }: &Decision, snap: &VehicleSnapshot) {
        compose_sentence(&verdict, &self.expl.text, &mut self.sentence);
        {
            let link = &self.link;
            self.gcs.tick(
                now,
                &self.sentence,
                self.expl.set,
                &self.expl.head_shap,
                &mut self.encoder,
                |f| link.try_send(f),
            );
        }
        if let Some(text) = self.notice {
            if snap.heartbeat.is_some() {
                self.encoder.statustext(
                    mavlink::dialects::common::MavSeverity::MAV_SEVERITY_WARNING,
                    text.as_bytes(),
                    0,
                    0,
                    &mut self.frame,
                );
                if self.link.try_send(&self.frame) {
                    self.notice = None;
                    self.event(now, "notice", format_args!("{text}"));
                }
            }
        }
    }

    /// What a stopping daemon must hand back: the hand-over under way, or the configured
    /// hand-back mode while we are in control; nothing otherwise.
    fn publish_hand_back(&self) {
        if let Some(share) = &self.hand_back {
            let hs = &self.handshake;
            let to = hs
                .handover_target()
                .or_else(|| hs.in_control().then(|| hs.config().hand_back.handover()));
            // A bench never gets a mode request, on the way out neither.
            let to = to.filter(|_| !hs.config().bench_mode);
            share.publish(hs.flavour().zip(to));
        }
    }

    /// The engagement, kept across restarts: engaged while we navigate, released for good
    /// (in this flight) once control has gone, whoever took it.
    fn keep_engagement(&mut self, mode: &'static str, autopilot_boot_ms: Option<i64>) {
        let status = match mode {
            "navigate" | "goal_hold" if self.anchor.is_some() => Some(Status::Engaged),
            "pilot_override" | "control_lost" | "disarmed" | "done" | "released"
            | "failsafe_land" | "failsafe_rtl" | "failsafe_stop" | "goal_handover" | "handover" => {
                Some(Status::Released)
            }
            _ => None,
        };
        if let (Some(st), Some(tx), Some(boot)) = (status, &self.engagement, autopilot_boot_ms) {
            // Released is for good in this flight: never overwritten.
            if self.saved_status != Some(st) && self.saved_status != Some(Status::Released) {
                let a = self
                    .anchor
                    .map_or(([0.0; 3], [0.0; 3]), |a| (a.home_ned, a.goal_ned));
                if tx.post(Engagement {
                    status: st,
                    autopilot_boot_ms: boot,
                    home_ned: a.0,
                    goal_ned: a.1,
                    model_hash: self.model_hash,
                }) {
                    self.saved_status = Some(st);
                }
            }
        }
    }

    /// Events for what changed: mode, safety rule, link, autopilot liveness (the
    /// handshake's rule, `heartbeat_timeout_s`).
    fn log_transitions(
        &mut self,
        now: u64,
        mode: &'static str,
        &Decision { verdict, .. }: &Decision,
        snap: &VehicleSnapshot,
    ) {
        if mode != self.prev_mode {
            let prev = self.prev_mode;
            self.prev_mode = mode;
            let name = if mode == "pilot_override" {
                "pilot_override"
            } else {
                "mode"
            };
            self.event(now, name, format_args!("{prev} -> {mode}"));
            if matches!(mode, "wait_airborne" | "airborne_unknown") {
                let (_, why) = self.handshake.airborne(now, snap);
                self.event(now, "engage_refused", format_args!("not engaging: {why}"));
            }
            if mode == "wait_handover" {
                self.event(
                    now,
                    "engage_refused",
                    format_args!(
                        "not engaging: the vehicle flies and nobody handed it over while this daemon watched (waiting for the pilot: our mode, a ready mode or the hand-over switch)"
                    ),
                );
            }
            if mode == "prestream" {
                if let Some(by) = self.handshake.handed_over_by() {
                    self.event(now, "handover", format_args!("handed over: {by}"));
                }
            }
        }
        if verdict.rule != self.prev_rule {
            let prev = self.prev_rule;
            self.prev_rule = verdict.rule;
            let mut clause = heapless::String::<160>::new();
            let _ = verdict.describe(&mut clause);
            self.event(
                now,
                "safety",
                format_args!("{} -> {}: {}", prev.name(), verdict.rule.name(), clause),
            );
        }
        if snap.connected != self.prev_connected {
            self.prev_connected = snap.connected;
            let name = if snap.connected {
                "link_up"
            } else {
                "link_lost"
            };
            self.event(
                now,
                name,
                format_args!("reconnects {}", snap.counters.reconnects),
            );
        }
        let hb = self.handshake.autopilot_alive(now, snap).is_some();
        if hb != self.prev_heartbeat {
            self.prev_heartbeat = hb;
            let name = if hb {
                "autopilot_seen"
            } else {
                "autopilot_lost"
            };
            let timeout_s = self.handshake.config().heartbeat_timeout_s;
            if hb {
                self.event(now, name, format_args!("heartbeat fresh"));
            } else {
                self.event(
                    now,
                    name,
                    format_args!("heartbeat older than {timeout_s} s"),
                );
            }
        }
    }

    /// The tick's work time into the histogram and counters; an `overrun` event at most
    /// every `overrun_log_interval`. Returns the work time (µs) and whether it overran.
    fn account_time(&mut self, t0: u64, info: &TickInfo) -> (u32, bool) {
        let now = info.now_us;
        let tick_us = self.clock.now_us().saturating_sub(t0).min(u32::MAX as u64) as u32;
        let overrun = tick_us as u64 > self.period_us;
        self.hist.record(tick_us);
        self.counters.ticks.fetch_add(1, Ordering::Relaxed);
        if info.missed > 0 {
            self.counters
                .missed_deadlines
                .fetch_add(info.missed, Ordering::Relaxed);
        }
        if overrun {
            self.counters.overruns.fetch_add(1, Ordering::Relaxed);
        }
        let overruns = self.counters.overruns.load(Ordering::Relaxed)
            + self.counters.missed_deadlines.load(Ordering::Relaxed);
        if overruns != self.overruns_logged
            && self
                .last_overrun_log_us
                .is_none_or(|t| now.saturating_sub(t) >= self.settings.overrun_log_interval_us)
        {
            self.overruns_logged = overruns;
            self.last_overrun_log_us = Some(now);
            let over = self.counters.overruns.load(Ordering::Relaxed);
            let missed = self.counters.missed_deadlines.load(Ordering::Relaxed);
            let period = self.period_us;
            let late = info.late_us();
            self.event(
                now,
                "overrun",
                format_args!(
                    "{over} ticks over the {period} us period and {missed} deadlines skipped so far (this tick {tick_us} us, released {late} us late)"
                ),
            );
        }
        (tick_us, overrun)
    }

    /// The tick's record into a pooled snapshot for the recorder thread (the depth input
    /// every `input_decimation` ticks).
    #[allow(clippy::too_many_arguments)]
    fn record(
        &mut self,
        facts: &Facts,
        snap: &VehicleSnapshot,
        &Decision { verdict, .. }: &Decision,
        sent: Sent,
        mode: &'static str,
        tick_us: u32,
        overrun: bool,
    ) {
        let dec = self.settings.input_decimation as u64;
        let with_input = dec > 0 && self.tick % dec == 0;
        let tick_no = self.tick;
        let t_rel = facts.now.saturating_sub(self.start_us);
        let ms = |a: Option<u64>| a.map_or(f32::INFINITY, |us| us as f32 / 1000.0);
        let anchor_goal = self.anchor.map_or([f32::NAN; 3], |a| a.goal_ned);
        let tel = snap.telemetry;
        let autopilot_ms = snap.position_us.map(|_| snap.autopilot_time_boot_ms);
        let (depth_age_us, telemetry_age_us) = (facts.depth_age_us, facts.telemetry_age_us);
        if let Some(rec) = self.recorder.as_mut() {
            let (input, expl, state) = (&self.input, &self.expl, &self.state);
            let (frame_id, depth_min_m, depth_mean) =
                (self.input_frame_id, self.depth_min_m, self.depth_mean);
            let exact = self
                .exact
                .as_mut()
                .and_then(|l| l.take())
                .map(|r| (r.tick, r.values));
            rec.push_tick(&mut |s| {
                s.tick = tick_no;
                s.t_us = t_rel;
                s.frame_id = frame_id;
                s.frame_age_ms = ms(depth_age_us);
                s.telemetry_age_ms = ms(telemetry_age_us);
                s.autopilot_time_boot_ms = autopilot_ms;
                s.pos_ned = tel.pos_ned;
                s.vel_ned = tel.vel_ned;
                s.yaw = tel.yaw;
                s.goal_ned = anchor_goal;
                s.state = *state;
                s.depth_min_m = depth_min_m;
                s.depth_mean = depth_mean;
                s.has_input = with_input;
                if with_input {
                    s.depth_input.copy_from_slice(&input[..]);
                }
                s.action = expl.action;
                s.n_actions = expl.set.len();
                s.exact = exact;
                s.reference_action = expl.reference_action;
                s.head_features = expl.head_features;
                s.head_shap = expl.head_shap;
                s.shap_cam = expl.shap_cam;
                s.policy_text.clone_from(&expl.text);
                override_clause(&verdict, &mut s.override_text);
                s.command = sent.out.unwrap_or(Setpoint::HOLD).as_array();
                s.sent = sent.sent;
                s.safety = verdict.rule.name();
                s.mode = mode;
                s.tick_us = tick_us;
                s.overrun = overrun;
            });
        }
    }
}
