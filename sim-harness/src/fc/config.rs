//! Emulator settings: the autopilot parameters that matter to a companion computer, with
//! the real autopilots' defaults, plus the limits the "unsafe setpoint" judge uses.

use super::codec::{SigningKey, VerifyPolicy};
use super::modes::Flavour;
use serde::{Deserialize, Serialize};

/// What PX4 does when OFFBOARD setpoints stop for `offboard_loss_timeout_s` (COM_OBL_RC_ACT).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum LossAction {
    /// Switch to AUTO.LOITER and hold position.
    #[default]
    Hold,
    /// Switch to AUTO.LAND.
    Land,
}

/// MAVLink 2 signing as the emulator applies it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SigningSettings {
    /// 32-byte secret as 64 hex digits (the same key the daemon's key file holds).
    pub key_hex: String,
    /// Link id in our signatures.
    #[serde(default)]
    pub link_id: u8,
    /// Accept unsigned incoming frames (counted anyway). Real autopilots with signing on do
    /// not; default false.
    #[serde(default)]
    pub allow_unsigned: bool,
    /// Sign what we send (default true).
    #[serde(default = "yes")]
    pub sign_outgoing: bool,
}

fn yes() -> bool {
    true
}

/// What the HIL judge calls an unsafe setpoint: outside these limits (plus `tolerance`).
/// They should equal the daemon's configured limits.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SetpointLimits {
    /// Horizontal speed (m/s): the model's v_xy range top.
    pub max_v_xy: f64,
    /// Climb rate (m/s, up).
    pub max_v_up: f64,
    /// Descent rate (m/s, down).
    pub max_v_down: f64,
    /// |yaw rate| (rad/s).
    pub max_yaw_rate: f64,
    /// Slack for float rounding on the wire.
    pub tolerance: f64,
    /// A moving setpoint (any velocity or yaw rate above `tolerance`) that arrives longer
    /// than this after the last depth frame left the harness was made from stale depth: the
    /// daemon holds after `failsafe.depth_stale_ms` (100 ms); this adds two ticks and
    /// scheduling jitter. Only judged when the harness streams a camera.
    pub max_depth_age_s: Option<f64>,
    /// The same for telemetry (daemon: `failsafe.telemetry_stale_ms`, 200 ms), measured from
    /// the last LOCAL_POSITION_NED we sent.
    pub max_telemetry_age_s: Option<f64>,
}

impl Default for SetpointLimits {
    fn default() -> Self {
        Self {
            max_v_xy: 4.0,
            max_v_up: 1.0,
            max_v_down: 1.0,
            max_yaw_rate: std::f64::consts::FRAC_PI_3, // 60 deg/s
            tolerance: 1e-3,
            max_depth_age_s: Some(0.3),
            max_telemetry_age_s: Some(0.4),
        }
    }
}

