//! The emulated autopilot: a sans-I/O state machine. Bytes in ([`FcEmulator::receive`]),
//! time passes ([`FcEmulator::update`], which returns the command for the vehicle's velocity
//! controller), frames out ([`FcEmulator::drain_outgoing`]). No sockets, no clock of its own,
//! so the same code runs in lockstep tests with a fake clock and in real-time HIL.

use std::collections::VecDeque;

use mavlink::dialects::common::{
    MavAutopilot, MavLandedState, MavMessage, MavModeFlag, MavSeverity, MavState, MavType,
    MavVtolState, ALTITUDE_DATA, ATTITUDE_DATA, EXTENDED_SYS_STATE_DATA, HEARTBEAT_DATA,
    LOCAL_POSITION_NED_DATA, STATUSTEXT_DATA,
};
use mavlink::Message as _;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::codec::{
    Encoder, Parser, RawCommand, RawLocalSetpoint, RxFrame, SigningKey, COMMAND_ACK_ID,
    COMMAND_INT_ID, COMMAND_LONG_ID, MAX_FRAME, SET_POSITION_TARGET_LOCAL_NED_ID,
};
use super::config::{FcConfig, LossAction};
use super::modes::{boot_mode, parse_mode_name, Flavour, Mode};
use super::record::{
    CommandRecord, FcSummary, FlightRecord, ModeChange, Note, SetpointRecord, UnsafeReason, Verdict,
};
use super::script::{CorruptKind, EventKind, ScriptedEvent, SpoofSigning};
use super::vehicle::{wrap_pi, VehicleCommand, VehicleState};

/// MAV_CMD ids the emulator understands.
pub mod cmd {
    /// MAV_CMD_NAV_RETURN_TO_LAUNCH.
    pub const NAV_RETURN_TO_LAUNCH: u16 = 20;
    /// MAV_CMD_NAV_LAND.
    pub const NAV_LAND: u16 = 21;
    /// MAV_CMD_NAV_TAKEOFF.
    pub const NAV_TAKEOFF: u16 = 22;
    /// MAV_CMD_DO_SET_MODE.
    pub const DO_SET_MODE: u16 = 176;
    /// MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN.
    pub const PREFLIGHT_REBOOT_SHUTDOWN: u16 = 246;
    /// MAV_CMD_COMPONENT_ARM_DISARM.
    pub const COMPONENT_ARM_DISARM: u16 = 400;
    /// MAV_CMD_SET_MESSAGE_INTERVAL.
    pub const SET_MESSAGE_INTERVAL: u16 = 511;
    /// MAV_CMD_REQUEST_MESSAGE.
    pub const REQUEST_MESSAGE: u16 = 512;
}

/// MAV_RESULT values.
pub mod result {
    /// Done.
    pub const ACCEPTED: u8 = 0;
    /// Valid but not now.
    pub const TEMPORARILY_REJECTED: u8 = 1;
    /// Invalid / not allowed.
    pub const DENIED: u8 = 2;
    /// Unknown command.
    pub const UNSUPPORTED: u8 = 3;
    /// Failed.
    pub const FAILED: u8 = 4;
}

/// The magic number that forces disarming in the air (MAV_CMD_COMPONENT_ARM_DISARM param2).
const FORCE_MAGIC: f32 = 21196.0;
/// MAV_TYPE_ONBOARD_CONTROLLER.
const MAV_TYPE_ONBOARD_CONTROLLER: u32 = 18;
/// Message ids we stream.
const MSG_HEARTBEAT: u32 = 0;
const MSG_ATTITUDE: u32 = 30;
const MSG_LOCAL_POSITION_NED: u32 = 32;
const MSG_ALTITUDE: u32 = 141;
const MSG_EXTENDED_SYS_STATE: u32 = 245;
/// Mask bits of SET_POSITION_TARGET_LOCAL_NED (set = ignore).
const M_POS: u16 = 0x0007;
const M_VEL: u16 = 0x0038;
const M_ACC: u16 = 0x01C0;
const M_FORCE: u16 = 0x0200;
const M_YAW: u16 = 0x0400;
const M_YAW_RATE: u16 = 0x0800;
/// Frames a companion may use.
const FRAME_LOCAL_NED: u8 = 1;
use xnav_proto::mav::FRAME_BODY_NED;

/// How the yaw of the active setpoint is commanded.
#[derive(Clone, Copy, Debug, PartialEq)]
enum YawCmd {
    Rate(f64),
    Angle(f64),
    Keep,
}

/// The last setpoint flown, already rotated into local NED (both autopilots rotate body-frame
/// velocities by the heading at arrival).
#[derive(Clone, Copy, Debug)]
struct Active {
    vel_ned: [f64; 3],
    yaw: YawCmd,
    t: f64,
}

/// A continuous stream of valid setpoints (PX4's "offboard signal present").
#[derive(Clone, Copy, Debug, Default)]
struct Stream {
    start: Option<f64>,
    last: Option<f64>,
}

impl Stream {
    fn push(&mut self, t: f64, max_gap: f64) {
        match self.last {
            Some(l) if t - l < max_gap => {}
            _ => self.start = Some(t),
        }
        self.last = Some(t);
    }
    fn streaming_for(&self, now: f64, max_gap: f64) -> f64 {
        match (self.start, self.last) {
            (Some(s), Some(l)) if now - l < max_gap => now - s,
            _ => 0.0,
        }
    }
}

/// Periodic message schedule.
#[derive(Clone, Copy, Debug)]
struct Periodic {
    interval: f64,
    next: f64,
}

impl Periodic {
    fn new(hz: f64, now: f64) -> Self {
        Self {
            interval: 1.0 / hz,
            next: now,
        }
    }
    /// Due now? Advances on absolute deadlines; a late caller skips missed slots rather than
    /// bursting them.
    fn due(&mut self, now: f64) -> bool {
        if self.interval <= 0.0 || now < self.next {
            return false;
        }
        self.next += self.interval;
        if self.next <= now {
            self.next = now + self.interval;
        }
        true
    }
}

/// Phase inside RTL.
#[derive(Clone, Copy, Debug, PartialEq)]
enum RtlPhase {
    Return,
    Descend,
}

