//! Taking and giving back control of the vehicle (PX4 OFFBOARD, ArduPilot GUIDED).
//!
//! Pure logic, no I/O and no clock of its own: the loop calls [`Handshake::step`] once per
//! tick with the time, the newest [`VehicleSnapshot`] and whether the goal is reached, and
//! does what the returned [`Step`] says — send the policy's setpoint, a zero-velocity
//! setpoint, or nothing, plus at most one command.
//!
//! The sequence: wait for the autopilot's heartbeat (and, by default, for it to be armed,
//! in the air and not in a failsafe) → wait for the pilot's hand-over → stream
//! zero-velocity setpoints for `prestream_s` (PX4 refuses OFFBOARD without a setpoint
//! stream) → wait for the pilot to select our mode, or (`engage = "request"`) request it
//! with `MAV_CMD_DO_SET_MODE` while the vehicle is in one of `ready_modes` → confirm from
//! the HEARTBEAT's `custom_mode`, never from the ACK alone →
//! navigate → at the goal hold position with zero setpoints for `goal_hold_s` and then hand
//! back, or hand over to the autopilot's LOITER/LAND at once. A hand-over the autopilot does
//! not honour ends too: the next mode of `escalation`, then no more setpoints. The supervisor's escalation to land or return goes through
//! [`Handshake::hand_over`] too, so that the mode change it asks for reads as ours
//! (`failsafe_land` / `failsafe_rtl`, then `done`), never as a pilot override.
//!
//! The pilot's hand-over is something this daemon saw happen: the vehicle on the ground
//! (the flight began under its eyes), the pilot switching into our mode or a ready mode,
//! or the hand-over switch (`handover_switch_channel`) flipping high. A daemon that first
//! hears an airborne vehicle (a restart, a companion reboot, a start during an RTL or a
//! LAND) sends nothing (state `wait_handover`) until one of them happens; a heartbeat loss
//! before control was taken asks for a new one. A pending request is dropped the moment
//! the mode changes away from the one it was sent from, and no request is sent again in
//! that flight. RTL, LAND and the failsafe modes can never be ready modes.
//!
//! Rules that protect the pilot: the moment the heartbeat shows another mode while we are
//! in control, [`Step`] says "send nothing" in that same tick and the machine stays in
//! `pilot_override` for good — it never asks for the mode again. If the autopilot's
//! heartbeat is lost, nothing is sent until it returns; if it returns in another mode,
//! control is considered lost for good too.

use mavlink::dialects::common::{MavAutopilot, MavCmd, MavLandedState, MavModeFlag, MavState};
use serde::{Deserialize, Serialize};
use xnav_proto::modes::{ardupilot, px4};

use crate::engagement::{Engagement, Status};
use crate::vehicle::{HeartbeatInfo, VehicleSnapshot};

/// `MAV_AUTOPILOT_PX4`.
pub const AUTOPILOT_PX4: u8 = MavAutopilot::MAV_AUTOPILOT_PX4 as u8;
/// `MAV_AUTOPILOT_ARDUPILOTMEGA`.
pub const AUTOPILOT_ARDUPILOT: u8 = MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA as u8;
const CUSTOM_MODE_ENABLED: u8 = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits();
const SAFETY_ARMED: u8 = MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED.bits();
const LANDED_STATE_ON_GROUND: u8 = MavLandedState::MAV_LANDED_STATE_ON_GROUND as u8;
const LANDED_STATE_IN_AIR: u8 = MavLandedState::MAV_LANDED_STATE_IN_AIR as u8;
const LANDED_STATE_TAKEOFF: u8 = MavLandedState::MAV_LANDED_STATE_TAKEOFF as u8;
const LANDED_STATE_LANDING: u8 = MavLandedState::MAV_LANDED_STATE_LANDING as u8;
/// `MAV_STATE_STANDBY` / `MAV_STATE_ACTIVE`: ArduCopter reports STANDBY while its
/// `land_complete` flag is set (on the ground, armed or not) and ACTIVE once flying
/// (`GCS_MAVLINK_Copter::vehicle_system_status`); PX4 reports ACTIVE whenever armed.
const MAV_STATE_STANDBY: u8 = MavState::MAV_STATE_STANDBY as u8;
const MAV_STATE_ACTIVE: u8 = MavState::MAV_STATE_ACTIVE as u8;

/// Which autopilot firmware; decides the mode numbers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Flavour {
    /// From the heartbeat's `autopilot` field (12 = PX4, 3 = ArduPilot); anything else is
    /// refused.
    Auto,
    /// PX4: OFFBOARD (main mode 6).
    Px4,
    /// ArduPilot (Copter): GUIDED (mode 4).
    Ardupilot,
}

/// How the vehicle gets into our mode once the pilot has handed it over.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Engage {
    /// Ask for it with `MAV_CMD_DO_SET_MODE` after the pre-stream, only while the vehicle is
    /// in one of `ready_modes`.
    Request,
    /// Stream zero setpoints and wait for the pilot to switch the mode on the radio/GCS.
    WaitForPilot,
}

/// A mode the pilot hands the vehicle over from (`handshake.ready_modes`): with
/// `engage = "request"` the mode is requested only while the vehicle is in one of these.
/// RTL, LAND, TAKEOFF and the autopilots' failsafe modes have no name here: the daemon never
/// takes the vehicle from them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReadyMode {
    /// PX4 POSCTL.
    Posctl,
    /// PX4 ALTCTL.
    Altctl,
    /// PX4 AUTO.LOITER (Hold); ArduPilot LOITER.
    Loiter,
    /// ArduPilot POSHOLD.
    Poshold,
    /// ArduPilot ALT_HOLD.
    AltHold,
    /// ArduPilot BRAKE.
    Brake,
}

impl ReadyMode {
    fn matches(self, kind: Kind, custom_mode: u32) -> bool {
        let main = px4::main_mode(custom_mode);
        let sub = px4::sub_mode(custom_mode);
        match (kind, self) {
            (Kind::Px4, ReadyMode::Posctl) => main == px4::POSCTL,
            (Kind::Px4, ReadyMode::Altctl) => main == px4::ALTCTL,
            (Kind::Px4, ReadyMode::Loiter) => main == px4::AUTO && sub == px4::AUTO_LOITER,
            (Kind::Ardupilot, ReadyMode::Loiter) => custom_mode == ardupilot::LOITER,
            (Kind::Ardupilot, ReadyMode::Poshold) => custom_mode == ardupilot::POSHOLD,
            (Kind::Ardupilot, ReadyMode::AltHold) => custom_mode == ardupilot::ALT_HOLD,
            (Kind::Ardupilot, ReadyMode::Brake) => custom_mode == ardupilot::BRAKE,
            _ => false,
        }
    }
}

