//! The emulated autopilot: a sans-I/O state machine. Bytes in ([`FcEmulator::receive`]),
//! time passes ([`FcEmulator::update`], which returns the command for the vehicle's velocity
//! controller), frames out ([`FcEmulator::drain_outgoing`]). No sockets, no clock of its own,
//! so the same code runs in lockstep tests with a fake clock and in real-time HIL.

use std::collections::VecDeque;

use mavlink::dialects::common::{
    MavAutopilot, MavLandedState, MavMessage, MavModeFlag, MavSeverity, MavState, MavType,
    MavVtolState, PositionTargetTypemask, ALTITUDE_DATA, ATTITUDE_DATA, EXTENDED_SYS_STATE_DATA,
    HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, RC_CHANNELS_DATA, STATUSTEXT_DATA,
};
use mavlink::Message as _;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::codec::{Encoder, Parser, RawCommand, RawLocalSetpoint, RxFrame, SigningKey, MAX_FRAME};
use super::config::{FcConfig, LossAction};
use super::modes::{airborne_mode, boot_mode, parse_mode_name, Flavour, Mode};
use super::record::{
    CommandRecord, FcSummary, FlightRecord, ModeChange, Note, SetpointRecord, SetpointVerdict,
    UnsafeReason,
};
use super::script::{CorruptKind, EventKind, ScriptedEvent, SpoofSigning};
use super::vehicle::{wrap_pi, VehicleCommand, VehicleState};
use xnav_proto::mav::msg;

/// MAV_CMD ids the emulator understands.
pub use xnav_proto::mav::cmd;

/// MAV_RESULT values, from the dialect.
pub mod result {
    use mavlink::dialects::common::MavResult;

    /// Done.
    pub const ACCEPTED: u8 = MavResult::MAV_RESULT_ACCEPTED as u8;
    /// Valid but not now.
    pub const TEMPORARILY_REJECTED: u8 = MavResult::MAV_RESULT_TEMPORARILY_REJECTED as u8;
    /// Invalid / not allowed.
    pub const DENIED: u8 = MavResult::MAV_RESULT_DENIED as u8;
    /// Unknown command.
    pub const UNSUPPORTED: u8 = MavResult::MAV_RESULT_UNSUPPORTED as u8;
    /// Failed.
    pub const FAILED: u8 = MavResult::MAV_RESULT_FAILED as u8;
}

/// The magic number that forces disarming in the air (MAV_CMD_COMPONENT_ARM_DISARM param2).
const FORCE_MAGIC: f32 = 21196.0;
/// Mask bits of SET_POSITION_TARGET_LOCAL_NED (set = ignore).
const M_POS: u16 = PositionTargetTypemask::POSITION_TARGET_TYPEMASK_X_IGNORE.bits()
    | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Y_IGNORE.bits()
    | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_Z_IGNORE.bits();
const M_VEL: u16 = PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VX_IGNORE.bits()
    | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VY_IGNORE.bits()
    | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_VZ_IGNORE.bits();
const M_ACC: u16 = PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AX_IGNORE.bits()
    | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AY_IGNORE.bits()
    | PositionTargetTypemask::POSITION_TARGET_TYPEMASK_AZ_IGNORE.bits();
const M_FORCE: u16 = PositionTargetTypemask::POSITION_TARGET_TYPEMASK_FORCE_SET.bits();
const M_YAW: u16 = PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_IGNORE.bits();
const M_YAW_RATE: u16 = PositionTargetTypemask::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE.bits();
/// Frames a companion may use.
use xnav_proto::mav::{FRAME_BODY_NED, FRAME_LOCAL_NED};

mod control;
mod events;
mod inputs;
mod outputs;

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

/// RC_CHANNELS rate (Hz), as a radio's telemetry stream sends it.
const RC_HZ: f64 = 5.0;

/// The radio at rest: sticks centred (channels 1-4), every switch low.
const RC_IDLE: [u16; 18] = [
    1500, 1500, 1500, 1500, 1000, 1000, 1000, 1000, 1000, 1000, 1000, 1000, 1000, 1000, 1000, 1000,
    0, 0,
];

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
    /// LOCAL_POSITION_NED schedule.
    tel: Periodic,
    /// ATTITUDE schedule.
    att_s: Periodic,
    /// ALTITUDE schedule.
    alt_s: Periodic,
    ext: Periodic,
    /// RC_CHANNELS schedule.
    rc_stream: Periodic,
    /// The pilot's radio: channel 1..18 pulse widths (µs; 0 = not sent).
    rc: [u16; 18],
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
    /// Set while [`FcEmulator::receive_between`] handles bytes whose arrival at the socket
    /// the kernel stamped.
    rx_socket_t: Option<f64>,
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
            tel: Periodic::new(cfg.position_hz(), 0.0),
            att_s: Periodic::new(cfg.attitude_rate_hz(), 0.0),
            alt_s: Periodic::new(cfg.altitude_rate_hz(), 0.0),
            ext: ext_schedule(&cfg, 0.0),
            rc_stream: Periodic::new(RC_HZ, 0.0),
            rc: RC_IDLE,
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
            rx_socket_t: None,
            rec: FlightRecord::default(),
            cfg,
        })
    }

    /// A note from outside the emulator into its record (the harness's watchdog), at `t`.
    pub fn add_note(&mut self, t: f64, kind: &'static str, detail: String) {
        self.note(t, kind, detail);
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

    /// Start armed and hovering in the mode a take-off leaves the vehicle in (a HIL run
    /// begins after the pilot took off, as on a real flight): PX4 AUTO.LOITER (its
    /// AUTO.TAKEOFF ends there), ArduPilot the pilot's LOITER.
    pub fn start_airborne(&mut self) {
        self.armed = true;
        self.mode = airborne_mode(self.cfg.flavour);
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
    /// not blamed on the companion. `socket_t`: when the bytes reached the link's socket
    /// (the kernel's stamp, s on the emulator's clock), if known, recorded with a setpoint.
    pub fn receive_between(
        &mut self,
        earliest: f64,
        now: f64,
        bytes: &[u8],
        datagram: bool,
        socket_t: Option<f64>,
    ) {
        self.rx_earliest = Some(earliest.min(now));
        self.rx_socket_t = socket_t;
        self.receive(now, bytes, datagram);
        self.rx_earliest = None;
        self.rx_socket_t = None;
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