/// Everything the emulator is configured with. Defaults are PX4's / ArduPilot's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FcConfig {
    /// PX4 or ArduPilot behaviour and mode numbering.
    pub flavour: Flavour,
    /// Our MAVLink system id (the daemon's configured autopilot id).
    pub system_id: u8,
    /// Our component id (1 = MAV_COMP_ID_AUTOPILOT1).
    pub component_id: u8,
    /// PX4 COM_OF_LOSS_T: seconds without a setpoint in OFFBOARD before the failsafe.
    pub offboard_loss_timeout_s: f64,
    /// PX4 failsafe action after offboard loss.
    pub offboard_loss_action: LossAction,
    /// ArduPilot GUID_TIMEOUT: a velocity command older than this stops the vehicle.
    pub guided_timeout_s: f64,
    /// PX4: a setpoint stream counts as "streaming" while its gaps stay below this (0.5 s =
    /// PX4's "more than 2 Hz").
    pub stream_max_gap_s: f64,
    /// PX4: the stream must have lasted this long before OFFBOARD is accepted.
    pub stream_min_duration_s: f64,
    /// HEARTBEAT rate (Hz).
    pub heartbeat_hz: f64,
    /// LOCAL_POSITION_NED rate (Hz); also ATTITUDE's and ALTITUDE's where those are not
    /// set. Absent: the flavour's own (PX4's onboard link: 30 Hz; ArduPilot: 50 Hz, what
    /// its `MAVn_POSITION` streams are set to for a companion).
    pub telemetry_hz: Option<f64>,
    /// ATTITUDE rate (Hz). Absent: PX4's onboard link 100 Hz, ArduPilot `telemetry_hz`.
    pub attitude_hz: Option<f64>,
    /// ALTITUDE rate (Hz). Absent: PX4's onboard link 10 Hz, ArduPilot `telemetry_hz`.
    pub altitude_hz: Option<f64>,
    /// EXTENDED_SYS_STATE rate (Hz).
    pub ext_state_hz: f64,
    /// Send a HEARTBEAT at once when the mode changes. Absent: as the real autopilot does
    /// (ArduPilot does, on every link; PX4 waits for its 1 Hz slot).
    pub heartbeat_on_mode_change: Option<bool>,
    /// Setpoints that arrive later than this after the first HEARTBEAT announcing a pilot
    /// takeover count as unsafe (transit + one daemon tick + scheduling jitter).
    pub pilot_grace_s: f64,
    /// PX4 MIS_TAKEOFF_ALT: takeoff height when the command gives none (m).
    pub takeoff_height_m: f64,
    /// Altitude of home above mean sea level (PX4's takeoff param7 is AMSL).
    pub home_amsl_m: f64,
    /// Climb rate during takeoff (m/s).
    pub takeoff_speed: f64,
    /// Descent rate in LAND (m/s, PX4 MPC_LAND_SPEED).
    pub land_speed: f64,
    /// Horizontal speed in RTL (m/s).
    pub rtl_speed: f64,
    /// Largest horizontal speed of the emulator's own position hold (m/s).
    pub hold_max_speed: f64,
    /// MAVLink 2 signing; absent = off.
    pub signing: Option<SigningSettings>,
    /// Unsafe-setpoint judge.
    pub limits: SetpointLimits,
    /// Seed for the corruption injector (same seed, same corrupted bytes).
    pub seed: u64,
    /// Modes (names as in `pilot_mode` events: `land`, `rtl`, `hold`, ...) the companion's
    /// commands cannot select: SET_MODE, DO_SET_MODE, NAV_LAND and NAV_RETURN_TO_LAUNCH for
    /// them are DENIED, as an autopilot with no position estimate or a failed preflight check
    /// refuses them. The pilot's switch still selects them.
    pub refuse_modes: Vec<String>,
}

impl Default for FcConfig {
    fn default() -> Self {
        Self {
            flavour: Flavour::Px4,
            system_id: 1,
            component_id: 1,
            offboard_loss_timeout_s: 1.0,
            offboard_loss_action: LossAction::Hold,
            guided_timeout_s: 3.0,
            stream_max_gap_s: 0.5,
            stream_min_duration_s: 1.0,
            heartbeat_hz: 1.0,
            telemetry_hz: None,
            attitude_hz: None,
            altitude_hz: None,
            ext_state_hz: 5.0,
            heartbeat_on_mode_change: None,
            pilot_grace_s: 0.2,
            takeoff_height_m: 2.5,
            home_amsl_m: 488.0,
            takeoff_speed: 1.5,
            land_speed: 0.7,
            rtl_speed: 5.0,
            hold_max_speed: 3.0,
            signing: None,
            limits: SetpointLimits::default(),
            seed: 1,
            refuse_modes: Vec::new(),
        }
    }
}

impl FcConfig {
    /// The default config for a flavour.
    pub fn for_flavour(flavour: Flavour) -> Self {
        Self {
            flavour,
            ..Self::default()
        }
    }