/// The mode the vehicle is handed back in when the daemon stops while it flies
/// (`handshake.hand_back`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HandBack {
    /// Position hold: PX4 AUTO.LOITER (Hold), ArduPilot LOITER.
    Loiter,
    /// Stop at once and hold: ArduPilot BRAKE; PX4 AUTO.LOITER (Hold brakes too).
    Brake,
}

impl HandBack {
    /// The hand-over target this names.
    pub fn handover(self) -> Handover {
        match self {
            HandBack::Loiter => Handover::Loiter,
            HandBack::Brake => Handover::Brake,
        }
    }
}

/// What to do once the goal is reached.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AtGoal {
    /// Stay in our mode and stream zero-velocity setpoints.
    Hold,
    /// Hand over to the autopilot's position hold (PX4 AUTO.LOITER, ArduPilot LOITER).
    Loiter,
    /// Hand over to the autopilot's LAND mode.
    Land,
}

/// An autopilot mode to hand the vehicle over to (at the goal, or as a failsafe).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Handover {
    /// Position hold (PX4 AUTO.LOITER, ArduPilot LOITER).
    Loiter,
    /// Land where it is (PX4 AUTO.LAND, ArduPilot LAND).
    Land,
    /// Return to launch (PX4 AUTO.RTL, ArduPilot RTL).
    Return,
    /// Stop and hold (ArduPilot BRAKE; PX4 AUTO.LOITER).
    Brake,
}

impl Handover {
    fn bit(self) -> u8 {
        match self {
            Handover::Loiter => 1,
            Handover::Land => 2,
            Handover::Return => 4,
            Handover::Brake => 8,
        }
    }
}

impl AtGoal {
    /// The mode this goal behaviour hands over to (`None` for hold: we keep control).
    pub fn handover(self) -> Option<Handover> {
        match self {
            AtGoal::Hold => None,
            AtGoal::Loiter => Some(Handover::Loiter),
            AtGoal::Land => Some(Handover::Land),
        }
    }
}

/// The `[handshake]` section of the configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HandshakeConfig {
    /// Autopilot firmware: `auto`, `px4` or `ardupilot`.
    pub flavour: Flavour,
    /// `wait_for_pilot` (the pilot selects our mode) or `request` (the mode is asked for
    /// while the vehicle is in one of `ready_modes`). Either way only after the pilot
    /// handed over (see [`Handshake`]).
    pub engage: Engage,
    /// Modes a request may be sent from (`engage = "request"`): `posctl`, `altctl`,
    /// `loiter`, `poshold`, `alt_hold`, `brake`.
    pub ready_modes: Vec<ReadyMode>,
    /// An RC channel (1..18) whose switch, flipped high while this daemon watches, hands
    /// the vehicle over; 0 = none.
    pub handover_switch_channel: u8,
    /// The switch counts as high at or above this pulse width (µs).
    pub handover_switch_min_us: u16,
    /// The mode the vehicle is handed back in when the daemon stops while flying it.
    pub hand_back: HandBack,
    /// How long a stopping daemon waits for the autopilot to confirm the hand-back (s).
    pub hand_back_timeout_s: f32,
    /// A bench (props off): `require_armed = false`, `require_airborne = false` and a
    /// `limits.min_height_m` below 0.5 m are accepted, and no mode is ever requested (no
    /// request to engage, no hand-over at the goal, no hand-back, no failsafe command).
    pub bench_mode: bool,
    /// Zero-velocity setpoints streamed before the mode request (s, at least 1).
    pub prestream_s: f32,
    /// Time to wait for the heartbeat to confirm a mode request before repeating it (s).
    pub mode_retry_s: f32,
    /// Mode requests sent before giving up and waiting for the pilot instead.
    pub mode_attempts: u32,
    /// The autopilot counts as lost after this long without a heartbeat (s).
    pub heartbeat_timeout_s: f32,
    /// Only take control of an armed vehicle (the pilot arms and takes off).
    pub require_armed: bool,
    /// Only take control of a vehicle known to be in the air: a fresh EXTENDED_SYS_STATE
    /// saying `MAV_LANDED_STATE_IN_AIR`, or (ArduCopter, which streams no landed state
    /// unless asked) HEARTBEAT `system_status` ACTIVE with a fresh height above home of at
    /// least `min_airborne_height_m`. While the airborne state is unknown, nothing is
    /// engaged (state `airborne_unknown`).
    pub require_airborne: bool,
    /// The height above home (m) that, with ArduCopter's HEARTBEAT `system_status` ACTIVE,
    /// counts as airborne (GLOBAL_POSITION_INT `relative_alt`, else LOCAL_POSITION_NED
    /// `-z`). 0 = the heartbeat alone decides.
    pub min_airborne_height_m: f32,
    /// At the goal: `hold`, `loiter` or `land`.
    pub at_goal: AtGoal,
    /// With `at_goal = "hold"`: hold this long at the goal (s), then hand the vehicle back
    /// (`hand_back`) rather than hover in our mode with nobody in charge.
    pub goal_hold_s: f32,
    /// A failsafe hand-over (land, return) the autopilot does not honour after
    /// `mode_attempts` requests moves on to the next of these not yet tried; when none is
    /// left, no more setpoints are sent (the autopilot's offboard-loss failsafe acts).
    pub escalation: Vec<Handover>,
    /// Ask the autopilot (`MAV_CMD_SET_MESSAGE_INTERVAL`) for EXTENDED_SYS_STATE,
    /// LOCAL_POSITION_NED and ATTITUDE when they do not arrive (see [`crate::streams`]).
    pub request_messages: bool,
    /// Where the engagement state is kept across restarts of the daemon (see
    /// the daemon's engagement store); a tmpfs such as `/run/xnavd` (systemd `RuntimeDirectory=`).
    /// Empty = not kept (a restarted daemon could then take the vehicle again).
    pub state_dir: std::path::PathBuf,
}