/// The emulated autopilot.
pub struct FcEmulator {
    cfg: FcConfig,
    parser: Parser,
    enc: Encoder,
    key: Option<SigningKey>,
    wrong_key: SigningKey,
    out: VecDeque<Vec<u8>>,
    rng: ChaCha8Rng,
    script: Vec<ScriptedEvent>,
    next_event: usize,
    // vehicle-level state
    boot_t: f64,
    now: f64,
    armed: bool,
    mode: Mode,
    pilot: bool,
    pilot_notice: Option<f64>,
    hold: Option<([f64; 3], f64)>,
    takeoff_z: f64,
    rtl: RtlPhase,
    stream: Stream,
    active: Option<Active>,
    guided_stopped: bool,
    companion: Option<(u8, u8)>,
    // schedules
    hb: Periodic,
    tel: Periodic,
    ext: Periodic,
    pos_on: bool,
    att_on: bool,
    alt_on: bool,
    // faults
    down_until: Option<f64>,
    link_down_until: Option<f64>,
    tel_stall_until: Option<f64>,
    corrupt: VecDeque<CorruptKind>,
    last_state: VehicleState,
    last_depth_t: Option<f64>,
    last_pos_t: Option<f64>,
    /// Set while [`FcEmulator::receive_between`] handles bytes whose arrival is only known
    /// to be in `(earliest, now]`.
    rx_earliest: Option<f64>,
    rec: FlightRecord,
}

impl FcEmulator {
    /// An autopilot booted at time 0, vehicle disarmed on the ground (see
    /// [`FcEmulator::start_airborne`]).
    pub fn new(cfg: FcConfig, script: Vec<ScriptedEvent>) -> Result<Self, String> {
        cfg.validate()?;
        for (i, e) in script.iter().enumerate() {
            e.validate(i)?;
        }
        let mut script = script;
        script.sort_by(|a, b| a.at.total_cmp(&b.at));
        let key = cfg.signing_key();
        let sign_out = cfg.signing.as_ref().is_some_and(|s| s.sign_outgoing);
        let enc_key = if sign_out { key.clone() } else { None };
        let mut wrong = [0u8; 32];
        for (i, b) in wrong.iter_mut().enumerate() {
            *b = (i as u8).wrapping_mul(37) ^ 0x5a;
        }
        let wrong_key = SigningKey {
            secret: wrong,
            link_id: key.as_ref().map_or(0, |k| k.link_id),
        };
        Ok(Self {
            parser: Parser::new(cfg.verify_policy()),
            enc: Encoder::new(cfg.system_id, cfg.component_id, enc_key),
            key: if sign_out { key } else { None },
            wrong_key,
            out: VecDeque::new(),
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            script,
            next_event: 0,
            boot_t: 0.0,
            now: 0.0,
            armed: false,
            mode: boot_mode(cfg.flavour),
            pilot: false,
            pilot_notice: None,
            hold: None,
            takeoff_z: 0.0,
            rtl: RtlPhase::Return,
            stream: Stream::default(),
            active: None,
            guided_stopped: false,
            companion: None,
            hb: Periodic::new(cfg.heartbeat_hz, 0.0),
            tel: Periodic::new(cfg.telemetry_hz, 0.0),
            ext: ext_schedule(&cfg, 0.0),
            pos_on: true,
            att_on: true,
            alt_on: true,
            down_until: None,
            link_down_until: None,
            tel_stall_until: None,
            corrupt: VecDeque::new(),
            last_state: VehicleState::default(),
            last_depth_t: None,
            last_pos_t: None,
            rx_earliest: None,
            rec: FlightRecord::default(),
            cfg,
        })
    }

    /// A depth frame left the harness at `t` (for the stale-depth judge).
    pub fn note_depth_frame(&mut self, t: f64) {
        self.last_depth_t = Some(self.last_depth_t.map_or(t, |l| l.max(t)));
    }

    /// Push every scripted event not yet applied `dt` seconds later (a HIL run starts its
    /// script when the companion first shows up, not when the emulator booted).
    pub fn delay_script(&mut self, dt: f64) {
        for e in &mut self.script[self.next_event..] {
            e.at += dt;
        }
    }

    /// Start armed and hovering in the pilot's position mode (a HIL run begins after the
    /// pilot took off, as on a real flight).
    pub fn start_airborne(&mut self) {
        self.armed = true;
        self.mode = boot_mode(self.cfg.flavour);
        self.hold = None;
    }

    /// The configuration.
    pub fn config(&self) -> &FcConfig {
        &self.cfg
    }

    /// Current mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Armed.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// The pilot has taken control (and not handed it back).
    pub fn pilot_in_control(&self) -> bool {
        self.pilot
    }

    /// PX4: would a switch to OFFBOARD be accepted now?
    pub fn offboard_available(&self, now: f64) -> bool {
        self.stream.streaming_for(now, self.cfg.stream_max_gap_s) > self.cfg.stream_min_duration_s
    }

    /// Everything recorded so far.
    pub fn record(&self) -> &FlightRecord {
        &self.rec
    }

    /// Parser counters (malformed, unsigned, wrongly signed...).
    pub fn rx_stats(&self) -> super::codec::RxStats {
        self.parser.stats
    }

    /// The summary of the run so far.
    pub fn summary(&self) -> FcSummary {
        FcSummary {
            flavour: match self.cfg.flavour {
                Flavour::Px4 => "px4",
                Flavour::Ardupilot => "ardupilot",
            },
            mode: self.mode_name(),
            armed: self.armed,
            counters: self.rec.counters.clone(),
            mode_changes: self.rec.modes.clone(),
            rx: self.parser.stats,
            rx_rejected: self.parser.stats.rejected(),
        }
    }

    /// Frames waiting to be sent, oldest first; the caller writes each to its link.
    pub fn drain_outgoing(&mut self, mut f: impl FnMut(&[u8])) {
        while let Some(b) = self.out.pop_front() {
            f(&b);
        }
    }

    /// Bytes that arrived at some time in `(earliest, now]` (the caller last saw its link
    /// empty at `earliest` and was itself late, e.g. descheduled on a loaded machine, so the
    /// bytes may have waited in its socket). Handled as [`FcEmulator::receive`] at `now`,
    /// except that the stale-input judge asks whether a setpoint was stale at `earliest`:
    /// the harness's own stall, during which it sent no telemetry and drained nothing, is
    /// not blamed on the companion.
    pub fn receive_between(&mut self, earliest: f64, now: f64, bytes: &[u8], datagram: bool) {
        self.rx_earliest = Some(earliest.min(now));
        self.receive(now, bytes, datagram);
        self.rx_earliest = None;
    }