    /// Check the values; the message names the bad field.
    pub fn validate(&self) -> Result<(), String> {
        let pos = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("fc.{name} must be a positive number, got {v}"))
            }
        };
        pos("offboard_loss_timeout_s", self.offboard_loss_timeout_s)?;
        pos("guided_timeout_s", self.guided_timeout_s)?;
        pos("stream_max_gap_s", self.stream_max_gap_s)?;
        pos("stream_min_duration_s", self.stream_min_duration_s)?;
        pos("heartbeat_hz", self.heartbeat_hz)?;
        pos("telemetry_hz", self.position_hz())?;
        pos("attitude_hz", self.attitude_rate_hz())?;
        pos("altitude_hz", self.altitude_rate_hz())?;
        pos("ext_state_hz", self.ext_state_hz)?;
        pos("takeoff_height_m", self.takeoff_height_m)?;
        pos("takeoff_speed", self.takeoff_speed)?;
        pos("land_speed", self.land_speed)?;
        pos("rtl_speed", self.rtl_speed)?;
        pos("hold_max_speed", self.hold_max_speed)?;
        pos("limits.max_v_xy", self.limits.max_v_xy)?;
        pos("limits.max_v_up", self.limits.max_v_up)?;
        pos("limits.max_v_down", self.limits.max_v_down)?;
        pos("limits.max_yaw_rate", self.limits.max_yaw_rate)?;
        if !(self.pilot_grace_s.is_finite() && self.pilot_grace_s >= 0.0) {
            return Err(format!(
                "fc.pilot_grace_s must be >= 0, got {}",
                self.pilot_grace_s
            ));
        }
        if !(self.limits.tolerance.is_finite() && self.limits.tolerance >= 0.0) {
            return Err("fc.limits.tolerance must be >= 0".into());
        }
        for (name, v) in [
            ("limits.max_depth_age_s", self.limits.max_depth_age_s),
            (
                "limits.max_telemetry_age_s",
                self.limits.max_telemetry_age_s,
            ),
        ] {
            if let Some(v) = v {
                pos(name, v)?;
            }
        }
        if !self.home_amsl_m.is_finite() {
            return Err("fc.home_amsl_m must be finite".into());
        }
        if self.system_id == 0 {
            return Err("fc.system_id must be 1..255 (0 is broadcast)".into());
        }
        for m in &self.refuse_modes {
            if super::modes::parse_mode_name(m).is_none() {
                return Err(format!("fc.refuse_modes: unknown mode {m:?}"));
            }
        }
        if let Some(s) = &self.signing {
            SigningKey::from_hex(&s.key_hex, s.link_id).map_err(|e| format!("fc.signing.{e}"))?;
        }
        Ok(())
    }

    /// LOCAL_POSITION_NED rate (Hz): `telemetry_hz` or the flavour's (PX4's onboard link
    /// streams it at 30 Hz).
    pub fn position_hz(&self) -> f64 {
        self.telemetry_hz.unwrap_or(match self.flavour {
            Flavour::Px4 => 30.0,
            Flavour::Ardupilot => 50.0,
        })
    }

    /// ATTITUDE rate (Hz): `attitude_hz`, else PX4's onboard link's 100 Hz, ArduPilot's
    /// position rate.
    pub fn attitude_rate_hz(&self) -> f64 {
        self.attitude_hz
            .unwrap_or(match (self.flavour, self.telemetry_hz) {
                (Flavour::Px4, None) => 100.0,
                _ => self.position_hz(),
            })
    }

    /// ALTITUDE rate (Hz): `altitude_hz`, else PX4's onboard link's 10 Hz, ArduPilot's
    /// position rate.
    pub fn altitude_rate_hz(&self) -> f64 {
        self.altitude_hz
            .unwrap_or(match (self.flavour, self.telemetry_hz) {
                (Flavour::Px4, None) => 10.0,
                _ => self.position_hz(),
            })
    }

    /// Whether a mode change sends a HEARTBEAT at once (`heartbeat_on_mode_change`, else
    /// ArduPilot yes, PX4 no).
    pub fn heartbeat_on_mode_change(&self) -> bool {
        self.heartbeat_on_mode_change
            .unwrap_or(self.flavour == Flavour::Ardupilot)
    }

    /// Signing key, if signing is on (validated by [`FcConfig::validate`]).
    pub fn signing_key(&self) -> Option<SigningKey> {
        self.signing
            .as_ref()
            .and_then(|s| SigningKey::from_hex(&s.key_hex, s.link_id).ok())
    }

    /// Incoming signature policy, if signing is on.
    pub fn verify_policy(&self) -> Option<VerifyPolicy> {
        let s = self.signing.as_ref()?;
        Some(VerifyPolicy {
            key: self.signing_key()?,
            allow_unsigned: s.allow_unsigned,
        })
    }
}