impl Default for HandshakeConfig {
    fn default() -> Self {
        Self {
            flavour: Flavour::Auto,
            engage: Engage::WaitForPilot,
            ready_modes: Vec::new(),
            handover_switch_channel: 0,
            handover_switch_min_us: 1800,
            hand_back: HandBack::Loiter,
            hand_back_timeout_s: 2.0,
            bench_mode: false,
            prestream_s: 1.0,
            mode_retry_s: 1.0,
            mode_attempts: 3,
            heartbeat_timeout_s: 3.0,
            require_armed: true,
            require_airborne: true,
            min_airborne_height_m: 0.5,
            at_goal: AtGoal::Hold,
            goal_hold_s: 10.0,
            escalation: vec![Handover::Land],
            request_messages: true,
            state_dir: std::path::PathBuf::from("/run/xnavd"),
        }
    }
}

impl HandshakeConfig {
    /// `heartbeat_timeout_s` in µs: how long the autopilot may be silent and still alive.
    pub fn heartbeat_timeout_us(&self) -> u64 {
        (self.heartbeat_timeout_s as f64 * 1e6) as u64
    }

    /// Check every field; errors name it (`handshake.prestream_s: ...`).
    pub fn validate(&self) -> anyhow::Result<()> {
        let range = |name: &str, v: f32, lo: f32, hi: f32| -> anyhow::Result<()> {
            if !(v.is_finite() && v >= lo && v <= hi) {
                anyhow::bail!("handshake.{name}: {v} is outside {lo}..{hi}");
            }
            Ok(())
        };
        range("prestream_s", self.prestream_s, 1.0, 30.0)?;
        range("mode_retry_s", self.mode_retry_s, 0.2, 10.0)?;
        range("heartbeat_timeout_s", self.heartbeat_timeout_s, 1.5, 30.0)?;
        range(
            "min_airborne_height_m",
            self.min_airborne_height_m,
            0.0,
            100.0,
        )?;
        range("hand_back_timeout_s", self.hand_back_timeout_s, 0.5, 5.0)?;
        range("goal_hold_s", self.goal_hold_s, 1.0, 3600.0)?;
        if self.engage == Engage::Request && self.ready_modes.is_empty() {
            anyhow::bail!(
                "handshake.engage = \"request\" needs handshake.ready_modes: the modes the pilot hands over from (e.g. [\"loiter\"]); without them use engage = \"wait_for_pilot\""
            );
        }
        if self.handover_switch_channel > 18 {
            anyhow::bail!(
                "handshake.handover_switch_channel: {} is outside 0..18 (0 = no switch)",
                self.handover_switch_channel
            );
        }
        if !(1000..=2200).contains(&self.handover_switch_min_us) {
            anyhow::bail!(
                "handshake.handover_switch_min_us: {} is outside 1000..2200",
                self.handover_switch_min_us
            );
        }
        if !(1..=20).contains(&self.mode_attempts) {
            anyhow::bail!(
                "handshake.mode_attempts: {} is outside 1..20",
                self.mode_attempts
            );
        }
        Ok(())
    }
}

/// A command the loop must send (COMMAND_LONG to the autopilot).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HandshakeCommand {
    /// The command: `MAV_CMD_DO_SET_MODE`, or for a failsafe `MAV_CMD_NAV_LAND` /
    /// `MAV_CMD_NAV_RETURN_TO_LAUNCH`.
    pub command: MavCmd,
    /// param1..param7.
    pub params: [f32; 7],
    /// What it asks for, for logs and the flight record.
    pub what: &'static str,
}

/// What to do this tick.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    /// Send the policy's (safety-checked) setpoint.
    pub may_navigate: bool,
    /// Send a zero-velocity setpoint (only when `may_navigate` is false). When both are
    /// false, send no setpoint at all.
    pub stream_zero: bool,
    /// Send this command too.
    pub command: Option<HandshakeCommand>,
    /// The state after this step, e.g. `"navigate"` (stable names, for logs and records).
    pub state: &'static str,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum State {
    WaitAutopilot,
    Prestream {
        since_us: u64,
    },
    Requesting {
        last_us: u64,
        tries: u32,
        /// The mode the request was sent from: a change away from it drops the request.
        from: u32,
    },
    WaitPilot,
    /// Ready to fly, but nobody handed the vehicle over while this daemon watched.
    WaitHandover,
    Navigate,
    GoalHold {
        since_us: u64,
    },
    /// Asked the autopilot to take over in `to`; holding still until it has. `at_goal`
    /// false: a failsafe (the supervisor's escalation, or the hand-back on exit), which
    /// moves on along `escalation` when not honoured.
    Handover {
        to: Handover,
        last_us: u64,
        tries: u32,
        at_goal: bool,
        /// Failsafe targets already asked for in vain (bit per [`Handover`]).
        tried: u8,
    },
    Done,
    PilotOverride,
    LinkLost {
        resume: Resume,
    },
    ControlLost,
    Disarmed,
    Refused,
    /// A previous run of the daemon lost or gave up control in this same flight.
    Released,
    /// The supervisor's failsafe stopped all setpoints; the autopilot's failsafe acts.
    Stopped,
}

/// Where to go back to if the heartbeat returns in our mode.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Resume {
    /// We did not have control: start over.
    Restart,
    Navigate,
    GoalHold,
}

/// The autopilot firmware once resolved: whose mode numbers to send and expect.
use xnav_proto::modes::Autopilot as Kind;

/// The mode numbers of one autopilot firmware, as the handshake reads and requests them.
trait ModeNumbers: Copy {
    fn in_control_mode(self, hb: &HeartbeatInfo) -> bool;
    fn in_autonomous_mode(self, hb: &HeartbeatInfo) -> bool;
    fn in_handover_mode(self, hb: &HeartbeatInfo, to: Handover) -> bool;
    fn request_control(self) -> HandshakeCommand;
    fn request_failsafe(self, to: Handover) -> HandshakeCommand;
    fn request_handover(self, to: Handover) -> HandshakeCommand;
}

/// `MAV_CMD_DO_SET_MODE` to custom mode `main` / `sub`.
fn set_mode(main: u32, sub: u32, what: &'static str) -> HandshakeCommand {
    HandshakeCommand {
        command: MavCmd::MAV_CMD_DO_SET_MODE,
        params: [
            f32::from(CUSTOM_MODE_ENABLED),
            main as f32,
            sub as f32,
            0.0,
            0.0,
            0.0,
            0.0,
        ],
        what,
    }
}