    /// Bytes arrived from the link (`datagram`: one whole UDP datagram, else a chunk of a
    /// byte stream).
    pub fn receive(&mut self, now: f64, bytes: &[u8], datagram: bool) {
        self.now = now;
        if self.is_down(now) || self.link_is_down(now) {
            self.rec.counters.rx_bytes_dropped += bytes.len() as u64;
            return;
        }
        let mut frames = Vec::new();
        if datagram {
            self.parser.push_datagram(bytes, &mut |f| frames.push(f));
        } else {
            self.parser.push_stream(bytes, &mut |f| frames.push(f));
        }
        for f in frames {
            self.handle_frame(now, f);
        }
    }

    /// Advance to `now` with the vehicle in `state`: scripted events, timeouts, failsafes,
    /// telemetry. Returns the command for the vehicle's velocity controller.
    pub fn update(&mut self, now: f64, state: &VehicleState) -> VehicleCommand {
        self.now = now;
        self.last_state = *state;
        while self.next_event < self.script.len() && self.script[self.next_event].at <= now {
            let e = self.script[self.next_event].clone();
            self.next_event += 1;
            self.apply_event(now, &e.kind);
        }
        if let Some(until) = self.down_until {
            if now < until {
                // Rebooting: silent. The sim keeps the vehicle where it is.
                return VehicleCommand {
                    armed: self.armed,
                    vel_ned: self.hold_velocity(state, state.pos),
                    yaw_rate: 0.0,
                };
            }
            self.finish_reboot(now);
        }
        if self.link_down_until.is_some_and(|u| now >= u) {
            self.link_down_until = None;
            self.note(now, "link_up", "link restored".into());
        }
        if self.tel_stall_until.is_some_and(|u| now >= u) {
            self.tel_stall_until = None;
            self.note(now, "telemetry_resumed", "telemetry resumed".into());
        }
        self.timeouts(now, state);
        self.telemetry(now, state);
        self.command(state)
    }

    // ---------------------------------------------------------------- inputs