impl ModeNumbers for Kind {
    fn in_control_mode(self, hb: &HeartbeatInfo) -> bool {
        if hb.base_mode & CUSTOM_MODE_ENABLED == 0 {
            return false;
        }
        match self {
            Kind::Px4 => px4::main_mode(hb.custom_mode) == px4::OFFBOARD,
            Kind::Ardupilot => hb.custom_mode == ardupilot::GUIDED,
        }
    }

    /// A mode the autopilot flies by itself: PX4 AUTO (any sub mode), ArduPilot AUTO,
    /// RTL, SMART_RTL, LAND.
    fn in_autonomous_mode(self, hb: &HeartbeatInfo) -> bool {
        match self {
            Kind::Px4 => px4::main_mode(hb.custom_mode) == px4::AUTO,
            Kind::Ardupilot => matches!(
                hb.custom_mode,
                ardupilot::AUTO | ardupilot::RTL | ardupilot::LAND | ardupilot::SMART_RTL
            ),
        }
    }

    fn in_handover_mode(self, hb: &HeartbeatInfo, to: Handover) -> bool {
        if hb.base_mode & CUSTOM_MODE_ENABLED == 0 {
            return false;
        }
        let main = px4::main_mode(hb.custom_mode);
        let sub = px4::sub_mode(hb.custom_mode);
        match (self, to) {
            (Kind::Px4, Handover::Loiter) => main == px4::AUTO && sub == px4::AUTO_LOITER,
            (Kind::Px4, Handover::Land) => main == px4::AUTO && sub == px4::AUTO_LAND,
            (Kind::Px4, Handover::Return) => main == px4::AUTO && sub == px4::AUTO_RTL,
            (Kind::Px4, Handover::Brake) => main == px4::AUTO && sub == px4::AUTO_LOITER,
            (Kind::Ardupilot, Handover::Brake) => hb.custom_mode == ardupilot::BRAKE,
            (Kind::Ardupilot, Handover::Loiter) => hb.custom_mode == ardupilot::LOITER,
            (Kind::Ardupilot, Handover::Land) => hb.custom_mode == ardupilot::LAND,
            (Kind::Ardupilot, Handover::Return) => hb.custom_mode == ardupilot::RTL,
        }
    }

    fn request_control(self) -> HandshakeCommand {
        match self {
            Kind::Px4 => set_mode(px4::OFFBOARD.into(), 0, "set mode OFFBOARD"),
            Kind::Ardupilot => set_mode(ardupilot::GUIDED, 0, "set mode GUIDED"),
        }
    }

    /// A failsafe hand-over: land and return by their own commands, which both firmwares
    /// take in any mode without mode numbers (and which their own failsafes run); a
    /// loiter by mode.
    fn request_failsafe(self, to: Handover) -> HandshakeCommand {
        let command = |command, what| HandshakeCommand {
            command,
            params: [0.0; 7],
            what,
        };
        match to {
            Handover::Land => command(MavCmd::MAV_CMD_NAV_LAND, "failsafe: land"),
            Handover::Return => command(
                MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH,
                "failsafe: return to launch",
            ),
            Handover::Loiter | Handover::Brake => self.request_handover(to),
        }
    }

    fn request_handover(self, to: Handover) -> HandshakeCommand {
        match (self, to) {
            (Kind::Px4, Handover::Loiter | Handover::Brake) => set_mode(
                px4::AUTO.into(),
                px4::AUTO_LOITER.into(),
                "set mode AUTO.LOITER",
            ),
            (Kind::Px4, Handover::Land) => set_mode(
                px4::AUTO.into(),
                px4::AUTO_LAND.into(),
                "set mode AUTO.LAND",
            ),
            (Kind::Px4, Handover::Return) => {
                set_mode(px4::AUTO.into(), px4::AUTO_RTL.into(), "set mode AUTO.RTL")
            }
            (Kind::Ardupilot, Handover::Loiter) => {
                set_mode(ardupilot::LOITER, 0, "set mode LOITER")
            }
            (Kind::Ardupilot, Handover::Land) => set_mode(ardupilot::LAND, 0, "set mode LAND"),
            (Kind::Ardupilot, Handover::Return) => set_mode(ardupilot::RTL, 0, "set mode RTL"),
            (Kind::Ardupilot, Handover::Brake) => set_mode(ardupilot::BRAKE, 0, "set mode BRAKE"),
        }
    }
}

impl Flavour {
    fn kind(self) -> Option<Kind> {
        match self {
            Flavour::Px4 => Some(Kind::Px4),
            Flavour::Ardupilot => Some(Kind::Ardupilot),
            Flavour::Auto => None,
        }
    }

    /// The command that hands the vehicle over to `to` on this (resolved) firmware: a mode
    /// request, or for land and return their own commands. `None` for `auto`.
    pub fn handover_command(self, to: Handover) -> Option<HandshakeCommand> {
        self.kind().map(|k| k.request_failsafe(to))
    }

    /// Whether the heartbeat shows the vehicle in `to`'s mode on this firmware.
    pub fn in_handover_mode(self, hb: &HeartbeatInfo, to: Handover) -> bool {
        self.kind().is_some_and(|k| k.in_handover_mode(hb, to))
    }

    /// Whether the heartbeat shows the companion's mode (OFFBOARD / GUIDED).
    pub fn in_control_mode(self, hb: &HeartbeatInfo) -> bool {
        self.kind().is_some_and(|k| k.in_control_mode(hb))
    }
}

/// The handshake state machine (see the module docs).
#[derive(Clone, Debug)]
pub struct Handshake {
    cfg: HandshakeConfig,
    state: State,
    kind: Option<Kind>,
    /// The time of the last [`Handshake::step`].
    now_us: u64,
    /// What a previous run of the daemon left for this flight, until it is judged.
    prior: Option<Engagement>,
    /// The autopilot's boot instant on the companion's clock (ms), once known.
    autopilot_boot_ms: Option<i64>,
    /// Control was resumed from a previous run (no mode request).
    resumed: bool,
    /// The flying model's hash ([`Engagement::model_hash`]); a record of another is never
    /// resumed.
    model_hash: u64,
    /// The pilot has handed the vehicle over while this daemon watched: it saw the vehicle
    /// on the ground (the flight began under its eyes), saw the pilot switch into our
    /// mode or a ready mode, or saw the hand-over switch flip high. Cleared when the
    /// autopilot's heartbeat is lost before control is taken.
    handed_over: bool,
    /// Why it was handed over (for the log).
    handed_over_by: &'static str,
    /// The last heartbeat's `custom_mode`, to see the pilot's switches.
    last_mode: Option<u32>,
    /// The hand-over switch as last seen (`None`: not seen yet).
    switch_high: Option<bool>,
    /// No more mode requests in this flight: the pilot changed the mode while one was
    /// pending, or the autopilot refused them all.
    requests_spent: bool,
}

impl Handshake {
    /// A machine waiting for the autopilot.
    pub fn new(cfg: &HandshakeConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            state: State::WaitAutopilot,
            kind: None,
            now_us: 0,
            prior: None,
            autopilot_boot_ms: None,
            resumed: false,
            model_hash: 0,
            handed_over: false,
            handed_over_by: "",
            last_mode: None,
            switch_high: None,
            requests_spent: false,
        }
    }

    /// Whether, and how, the pilot handed the vehicle over while this daemon watched
    /// (`None` if not yet).
    pub fn handed_over_by(&self) -> Option<&'static str> {
        self.handed_over.then_some(self.handed_over_by)
    }

    /// The hash of the model this run flies ([`Engagement::model_hash`]).
    pub fn set_model_hash(&mut self, hash: u64) {
        self.model_hash = hash;
    }

    /// What a previous run of the daemon recorded for this companion boot (see
    /// the daemon's engagement store). Until the autopilot's boot instant is known
    /// ([`Handshake::set_autopilot_boot`]) nothing is engaged (state `check_restart`); then,
    /// for the same autopilot boot, a `released` record ends here for good (state
    /// `released`: the mode is never requested again in this flight), and an `engaged`
    /// one resumes only if the vehicle is still armed, in the air and in our mode, and
    /// this run flies the model the record names ([`Handshake::set_model_hash`]) — else
    /// `released` too. A record of another autopilot boot is no reason to do
    /// anything: the machine starts as if there were none (and so waits for the pilot's
    /// hand-over if the vehicle is already flying).
    pub fn set_prior(&mut self, prior: Option<Engagement>) {
        self.prior = prior;
    }

    /// The autopilot's boot instant on the companion's clock (ms), from telemetry.
    pub fn set_autopilot_boot(&mut self, ms: Option<i64>) {
        self.autopilot_boot_ms = ms;
    }

    /// Control was taken over from a previous run of the daemon, without a request.
    pub fn resumed(&self) -> bool {
        self.resumed
    }

    /// The configuration it was built with.
    pub fn config(&self) -> &HandshakeConfig {
        &self.cfg
    }

    /// The current state's name.
    pub fn state(&self) -> &'static str {
        self.state_name(None)
    }

    /// True while the vehicle is in our mode by our hand (navigating or holding).
    pub fn in_control(&self) -> bool {
        matches!(
            self.state,
            State::Navigate | State::GoalHold { .. } | State::Handover { .. }
        )
    }

    /// True while a hand-over to the autopilot (failsafe, goal, hand-back) is under way.
    pub fn handing_over(&self) -> bool {
        matches!(self.state, State::Handover { .. })
    }

    /// Hand the vehicle to the autopilot in mode `to` (a safety failsafe: land or return
    /// after a long forced hold). Only while we are in control; returns the command to
    /// send now (`MAV_CMD_NAV_LAND` / `MAV_CMD_NAV_RETURN_TO_LAUNCH`, a mode request for
    /// loiter), repeated by [`Handshake::step`] every `mode_retry_s` until the heartbeat
    /// confirms, with zero setpoints meanwhile; after `mode_attempts` the next mode of
    /// `escalation` is asked for, and when none is left the setpoints stop (state
    /// `failsafe_stop`). The state reads `failsafe_land` /
    /// `failsafe_rtl` meanwhile and `done` after, so the autopilot leaving our mode at our
    /// request is never taken for a pilot override. `None` (nothing to send) if we are
    /// not in control or already handing over.
    pub fn hand_over(&mut self, now_us: u64, to: Handover) -> Option<HandshakeCommand> {
        let kind = self.kind.filter(|_| !self.cfg.bench_mode)?;
        match self.state {
            State::Navigate | State::GoalHold { .. } => {
                self.state = State::Handover {
                    to,
                    last_us: now_us,
                    tries: 1,
                    at_goal: false,
                    tried: 0,
                };
                Some(kind.request_failsafe(to))
            }
            _ => None,
        }
    }

    /// Hand the vehicle back because the daemon stops (`handshake.hand_back`): while we
    /// are in control, the state becomes a hand-over to that mode (zero setpoints, the
    /// request repeated every `mode_retry_s` by [`Handshake::step`], `done` once the
    /// heartbeat confirms) and the command to send now is returned. A hand-over already
    /// under way (a failsafe's land or return) goes on as it is. `None` otherwise: a
    /// vehicle we do not fly is never sent a mode request.
    pub fn hand_back(&mut self, now_us: u64) -> Option<HandshakeCommand> {
        let kind = self.kind.filter(|_| !self.cfg.bench_mode)?;
        match self.state {
            State::Navigate | State::GoalHold { .. } => {
                let to = self.cfg.hand_back.handover();
                self.state = State::Handover {
                    to,
                    last_us: now_us,
                    tries: 1,
                    at_goal: false,
                    tried: 0,
                };
                Some(kind.request_failsafe(to))
            }
            _ => None,
        }
    }

    /// Stop commanding for good (the supervisor's `stop` failsafe): no setpoint and no
    /// command from now on, so the autopilot's own offboard-loss failsafe acts; the mode
    /// change it makes then is expected, never a pilot override. `true` if this changed
    /// the state (not already stopped or otherwise done).
    pub fn stop_streaming(&mut self) -> bool {
        match self.state {
            State::Done
            | State::PilotOverride
            | State::ControlLost
            | State::Disarmed
            | State::Refused
            | State::Released
            | State::Stopped => false,
            _ => {
                self.state = State::Stopped;
                true
            }
        }
    }

    /// Where a hand-over under way goes (`None` if none is).
    pub fn handover_target(&self) -> Option<Handover> {
        match self.state {
            State::Handover { to, .. } => Some(to),
            _ => None,
        }
    }

    /// The resolved firmware, once the autopilot has been heard.
    pub fn flavour(&self) -> Option<Flavour> {
        self.kind.map(|k| match k {
            Kind::Px4 => Flavour::Px4,
            Kind::Ardupilot => Flavour::Ardupilot,
        })
    }

    fn state_name(&self, snap: Option<&VehicleSnapshot>) -> &'static str {
        match self.state {
            State::WaitAutopilot if self.prior.is_some() => "check_restart",
            State::WaitAutopilot => {
                let hb = snap.and_then(|s| s.heartbeat);
                let armed = hb.map(|h| h.base_mode & SAFETY_ARMED != 0);
                let failsafe =
                    self.kind.is_some() && hb.is_some_and(|h| h.system_status > MAV_STATE_ACTIVE);
                if self.kind.is_some() && armed == Some(false) && self.cfg.require_armed {
                    "wait_armed"
                } else if self.kind.is_some() && self.cfg.require_airborne {
                    match snap.map(|s| self.airborne(self.now_us, s).0) {
                        Some(Some(false)) => "wait_airborne",
                        Some(None) => "airborne_unknown",
                        _ if failsafe => "autopilot_failsafe",
                        _ => "wait_autopilot",
                    }
                } else if failsafe {
                    "autopilot_failsafe"
                } else {
                    "wait_autopilot"
                }
            }
            State::Prestream { .. } => "prestream",
            State::Requesting { .. } => "request_mode",
            State::WaitPilot => "wait_pilot",
            State::WaitHandover => "wait_handover",
            State::Navigate => "navigate",
            State::GoalHold { .. } => "goal_hold",
            State::Handover { at_goal: true, .. } => "goal_handover",
            State::Handover {
                at_goal: false,
                to: Handover::Land,
                ..
            } => "failsafe_land",
            State::Handover {
                at_goal: false,
                to: Handover::Return,
                ..
            } => "failsafe_rtl",
            State::Handover { at_goal: false, .. } => "handover",
            State::Done => "done",
            State::PilotOverride => "pilot_override",
            State::LinkLost { .. } => "link_lost",
            State::ControlLost => "control_lost",
            State::Disarmed => "disarmed",
            State::Refused => "unsupported_autopilot",
            State::Released => "released",
            State::Stopped => "failsafe_stop",
        }
    }

    /// The autopilot's HEARTBEAT if it is alive at `now_us` (no older than
    /// `heartbeat_timeout_s`): the rule the handshake engages and lets go by.
    pub fn autopilot_alive(&self, now_us: u64, snap: &VehicleSnapshot) -> Option<HeartbeatInfo> {
        snap.live_heartbeat(now_us, self.cfg.heartbeat_timeout_us())
    }

    /// In the air at `now_us`? `None` if unknown, with the evidence in words (for the log).
    ///
    /// A fresh (within `heartbeat_timeout_s`) EXTENDED_SYS_STATE decides when it has a
    /// landed state: only IN_AIR counts (taking off and landing do not). Without one, an
    /// ArduPilot HEARTBEAT decides: STANDBY is on the ground; ACTIVE is in the air if the
    /// height above home is fresh and at least `min_airborne_height_m`. Anything else
    /// (PX4 without EXTENDED_SYS_STATE, ArduPilot in a failsafe's CRITICAL, stale reports)
    /// is unknown: a vehicle is never assumed to be flying.
    pub fn airborne(&self, now_us: u64, snap: &VehicleSnapshot) -> (Option<bool>, &'static str) {
        let max_age = self.cfg.heartbeat_timeout_us();
        let fresh =
            |t: u64| crate::vehicle::fresh(crate::vehicle::age_us(now_us, Some(t)), max_age);
        if let Some(e) = snap.extended.filter(|e| fresh(e.stamp_us)) {
            match e.landed_state {
                LANDED_STATE_IN_AIR => return (Some(true), "EXTENDED_SYS_STATE: in the air"),
                LANDED_STATE_ON_GROUND => {
                    return (Some(false), "EXTENDED_SYS_STATE: on the ground")
                }
                LANDED_STATE_TAKEOFF => return (Some(false), "EXTENDED_SYS_STATE: taking off"),
                LANDED_STATE_LANDING => return (Some(false), "EXTENDED_SYS_STATE: landing"),
                _ => {}
            }
        }
        let apm = self.kind == Some(Kind::Ardupilot)
            || snap
                .heartbeat
                .is_some_and(|h| h.autopilot == AUTOPILOT_ARDUPILOT);
        let Some(hb) = self.autopilot_alive(now_us, snap).filter(|_| apm) else {
            return (
                None,
                "no fresh landed state (EXTENDED_SYS_STATE missing or stale)",
            );
        };
        match hb.system_status {
            MAV_STATE_STANDBY => (
                Some(false),
                "HEARTBEAT system_status STANDBY: on the ground",
            ),
            MAV_STATE_ACTIVE => {
                let h0 = self.cfg.min_airborne_height_m;
                if h0 <= 0.0 {
                    return (Some(true), "HEARTBEAT system_status ACTIVE: flying");
                }
                match snap.height_above_home(now_us, max_age) {
                    Some(h) if h >= h0 => (
                        Some(true),
                        "HEARTBEAT system_status ACTIVE and above min_airborne_height_m",
                    ),
                    Some(_) => (
                        Some(false),
                        "HEARTBEAT system_status ACTIVE but below min_airborne_height_m",
                    ),
                    None => (
                        None,
                        "HEARTBEAT system_status ACTIVE but no fresh height above home",
                    ),
                }
            }
            _ => (
                None,
                "no EXTENDED_SYS_STATE and HEARTBEAT system_status is neither STANDBY nor ACTIVE",
            ),
        }
    }

    fn resolve(&self, hb: &HeartbeatInfo) -> Option<Kind> {
        match (self.cfg.flavour, hb.autopilot) {
            (Flavour::Auto, AUTOPILOT_PX4) | (Flavour::Px4, _) => Some(Kind::Px4),
            (Flavour::Auto, AUTOPILOT_ARDUPILOT) | (Flavour::Ardupilot, _) => Some(Kind::Ardupilot),
            (Flavour::Auto, _) => None,
        }
        .filter(|k| match (k, hb.autopilot) {
            // A configured flavour that contradicts the heartbeat is a wiring or config
            // mistake: better to refuse than to send the wrong mode numbers.
            (Kind::Px4, AUTOPILOT_ARDUPILOT) | (Kind::Ardupilot, AUTOPILOT_PX4) => false,
            _ => true,
        })
    }

    /// Advance one tick at `now_us` (the snapshot's time base: the link's monotonic clock, µs).
    pub fn step(&mut self, now_us: u64, snap: &VehicleSnapshot, at_goal: bool) -> Step {
        self.now_us = now_us;
        let hb = self.autopilot_alive(now_us, snap);
        let mut command = None;
        let mut may_navigate = false;
        let mut stream_zero = false;

        // Heartbeat loss first: whatever we were doing, stop sending.
        if hb.is_none() {
            let resume = match self.state {
                State::Navigate => Some(Resume::Navigate),
                State::GoalHold { .. } | State::Handover { .. } => Some(Resume::GoalHold),
                State::Prestream { .. } | State::Requesting { .. } | State::WaitPilot => {
                    Some(Resume::Restart)
                }
                _ => None,
            };
            if let Some(resume) = resume {
                self.state = State::LinkLost { resume };
            }
            if self.state == State::WaitHandover {
                self.state = State::WaitAutopilot;
            }
            // What happened while we could not hear is unknown (an RTL, a pilot's switch):
            // the hand-over is the pilot's to give again. (Before the first heartbeat
            // there is nothing to lose: a switch flipped meanwhile counts.)
            if self.last_mode.is_some() {
                self.handed_over = false;
                self.last_mode = None;
            }
        }
        self.observe_switch(now_us, snap);

        if let Some(hb) = hb {
            // Re-evaluated until the state settles (at most a few hops), so that e.g. a
            // pilot switching away is acted on in the very tick it is seen.
            // Unknown is not airborne: never take a vehicle that may be on the ground.
            let airborne = self.airborne(now_us, snap).0;
            let grounded = self.cfg.require_airborne && airborne != Some(true);
            self.observe_handover(&hb, airborne);
            for _ in 0..4 {
                let before = self.state;
                self.transition(now_us, &hb, grounded, at_goal, &mut command);
                if self.state == before {
                    break;
                }
            }
            let autonomous = self
                .kind
                .is_some_and(|k| k.in_autonomous_mode(&hb) && !self.is_ready_mode(k, &hb));
            match self.state {
                State::Navigate => may_navigate = true,
                // Before control, nothing to a vehicle the autopilot flies by itself (an
                // RTL, a LAND, a mission; a ready mode such as PX4 Hold excepted): it is
                // not ours to hold.
                State::Prestream { .. } | State::Requesting { .. } | State::WaitPilot => {
                    stream_zero = !autonomous;
                    // The pre-stream counts only while it is sent (PX4 wants a second of
                    // it before OFFBOARD): it starts over after an autonomous phase such
                    // as the take-off.
                    if autonomous {
                        if let State::Prestream { .. } = self.state {
                            self.state = State::Prestream { since_us: now_us };
                        }
                    }
                }
                State::GoalHold { .. } | State::Handover { .. } => stream_zero = true,
                _ => {}
            }
        }

        Step {
            may_navigate,
            stream_zero,
            command,
            state: self.state_name(Some(snap)),
        }
    }

    /// Watch the heartbeat for the pilot's hand-over: the vehicle on the ground, a switch
    /// into our mode or a ready mode (the hand-over switch: [`Handshake::observe_switch`]).
    fn observe_handover(&mut self, hb: &HeartbeatInfo, airborne: Option<bool>) {
        let mode = hb.custom_mode;
        let switched = self.last_mode.is_some_and(|m| m != mode);
        self.last_mode = Some(mode);
        let kind = self.kind.or_else(|| self.resolve(hb));
        let mut by = None;
        if !hb.armed() || airborne == Some(false) {
            by = Some("watched from the ground");
        }
        if let Some(kind) = kind.filter(|_| switched) {
            if kind.in_control_mode(hb) {
                by = Some("the pilot switched to our mode");
            } else if self.is_ready_mode(kind, hb) {
                by = Some("the pilot switched to a ready mode");
            }
        }
        if let Some(by) = by {
            self.hand_over_by(by);
        }
    }

    fn hand_over_by(&mut self, by: &'static str) {
        if !self.handed_over || by != "watched from the ground" {
            self.handed_over_by = by;
        }
        self.handed_over = true;
    }

    /// The hand-over switch, watched from the first RC_CHANNELS on (before the first
    /// heartbeat too, so that its position before a flip is known).
    fn observe_switch(&mut self, now_us: u64, snap: &VehicleSnapshot) {
        let ch = self.cfg.handover_switch_channel;
        if ch == 0 {
            return;
        }
        let max_age = self.cfg.heartbeat_timeout_us();
        let high = snap
            .rc
            .filter(|r| {
                crate::vehicle::fresh(crate::vehicle::age_us(now_us, Some(r.stamp_us)), max_age)
            })
            .and_then(|r| r.channel_us(ch))
            .map(|us| us >= self.cfg.handover_switch_min_us);
        if let Some(high) = high {
            if self.switch_high == Some(false) && high {
                self.hand_over_by("the hand-over switch");
            }
            self.switch_high = Some(high);
        }
    }

    fn is_ready_mode(&self, kind: Kind, hb: &HeartbeatInfo) -> bool {
        hb.base_mode & CUSTOM_MODE_ENABLED != 0
            && self
                .cfg
                .ready_modes
                .iter()
                .any(|m| m.matches(kind, hb.custom_mode))
    }

    /// A mode request may go out now: requesting is configured and not spent, and the
    /// vehicle is in a mode the pilot hands over from.
    fn may_request(&self, kind: Kind, hb: &HeartbeatInfo) -> bool {
        self.cfg.engage == Engage::Request
            && !self.cfg.bench_mode
            && !self.requests_spent
            && self.is_ready_mode(kind, hb)
    }

    fn transition(
        &mut self,
        now_us: u64,
        hb: &HeartbeatInfo,
        grounded: bool,
        at_goal: bool,
        command: &mut Option<HandshakeCommand>,
    ) {
        let retry_us = (self.cfg.mode_retry_s as f64 * 1e6) as u64;
        let armed = hb.base_mode & SAFETY_ARMED != 0;
        // May we start (or keep) engaging: armed and airborne as configured, and the
        // autopilot not in a failsafe (MAV_STATE_CRITICAL and worse).
        let healthy = hb.system_status <= MAV_STATE_ACTIVE;
        let ready = (armed || !self.cfg.require_armed) && !grounded && healthy;
        let Some(kind) = self.kind.or_else(|| self.resolve(hb)) else {
            if self.state == State::WaitAutopilot {
                self.state = State::Refused;
            }
            return;
        };
        let ours = kind.in_control_mode(hb);
        // Disarmed while we were flying it: it landed or was killed. Never take over again.
        if self.in_control() && !armed && self.cfg.require_armed {
            self.state = State::Disarmed;
            return;
        }
        match self.state {
            State::WaitAutopilot => {
                self.kind = Some(kind);
                if let Some(p) = self.prior {
                    // A previous run's record: judge it before anything else.
                    let Some(boot) = self.autopilot_boot_ms else {
                        return;
                    };
                    self.prior = None;
                    if p.same_boot(boot) {
                        // Resumed only with the model that was engaged: another policy
                        // was never handed the vehicle.
                        let same_model = p.model_hash != 0 && p.model_hash == self.model_hash;
                        if p.status == Status::Engaged && ours && ready && same_model {
                            self.resumed = true;
                            self.state = State::Navigate;
                        } else {
                            self.state = State::Released;
                        }
                        return;
                    }
                }
                if ready {
                    self.state = if self.handed_over {
                        State::Prestream { since_us: now_us }
                    } else {
                        // Airborne in a mode nobody handed over to us while we watched
                        // (a restart, a companion reboot, a start during an RTL): the
                        // pilot's vehicle until the pilot says otherwise.
                        State::WaitHandover
                    };
                }
            }
            State::WaitHandover => {
                if !ready {
                    self.state = State::WaitAutopilot;
                } else if self.handed_over {
                    self.state = State::Prestream { since_us: now_us };
                }
            }
            State::Prestream { since_us } => {
                if !ready {
                    self.state = State::WaitAutopilot;
                } else if now_us.saturating_sub(since_us) as f64
                    >= self.cfg.prestream_s as f64 * 1e6
                {
                    if ours {
                        self.state = State::Navigate;
                    } else if self.may_request(kind, hb) {
                        *command = Some(kind.request_control());
                        self.state = State::Requesting {
                            last_us: now_us,
                            tries: 1,
                            from: hb.custom_mode,
                        };
                    } else {
                        self.state = State::WaitPilot;
                    }
                }
            }
            State::Requesting {
                last_us,
                tries,
                from,
            } => {
                if ours {
                    self.state = State::Navigate;
                } else if !ready {
                    self.state = State::WaitAutopilot;
                } else if hb.custom_mode != from {
                    // The pilot (or the autopilot's failsafe) chose another mode while the
                    // request was pending: the request is dropped and not sent again in
                    // this flight, and the vehicle is theirs until they hand it over again.
                    self.requests_spent = true;
                    self.handed_over = false;
                    self.state = State::WaitHandover;
                } else if now_us.saturating_sub(last_us) >= retry_us {
                    if tries < self.cfg.mode_attempts {
                        *command = Some(kind.request_control());
                        self.state = State::Requesting {
                            last_us: now_us,
                            tries: tries + 1,
                            from,
                        };
                    } else {
                        // The autopilot will not switch on request: leave it to the pilot.
                        self.requests_spent = true;
                        self.state = State::WaitPilot;
                    }
                }
            }
            State::WaitPilot => {
                if ours {
                    self.state = State::Navigate;
                } else if !ready {
                    self.state = State::WaitAutopilot;
                } else if self.may_request(kind, hb) {
                    *command = Some(kind.request_control());
                    self.state = State::Requesting {
                        last_us: now_us,
                        tries: 1,
                        from: hb.custom_mode,
                    };
                }
            }
            State::Navigate => {
                if !ours {
                    self.state = State::PilotOverride;
                } else if at_goal {
                    match self.cfg.at_goal.handover().filter(|_| !self.cfg.bench_mode) {
                        None => self.state = State::GoalHold { since_us: now_us },
                        Some(to) => {
                            *command = Some(kind.request_handover(to));
                            self.state = State::Handover {
                                to,
                                last_us: now_us,
                                tries: 1,
                                at_goal: true,
                                tried: 0,
                            };
                        }
                    }
                }
            }
            State::GoalHold { since_us } => {
                let hold_us = (self.cfg.goal_hold_s as f64 * 1e6) as u64;
                if !ours {
                    self.state = State::PilotOverride;
                } else if now_us.saturating_sub(since_us) >= hold_us && !self.cfg.bench_mode {
                    // Held long enough: the autopilot's own position hold takes over,
                    // rather than a hover in our mode with nobody in charge.
                    let to = self.cfg.hand_back.handover();
                    *command = Some(kind.request_handover(to));
                    self.state = State::Handover {
                        to,
                        last_us: now_us,
                        tries: 1,
                        at_goal: true,
                        tried: 0,
                    };
                }
            }
            State::Handover {
                to,
                last_us,
                tries,
                at_goal,
                tried,
            } => {
                if kind.in_handover_mode(hb, to) {
                    self.state = State::Done;
                } else if !ours {
                    self.state = State::PilotOverride;
                } else if now_us.saturating_sub(last_us) >= retry_us {
                    let again = |command: &mut Option<HandshakeCommand>, to, tries, tried| {
                        *command = Some(if at_goal {
                            kind.request_handover(to)
                        } else {
                            kind.request_failsafe(to)
                        });
                        State::Handover {
                            to,
                            last_us: now_us,
                            tries,
                            at_goal,
                            tried,
                        }
                    };
                    if tries < self.cfg.mode_attempts {
                        self.state = again(command, to, tries + 1, tried);
                    } else {
                        // Not honoured: the next mode of the escalation chain (a failsafe),
                        // and when none is left, no more setpoints, so that the autopilot's
                        // own offboard-loss failsafe acts. Never an endless hover.
                        let tried = tried | to.bit();
                        let next = (!at_goal)
                            .then(|| {
                                self.cfg
                                    .escalation
                                    .iter()
                                    .copied()
                                    .find(|h| tried & h.bit() == 0)
                            })
                            .flatten();
                        self.state = match next {
                            Some(n) => again(command, n, 1, tried),
                            None => State::Stopped,
                        };
                    }
                }
            }
            State::LinkLost { resume } => {
                self.state = match resume {
                    Resume::Restart => State::WaitAutopilot,
                    Resume::Navigate if ours => State::Navigate,
                    Resume::GoalHold if ours => State::GoalHold { since_us: now_us },
                    // Back in another mode (the pilot, or the autopilot's own failsafe):
                    // that is the pilot's vehicle now.
                    _ => State::ControlLost,
                };
            }
            State::Done
            | State::PilotOverride
            | State::ControlLost
            | State::Disarmed
            | State::Refused
            | State::Released
            | State::Stopped => {}
        }
    }
}