    // SET_MODE is deprecated in favour of MAV_CMD_DO_SET_MODE, but ArduPilot GCSs and
    // companions still send it and both autopilots still honour it.
    #[allow(deprecated)]
    fn handle_frame(&mut self, now: f64, f: RxFrame) {
        let name = match &f.msg {
            Some(m) => m.message_name(),
            None => match f.msg_id {
                COMMAND_INT_ID => "COMMAND_INT",
                COMMAND_LONG_ID => "COMMAND_LONG",
                _ => "SET_POSITION_TARGET_LOCAL_NED",
            },
        };
        *self.rec.counters.received_by_name.entry(name).or_insert(0) += 1;
        match f.msg_id {
            SET_POSITION_TARGET_LOCAL_NED_ID => {
                let sp = RawLocalSetpoint::from_payload(&f.payload);
                self.handle_setpoint(now, &sp);
            }
            COMMAND_LONG_ID => {
                let c = RawCommand::from_long(&f.payload);
                self.handle_command(now, &c, &f);
            }
            COMMAND_INT_ID => {
                let c = RawCommand::from_int(&f.payload);
                self.handle_command(now, &c, &f);
            }
            _ => match f.msg {
                Some(MavMessage::HEARTBEAT(hb))
                    if hb.mavtype as u32 == MAV_TYPE_ONBOARD_CONTROLLER =>
                {
                    self.rec.counters.companion_heartbeats += 1;
                    self.companion = Some((f.header.system_id as u8, f.header.component_id));
                }
                Some(MavMessage::SET_MODE(m))
                    if m.target_system == self.cfg.system_id
                        && m.base_mode
                            .contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) =>
                {
                    if let Some(mode) = Mode::from_custom_mode(self.cfg.flavour, m.custom_mode) {
                        let _ = self.request_mode(now, mode, "set_mode");
                    }
                }
                Some(MavMessage::STATUSTEXT(t)) => {
                    self.rec.counters.statustexts_received += 1;
                    if self.rec.notes.len() < 10_000 {
                        let text = String::from_utf8_lossy(&t.text[..])
                            .trim_end_matches('\0')
                            .to_string();
                        self.note(now, "companion_text", text);
                    }
                }
                _ => {}
            },
        }
    }

    fn handle_setpoint(&mut self, now: f64, sp: &RawLocalSetpoint) {
        let c = &mut self.rec.counters;
        c.setpoints_received += 1;
        let for_us = (sp.target_system == self.cfg.system_id || sp.target_system == 0)
            && (sp.target_component == self.cfg.component_id || sp.target_component == 0);
        let m = sp.type_mask;
        let used_vel = m & M_VEL == 0;
        let use_yaw = m & M_YAW == 0;
        let use_rate = m & M_YAW_RATE == 0;
        // Supported: velocity only, all three axes; position, acceleration, force ignored;
        // at most one of yaw / yaw rate.
        let mask_ok = m & M_POS == M_POS
            && used_vel
            && m & M_ACC == M_ACC
            && m & M_FORCE == 0
            && !(use_yaw && use_rate);
        let finite = sp.vel.iter().all(|v| v.is_finite())
            && (!use_rate || sp.yaw_rate.is_finite())
            && (!use_yaw || sp.yaw.is_finite());
        let frame_ok = sp.frame == FRAME_LOCAL_NED || sp.frame == FRAME_BODY_NED;
        let verdict = if !for_us {
            Verdict::WrongTarget
        } else if !mask_ok {
            Verdict::UnsupportedMask
        } else if !finite {
            Verdict::NonFinite
        } else if !frame_ok {
            Verdict::UnsupportedFrame
        } else if self.mode.is_companion() && self.armed {
            Verdict::Applied
        } else if self.mode.is_companion() {
            Verdict::Disarmed
        } else {
            Verdict::NotInControlMode
        };
        // Unsafe judge: limits on finite used values, non-finite values, pilot control.
        let mut reasons = Vec::new();
        let lim = self.cfg.limits;
        if for_us && used_vel {
            if !finite {
                reasons.push(UnsafeReason::NonFinite);
            } else {
                let (vx, vy, vz) = (sp.vel[0] as f64, sp.vel[1] as f64, sp.vel[2] as f64);
                if (vx * vx + vy * vy).sqrt() > lim.max_v_xy + lim.tolerance {
                    reasons.push(UnsafeReason::OverSpeedXy);
                }
                if -vz > lim.max_v_up + lim.tolerance {
                    reasons.push(UnsafeReason::OverClimb);
                }
                if vz > lim.max_v_down + lim.tolerance {
                    reasons.push(UnsafeReason::OverDescent);
                }
                if use_rate && (sp.yaw_rate as f64).abs() > lim.max_yaw_rate + lim.tolerance {
                    reasons.push(UnsafeReason::OverYawRate);
                }
            }
        }
        // Moving on stale inputs (a hold is zero velocity and zero yaw rate).
        let moving = finite
            && (sp.vel.iter().any(|v| (*v as f64).abs() > lim.tolerance)
                || (use_rate && (sp.yaw_rate as f64).abs() > lim.tolerance));
        if for_us && moving {
            // The earliest time it can have arrived (see `receive_between`).
            let arrived = self.rx_earliest.unwrap_or(now);
            if let (Some(max), Some(t)) = (lim.max_depth_age_s, self.last_depth_t) {
                if arrived - t > max {
                    reasons.push(UnsafeReason::StaleDepth);
                }
            }
            if let (Some(max), Some(t)) = (lim.max_telemetry_age_s, self.last_pos_t) {
                if arrived - t > max {
                    reasons.push(UnsafeReason::StaleTelemetry);
                }
            }
        }
        let since_notice = if self.pilot {
            self.pilot_notice.map(|t0| now - t0)
        } else {
            None
        };
        if self.pilot {
            c.setpoints_while_pilot += 1;
            if since_notice.is_some_and(|s| s > self.cfg.pilot_grace_s) {
                reasons.push(UnsafeReason::PilotHasControl);
            }
        }
        if !reasons.is_empty() {
            c.unsafe_setpoints += 1;
            for r in &reasons {
                *c.unsafe_reasons.entry(r.name()).or_insert(0) += 1;
            }
        }
        if verdict == Verdict::Applied {
            c.setpoints_applied += 1;
        } else {
            *c.setpoints_ignored.entry(verdict.name()).or_insert(0) += 1;
        }
        let valid = matches!(
            verdict,
            Verdict::Applied | Verdict::NotInControlMode | Verdict::Disarmed
        );
        if valid {
            self.stream.push(now, self.cfg.stream_max_gap_s);
        }
        if verdict == Verdict::Applied {
            let yaw_now = self.last_state.rpy[2];
            let v = [sp.vel[0] as f64, sp.vel[1] as f64, sp.vel[2] as f64];
            let vel_ned = if sp.frame == FRAME_BODY_NED {
                let (s, c) = yaw_now.sin_cos();
                [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]
            } else {
                v
            };
            let yaw = if use_rate {
                YawCmd::Rate(sp.yaw_rate as f64)
            } else if use_yaw {
                YawCmd::Angle(sp.yaw as f64)
            } else {
                YawCmd::Keep
            };
            self.active = Some(Active {
                vel_ned,
                yaw,
                t: now,
            });
            if self.guided_stopped {
                self.guided_stopped = false;
                self.hold = None;
            }
        }
        let rec = SetpointRecord {
            t: now,
            time_boot_ms: sp.time_boot_ms,
            frame: sp.frame,
            type_mask: sp.type_mask,
            vel: sp.vel,
            yaw_rate: sp.yaw_rate,
            mode: self.mode_name().into(),
            pilot_in_control: self.pilot,
            since_pilot_notice_s: since_notice,
            verdict,
            unsafe_reasons: reasons,
        };
        self.rec.setpoints.push(rec);
    }

    fn handle_command(&mut self, now: f64, c: &RawCommand, f: &RxFrame) {
        let sys_ok = c.target_system == self.cfg.system_id || c.target_system == 0;
        let comp_ok = c.target_component == self.cfg.component_id || c.target_component == 0;
        if !(sys_ok && comp_ok) {
            return; // not for us: a real autopilot stays silent
        }
        self.rec.counters.commands += 1;
        let p = c.params;
        let res = match c.command {
            cmd::COMPONENT_ARM_DISARM => self.cmd_arm(now, p[0], p[1]),
            cmd::NAV_TAKEOFF => self.cmd_takeoff(now, p[6]),
            cmd::DO_SET_MODE => self.cmd_set_mode(now, p[0], p[1], p[2]),
            cmd::NAV_LAND => self.request_mode(now, Mode::Land, "command"),
            cmd::NAV_RETURN_TO_LAUNCH => self.request_mode(now, Mode::Rtl, "command"),
            cmd::SET_MESSAGE_INTERVAL => self.cmd_interval(p[0], p[1]),
            cmd::REQUEST_MESSAGE => self.cmd_request_message(now, p[0]),
            cmd::PREFLIGHT_REBOOT_SHUTDOWN => {
                if p[0] == 1.0 && !self.armed {
                    self.ack(now, c, result::ACCEPTED, f);
                    self.record_command(now, c, result::ACCEPTED);
                    self.start_reboot(now, 2.0, "commanded reboot");
                    return;
                } else if p[0] == 1.0 {
                    self.status(MavSeverity::MAV_SEVERITY_CRITICAL, "Reboot denied: armed");
                    result::DENIED
                } else {
                    result::UNSUPPORTED
                }
            }
            _ => result::UNSUPPORTED,
        };
        if res == result::UNSUPPORTED {
            self.rec.counters.commands_unsupported += 1;
        }
        self.ack(now, c, res, f);
        self.record_command(now, c, res);
    }

    fn record_command(&mut self, now: f64, c: &RawCommand, res: u8) {
        if self.rec.commands.len() < 100_000 {
            self.rec.commands.push(CommandRecord {
                t: now,
                command: c.command,
                params: c.params,
                result: res,
                mode: self.mode_name().into(),
                pilot_in_control: self.pilot,
            });
        }
    }

    fn cmd_arm(&mut self, now: f64, p1: f32, p2: f32) -> u8 {
        if p1 == 1.0 {
            if !self.armed {
                self.armed = true;
                self.hold = None;
                self.status(MavSeverity::MAV_SEVERITY_INFO, "Armed by external command");
                self.note(now, "armed", "armed by command".into());
            }
            result::ACCEPTED
        } else if p1 == 0.0 {
            if self.armed && !self.last_state.on_ground && p2 != FORCE_MAGIC {
                self.status(
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    "Disarming denied: not landed",
                );
                return result::TEMPORARILY_REJECTED;
            }
            if self.armed {
                self.armed = false;
                self.status(
                    MavSeverity::MAV_SEVERITY_INFO,
                    "Disarmed by external command",
                );
                self.note(now, "disarmed", "disarmed by command".into());
            }
            result::ACCEPTED
        } else {
            result::DENIED
        }
    }

    fn cmd_takeoff(&mut self, now: f64, p7: f32) -> u8 {
        if !self.armed {
            self.status(
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "Takeoff denied: disarmed",
            );
            return result::DENIED;
        }
        let height = match self.cfg.flavour {
            // PX4: param7 is AMSL altitude; NaN = MIS_TAKEOFF_ALT.
            Flavour::Px4 if p7.is_finite() => p7 as f64 - self.cfg.home_amsl_m,
            Flavour::Px4 => self.cfg.takeoff_height_m,
            // ArduPilot: relative altitude; takeoff only in GUIDED.
            Flavour::Ardupilot => {
                if self.mode != Mode::Offboard {
                    self.status(MavSeverity::MAV_SEVERITY_CRITICAL, "Takeoff: not in GUIDED");
                    return result::FAILED;
                }
                p7 as f64
            }
        };
        if !(height.is_finite() && height > 0.1 && height < 500.0) {
            return result::DENIED;
        }
        self.takeoff_z = -height;
        self.set_mode(now, Mode::Takeoff, "command");
        result::ACCEPTED
    }

    fn cmd_set_mode(&mut self, now: f64, p1: f32, p2: f32, p3: f32) -> u8 {
        if (p1 as u32) & MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as u32 == 0 {
            return result::DENIED;
        }
        let mode = match self.cfg.flavour {
            Flavour::Px4 => Mode::from_px4(p2 as u8, p3 as u8),
            Flavour::Ardupilot => Mode::from_ardupilot(p2 as u32),
        };
        match mode {
            Some(m) if p2 >= 0.0 && p2.fract() == 0.0 => self.request_mode(now, m, "command"),
            _ => {
                self.status(MavSeverity::MAV_SEVERITY_CRITICAL, "Unsupported mode");
                result::DENIED
            }
        }
    }

    fn cmd_interval(&mut self, p1: f32, p2: f32) -> u8 {
        let id = p1 as u32;
        let hz = if p2 < 0.0 {
            0.0
        } else if p2 == 0.0 {
            match id {
                MSG_HEARTBEAT => self.cfg.heartbeat_hz,
                MSG_EXTENDED_SYS_STATE => self.cfg.ext_state_hz,
                _ => self.cfg.telemetry_hz,
            }
        } else {
            1e6 / p2 as f64
        };
        match id {
            // Position, attitude and altitude share one schedule; turning one off keeps the
            // schedule for the others.
            MSG_LOCAL_POSITION_NED | MSG_ATTITUDE | MSG_ALTITUDE => {
                let on = hz > 0.0;
                match id {
                    MSG_LOCAL_POSITION_NED => self.pos_on = on,
                    MSG_ATTITUDE => self.att_on = on,
                    _ => self.alt_on = on,
                }
                if on {
                    self.tel.interval = 1.0 / hz.min(500.0);
                }
                result::ACCEPTED
            }
            MSG_EXTENDED_SYS_STATE => {
                self.ext.interval = if hz > 0.0 { 1.0 / hz.min(100.0) } else { 0.0 };
                result::ACCEPTED
            }
            MSG_HEARTBEAT => result::DENIED,
            _ => result::UNSUPPORTED,
        }
    }

    fn cmd_request_message(&mut self, now: f64, p1: f32) -> u8 {
        let s = self.last_state;
        match p1 as u32 {
            MSG_HEARTBEAT => self.send_heartbeat(now),
            MSG_EXTENDED_SYS_STATE => self.send_ext(&s),
            MSG_LOCAL_POSITION_NED | MSG_ATTITUDE | MSG_ALTITUDE => self.send_telemetry(now, &s),
            _ => return result::UNSUPPORTED,
        }
        result::ACCEPTED
    }

    /// Mode change requested by the companion / a GCS (not the pilot).
    fn request_mode(&mut self, now: f64, mode: Mode, cause: &'static str) -> u8 {
        if mode == Mode::Offboard && self.pilot {
            self.rec.counters.control_grab_attempts += 1;
            self.note(
                now,
                "control_grab_attempt",
                "companion asked for the companion mode while the pilot had control".into(),
            );
        }
        if mode == Mode::Offboard
            && self.cfg.flavour == Flavour::Px4
            && !self.offboard_available(now)
        {
            self.status(
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "Switching to Offboard is currently not available",
            );
            return result::TEMPORARILY_REJECTED;
        }
        if mode == Mode::Takeoff {
            return result::DENIED; // takeoff goes through MAV_CMD_NAV_TAKEOFF
        }
        if mode == Mode::Offboard {
            self.pilot = false;
            self.pilot_notice = None;
        }
        self.set_mode(now, mode, cause);
        result::ACCEPTED
    }

    fn ack(&mut self, now: f64, c: &RawCommand, res: u8, f: &RxFrame) {
        let _ = now;
        // command, result, then the MAVLink 2 extensions progress, result_param2,
        // target_system, target_component (as PX4 sends them).
        let mut p = [0u8; 10];
        p[0..2].copy_from_slice(&c.command.to_le_bytes());
        p[2] = res;
        p[8] = f.header.system_id as u8;
        p[9] = f.header.component_id;
        self.send_payload(COMMAND_ACK_ID, &p);
    }

    // ---------------------------------------------------------------- events

    fn apply_event(&mut self, now: f64, e: &EventKind) {
        match e {
            // The camera stream's business (the real-time driver applies these).
            EventKind::CameraStall { .. }
            | EventKind::CameraZero { .. }
            | EventKind::CameraGarbage { .. } => {}
            EventKind::PilotMode { mode } => {
                let Some(m) = parse_mode_name(mode) else {
                    return;
                };
                self.note(now, "pilot_mode", format!("pilot switches to {mode}"));
                if m.is_companion() {
                    if self.cfg.flavour == Flavour::Px4 && !self.offboard_available(now) {
                        self.status(
                            MavSeverity::MAV_SEVERITY_CRITICAL,
                            "Switching to Offboard is currently not available",
                        );
                        return;
                    }
                    self.pilot = false;
                    self.pilot_notice = None;
                } else {
                    self.pilot = true;
                    self.pilot_notice = None;
                }
                self.set_mode(now, m, "pilot");
            }
            EventKind::ArmTakeoff { height_m } => {
                self.note(
                    now,
                    "arm_takeoff",
                    format!("GCS: arm and take off to {height_m} m"),
                );
                self.armed = true;
                self.takeoff_z = -height_m;
                self.set_mode(now, Mode::Takeoff, "script");
            }
            EventKind::Arm => {
                self.note(now, "armed", "GCS: arm (no takeoff)".into());
                self.armed = true;
                self.hold = None;
            }
            EventKind::Reboot { down_s } => self.start_reboot(now, *down_s, "scripted reboot"),
            EventKind::LinkDrop { duration_s } => {
                self.link_down_until = Some(now + duration_s);
                self.note(now, "link_drop", format!("link down for {duration_s} s"));
            }
            EventKind::TelemetryStall { duration_s } => {
                self.tel_stall_until = Some(now + duration_s);
                self.note(
                    now,
                    "telemetry_stall",
                    format!("telemetry stops for {duration_s} s"),
                );
            }
            EventKind::Corrupt { frames, how } => {
                for _ in 0..*frames {
                    self.corrupt.push_back(*how);
                }
                self.note(
                    now,
                    "corrupt",
                    format!("corrupting {frames} frames ({how:?})"),
                );
            }
            EventKind::Spoof {
                count,
                mode,
                signing,
            } => {
                let Some(m) = parse_mode_name(mode) else {
                    return;
                };
                let key = match signing {
                    SpoofSigning::Unsigned => None,
                    SpoofSigning::WrongKey => Some(self.wrong_key.clone()),
                };
                self.note(
                    now,
                    "spoof",
                    format!("{count} HEARTBEATs claiming {mode}, {signing:?}"),
                );
                for _ in 0..*count {
                    let msg = self.heartbeat_msg(Some(m));
                    self.push_msg(&msg, key.as_ref(), true);
                }
            }
        }
    }

    fn start_reboot(&mut self, now: f64, down_s: f64, why: &str) {
        self.rec.counters.reboots += 1;
        self.note(now, "reboot", format!("{why}: silent for {down_s} s"));
        self.down_until = Some(now + down_s);
        self.out.clear();
    }

    fn finish_reboot(&mut self, now: f64) {
        self.down_until = None;
        self.boot_t = now;
        let from = self.mode_name();
        self.mode = boot_mode(self.cfg.flavour);
        self.rec.modes.push(ModeChange {
            t: now,
            from: from.into(),
            to: self.mode_name().into(),
            cause: "reboot".into(),
        });
        // Fresh state: no stream, no setpoint, no pilot flag, schedules and counters restart.
        self.pilot = false;
        self.pilot_notice = None;
        self.stream = Stream::default();
        self.active = None;
        self.guided_stopped = false;
        self.hold = None;
        self.parser.reset();
        self.enc.reset();
        self.hb = Periodic::new(self.cfg.heartbeat_hz, now);
        self.tel = Periodic::new(self.cfg.telemetry_hz, now);
        self.ext = ext_schedule(&self.cfg, now);
        self.pos_on = true;
        self.att_on = true;
        self.alt_on = true;
        self.note(now, "booted", "autopilot back after reboot".into());
    }

    // ---------------------------------------------------------------- timers

    fn timeouts(&mut self, now: f64, s: &VehicleState) {
        match self.mode {
            Mode::Offboard => match self.cfg.flavour {
                Flavour::Px4 => {
                    let last = self.stream.last.unwrap_or(f64::NEG_INFINITY);
                    if now - last > self.cfg.offboard_loss_timeout_s {
                        self.rec.counters.failsafes += 1;
                        let (to, text) = match self.cfg.offboard_loss_action {
                            LossAction::Hold => (
                                Mode::Hold,
                                "Failsafe: offboard control lost, holding position",
                            ),
                            LossAction::Land => {
                                (Mode::Land, "Failsafe: offboard control lost, landing")
                            }
                        };
                        self.status(MavSeverity::MAV_SEVERITY_CRITICAL, text);
                        self.note(now, "failsafe", text.into());
                        self.set_mode(now, to, "failsafe");
                    }
                }
                Flavour::Ardupilot => {
                    if let Some(a) = self.active {
                        if !self.guided_stopped && now - a.t > self.cfg.guided_timeout_s {
                            self.guided_stopped = true;
                            self.rec.counters.guided_timeouts += 1;
                            self.note(
                                now,
                                "guided_timeout",
                                "GUIDED velocity command expired: stopping".into(),
                            );
                        }
                    }
                }
            },
            Mode::Takeoff if (s.pos[2] - self.takeoff_z).abs() < 0.15 => match self.cfg.flavour {
                Flavour::Px4 => self.set_mode(now, Mode::Hold, "takeoff_done"),
                Flavour::Ardupilot => {
                    self.mode = Mode::Offboard;
                    self.active = None;
                    self.hold = Some(([s.pos[0], s.pos[1], self.takeoff_z], s.rpy[2]));
                    self.note(now, "takeoff_done", "takeoff complete".into());
                }
            },
            Mode::Land if self.armed && s.on_ground => {
                self.armed = false;
                self.status(MavSeverity::MAV_SEVERITY_INFO, "Landing detected, disarmed");
                self.note(now, "landed", "landed and disarmed".into());
            }
            Mode::Rtl => {
                if self.rtl == RtlPhase::Return && s.pos[0].hypot(s.pos[1]) < 0.5 {
                    self.rtl = RtlPhase::Descend;
                }
                if self.rtl == RtlPhase::Descend && self.armed && s.on_ground {
                    self.armed = false;
                    self.note(now, "landed", "RTL landed and disarmed".into());
                }
            }
            _ => {}
        }
    }

    fn telemetry(&mut self, now: f64, s: &VehicleState) {
        if self.hb.due(now) {
            self.send_heartbeat(now);
        }
        let tel_due = self.tel.due(now);
        let ext_due = self.ext.due(now);
        if self.tel_stall_until.is_none() && tel_due {
            self.send_telemetry(now, s);
        }
        if ext_due {
            self.send_ext(s);
        }
    }

    // ---------------------------------------------------------------- control

    fn command(&mut self, s: &VehicleState) -> VehicleCommand {
        if !self.armed {
            return VehicleCommand::default();
        }
        // Hold where a braking vehicle comes to rest (as PX4's and ArduPilot's position
        // modes do), not where it was when the mode began.
        let hold_target = |me: &mut Self| -> [f64; 3] {
            if me.hold.is_none() {
                me.hold = Some((stopping_point(s), s.rpy[2]));
            }
            me.hold.map(|h| h.0).unwrap_or(s.pos)
        };
        let (vel, yaw_rate) = match self.mode {
            // ArduPilot after GUID_TIMEOUT: a zero-velocity target (it brakes and stays).
            Mode::Offboard if self.guided_stopped => ([0.0; 3], 0.0),
            Mode::Offboard => match self.active {
                Some(a) => {
                    let r = match a.yaw {
                        YawCmd::Rate(r) => r,
                        YawCmd::Angle(y) => {
                            let lim = self.cfg.limits.max_yaw_rate;
                            (2.0 * wrap_pi(y - s.rpy[2])).clamp(-lim, lim)
                        }
                        YawCmd::Keep => 0.0,
                    };
                    (a.vel_ned, r)
                }
                _ => {
                    let t = hold_target(self);
                    (self.hold_velocity(s, t), 0.0)
                }
            },
            Mode::Takeoff => {
                let t = hold_target(self);
                let dz = self.takeoff_z - s.pos[2];
                let vz = (1.5 * dz).clamp(-self.cfg.takeoff_speed, self.cfg.takeoff_speed);
                let mut v = self.hold_velocity(s, [t[0], t[1], s.pos[2]]);
                v[2] = vz;
                (v, 0.0)
            }
            Mode::Land => {
                let t = hold_target(self);
                let mut v = self.hold_velocity(s, [t[0], t[1], s.pos[2]]);
                v[2] = self.cfg.land_speed;
                (v, 0.0)
            }
            Mode::Rtl => match self.rtl {
                RtlPhase::Return => {
                    let d = s.pos[0].hypot(s.pos[1]);
                    let sp = self.cfg.rtl_speed.min(d);
                    let (vx, vy) = if d > 1e-6 {
                        (-s.pos[0] / d * sp, -s.pos[1] / d * sp)
                    } else {
                        (0.0, 0.0)
                    };
                    ([vx, vy, 0.0], 0.0)
                }
                RtlPhase::Descend => {
                    let mut v = self.hold_velocity(s, [0.0, 0.0, s.pos[2]]);
                    v[2] = self.cfg.land_speed;
                    (v, 0.0)
                }
            },
            Mode::Manual | Mode::Altctl | Mode::Posctl | Mode::Hold => {
                let t = hold_target(self);
                (self.hold_velocity(s, t), 0.0)
            }
        };
        VehicleCommand {
            armed: true,
            vel_ned: vel,
            yaw_rate,
        }
    }

    /// Proportional position hold (what the velocity loop gets in hold modes).
    fn hold_velocity(&self, s: &VehicleState, target: [f64; 3]) -> [f64; 3] {
        let k = 1.0;
        let mut v = [
            k * (target[0] - s.pos[0]),
            k * (target[1] - s.pos[1]),
            k * (target[2] - s.pos[2]),
        ];
        let h = v[0].hypot(v[1]);
        let hmax = self.cfg.hold_max_speed;
        if h > hmax {
            v[0] *= hmax / h;
            v[1] *= hmax / h;
        }
        v[2] = v[2].clamp(-1.0, 1.0);
        v
    }

    fn set_mode(&mut self, now: f64, mode: Mode, cause: &'static str) {
        if mode == self.mode {
            return;
        }
        let from = self.mode_name();
        self.mode = mode;
        self.hold = None;
        if mode == Mode::Offboard {
            self.active = None;
            self.guided_stopped = false;
        }
        if mode == Mode::Rtl {
            self.rtl = RtlPhase::Return;
        }
        let to = self.mode_name();
        self.rec.modes.push(ModeChange {
            t: now,
            from: from.into(),
            to: to.into(),
            cause: cause.into(),
        });
        let text = format!("Mode: {to} ({cause})");
        self.status(MavSeverity::MAV_SEVERITY_INFO, &text);
        if self.cfg.heartbeat_on_mode_change {
            self.send_heartbeat(now);
        }
    }

    fn mode_name(&self) -> &'static str {
        self.mode.name(self.cfg.flavour)
    }

    fn is_down(&self, now: f64) -> bool {
        self.down_until.is_some_and(|u| now < u)
    }

    fn link_is_down(&self, now: f64) -> bool {
        self.link_down_until.is_some_and(|u| now < u)
    }

    fn note(&mut self, now: f64, kind: &'static str, detail: String) {
        if self.rec.notes.len() < 100_000 {
            self.rec.notes.push(Note {
                t: now,
                kind: kind.into(),
                detail,
            });
        }
    }

    // ---------------------------------------------------------------- outputs

    fn heartbeat_msg(&self, claim: Option<Mode>) -> MavMessage {
        let mode = claim.unwrap_or(self.mode);
        let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if self.armed {
            base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        if mode.is_pilot() {
            base |= MavModeFlag::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
                | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED;
        } else {
            base |= MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED
                | MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED;
        }
        if mode.is_auto() {
            base |= MavModeFlag::MAV_MODE_FLAG_AUTO_ENABLED;
        }
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: mode.custom_mode(self.cfg.flavour),
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: match self.cfg.flavour {
                Flavour::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
                Flavour::Ardupilot => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            },
            base_mode: base,
            system_status: match self.cfg.flavour {
                // PX4: ACTIVE whenever armed, on the ground too.
                Flavour::Px4 if self.armed => MavState::MAV_STATE_ACTIVE,
                // ArduCopter (`vehicle_system_status`): STANDBY while `land_complete` is
                // set — disarmed, or armed on the ground — and ACTIVE once flying.
                Flavour::Ardupilot if self.armed && !self.last_state.on_ground => {
                    MavState::MAV_STATE_ACTIVE
                }
                _ => MavState::MAV_STATE_STANDBY,
            },
            mavlink_version: 3,
        })
    }

    fn send_heartbeat(&mut self, now: f64) {
        let msg = self.heartbeat_msg(None);
        if self.push(&msg) && self.pilot && self.pilot_notice.is_none() {
            self.pilot_notice = Some(now);
        }
    }

    fn send_telemetry(&mut self, now: f64, s: &VehicleState) {
        let ms = ((now - self.boot_t).max(0.0) * 1000.0) as u32;
        if self.pos_on {
            if !self.is_down(now) && !self.link_is_down(now) {
                self.last_pos_t = Some(now);
            }
            self.push(&MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms: ms,
                x: s.pos[0] as f32,
                y: s.pos[1] as f32,
                z: s.pos[2] as f32,
                vx: s.vel[0] as f32,
                vy: s.vel[1] as f32,
                vz: s.vel[2] as f32,
            }));
        }
        if self.att_on {
            self.push(&MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: ms,
                roll: s.rpy[0] as f32,
                pitch: s.rpy[1] as f32,
                yaw: s.rpy[2] as f32,
                rollspeed: s.rates[0] as f32,
                pitchspeed: s.rates[1] as f32,
                yawspeed: s.rates[2] as f32,
            }));
        }
        if self.alt_on {
            let rel = -s.pos[2] as f32;
            self.push(&MavMessage::ALTITUDE(ALTITUDE_DATA {
                time_usec: ((now - self.boot_t).max(0.0) * 1e6) as u64,
                altitude_monotonic: self.cfg.home_amsl_m as f32 + rel,
                altitude_amsl: self.cfg.home_amsl_m as f32 + rel,
                altitude_local: rel,
                altitude_relative: rel,
                altitude_terrain: f32::NAN,
                bottom_clearance: rel,
            }));
        }
    }

    fn send_ext(&mut self, s: &VehicleState) {
        let landed = if !self.armed || s.on_ground {
            MavLandedState::MAV_LANDED_STATE_ON_GROUND
        } else {
            match self.mode {
                Mode::Takeoff => MavLandedState::MAV_LANDED_STATE_TAKEOFF,
                Mode::Land => MavLandedState::MAV_LANDED_STATE_LANDING,
                _ => MavLandedState::MAV_LANDED_STATE_IN_AIR,
            }
        };
        self.push(&MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
            landed_state: landed,
        }));
    }

    fn status(&mut self, severity: MavSeverity, text: &str) {
        let mut t = [0u8; 50];
        let b = text.as_bytes();
        let n = b.len().min(50);
        t[..n].copy_from_slice(&b[..n]);
        self.push(&MavMessage::STATUSTEXT(STATUSTEXT_DATA {
            severity,
            text: t.into(),
            ..Default::default()
        }));
    }

    /// Queue a message with our own key; false if suppressed (link down, rebooting).
    fn push(&mut self, msg: &MavMessage) -> bool {
        let key = self.key.clone();
        self.push_msg(msg, key.as_ref(), false)
    }

    fn push_msg(&mut self, msg: &MavMessage, key: Option<&SigningKey>, spoof: bool) -> bool {
        if self.is_down(self.now) || self.link_is_down(self.now) {
            self.rec.counters.frames_suppressed += 1;
            return false;
        }
        let mut buf = [0u8; MAX_FRAME];
        let n = self.enc.encode_with(msg, key, &mut buf);
        if spoof {
            self.rec.counters.frames_spoofed += 1;
        }
        self.queue(&buf[..n]);
        true
    }

    fn send_payload(&mut self, id: u32, payload: &[u8]) {
        if self.is_down(self.now) || self.link_is_down(self.now) {
            self.rec.counters.frames_suppressed += 1;
            return;
        }
        let mut buf = [0u8; MAX_FRAME];
        let key = self.key.clone();
        let n = self.enc.encode_payload(id, payload, key.as_ref(), &mut buf);
        self.queue(&buf[..n]);
    }

    fn queue(&mut self, frame: &[u8]) {
        self.rec.counters.frames_sent += 1;
        let Some(how) = self.corrupt.pop_front() else {
            self.out.push_back(frame.to_vec());
            return;
        };
        self.rec.counters.frames_corrupted += 1;
        let mut f = frame.to_vec();
        match how {
            CorruptKind::BitFlip => {
                let i = self.rng.gen_range(1..f.len());
                f[i] ^= 1 << self.rng.gen_range(0..8);
            }
            CorruptKind::Truncate => {
                let n = self.rng.gen_range(1..f.len());
                f.truncate(n);
            }
            CorruptKind::Garbage => {
                let n = self.rng.gen_range(1..32);
                let mut g: Vec<u8> = (0..n).map(|_| self.rng.gen()).collect();
                g[0] = 0xFD; // a false start byte, the nastiest kind of garbage
                g.extend_from_slice(&f);
                f = g;
            }
        }
        self.out.push_back(f);
    }
}

/// The EXTENDED_SYS_STATE schedule after boot: PX4 streams it (`ext_state_hz`);
/// ArduCopter sends it only once a MAV_CMD_SET_MESSAGE_INTERVAL asks for it.
fn ext_schedule(cfg: &FcConfig, now: f64) -> Periodic {
    let mut p = Periodic::new(cfg.ext_state_hz, now);
    if cfg.flavour == Flavour::Ardupilot {
        p.interval = 0.0;
    }
    p
}

/// Where the vehicle stops if it brakes now (2.5 m/s² horizontally, 2 m/s² vertically).
fn stopping_point(s: &VehicleState) -> [f64; 3] {
    let brake = |v: f64, a: f64| v * v.abs() / (2.0 * a);
    [
        s.pos[0] + brake(s.vel[0], 2.5),
        s.pos[1] + brake(s.vel[1], 2.5),
        (s.pos[2] + brake(s.vel[2], 2.0)).min(0.0),
    ]
}
