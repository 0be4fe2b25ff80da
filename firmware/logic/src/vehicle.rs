//! What the daemon knows of the autopilot, as plain data: the link's receive side fills a
//! [`VehicleSnapshot`], the loop copies it out once per tick and every decision reads it.

use xnav_policy::Telemetry;

/// The autopilot's last HEARTBEAT.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct HeartbeatInfo {
    /// Autopilot-specific mode (PX4: main mode in byte 2, sub mode in byte 3;
    /// ArduPilot: the flight mode number).
    pub custom_mode: u32,
    /// `MAV_MODE_FLAG` bits (128 = armed, 1 = custom mode enabled).
    pub base_mode: u8,
    /// `MAV_AUTOPILOT` (12 = PX4, 3 = ArduPilot).
    pub autopilot: u8,
    /// `MAV_TYPE` of the vehicle.
    pub mav_type: u8,
    /// `MAV_STATE`.
    pub system_status: u8,
    /// When it arrived (the link's monotonic clock, µs).
    pub stamp_us: u64,
    /// Heartbeats received so far (tells a fresh one from the same one seen again).
    pub count: u32,
}

impl HeartbeatInfo {
    /// `MAV_MODE_FLAG_SAFETY_ARMED` is set.
    pub fn armed(&self) -> bool {
        self.base_mode & 0x80 != 0
    }
}

/// The autopilot's last EXTENDED_SYS_STATE.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ExtendedState {
    /// `MAV_LANDED_STATE` (0 undefined, 1 on ground, 2 in air, 3 taking off, 4 landing).
    pub landed_state: u8,
    /// `MAV_VTOL_STATE`.
    pub vtol_state: u8,
    /// When it arrived (the link's monotonic clock, µs).
    pub stamp_us: u64,
}

/// The autopilot's last DISTANCE_SENSOR reading of a downward rangefinder.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Rangefinder {
    /// Measured distance (m).
    pub distance_m: f32,
    /// The sensor's minimum distance (m).
    pub min_m: f32,
    /// The sensor's maximum distance (m): a reading at or beyond it is "out of range".
    pub max_m: f32,
    /// When it arrived (the link's monotonic clock, µs).
    pub stamp_us: u64,
}

impl Rangefinder {
    /// The height above the ground (m) if the reading is usable: within the sensor's
    /// range and no older than `max_age_us` at `now_us`. Out of range (too high, or no
    /// echo) says nothing about the height.
    pub fn height_m(&self, now_us: u64, max_age_us: u64) -> Option<f32> {
        let fresh = fresh(age_us(now_us, Some(self.stamp_us)), max_age_us);
        (fresh && self.distance_m.is_finite() && self.distance_m < self.max_m)
            .then_some(self.distance_m)
    }
}

/// The autopilot's last RC_CHANNELS: the pilot's radio as the autopilot sees it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RcChannels {
    /// `chan1_raw` .. `chan18_raw` (µs; 0 or `u16::MAX` = not sent).
    pub raw_us: [u16; 18],
    /// Channels the radio has (`chancount`): a channel above it carries nothing.
    pub count: u8,
    /// When it arrived (the link's monotonic clock, µs).
    pub stamp_us: u64,
}

impl RcChannels {
    /// Channel `n` (1-based) in µs, if the radio has it and it carries a value.
    pub fn channel_us(&self, n: u8) -> Option<u16> {
        let i = usize::from(n).checked_sub(1)?;
        let v = *self.raw_us.get(i)?;
        (n <= self.count && v != 0 && v != u16::MAX).then_some(v)
    }
}

/// The last COMMAND_ACK addressed to anyone, from the autopilot.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CommandAck {
    /// `MAV_CMD` acknowledged.
    pub command: u16,
    /// `MAV_RESULT` (0 accepted).
    pub result: u8,
    /// Who it is for.
    pub target: (u8, u8),
    /// When it arrived (the link's monotonic clock, µs).
    pub stamp_us: u64,
    /// ACKs received so far.
    pub count: u32,
}

/// The autopilot's last STATUSTEXT chunk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StatusText {
    /// `MAV_SEVERITY` (0 emergency .. 7 debug).
    pub severity: u8,
    /// Text bytes (`len` of them are used).
    pub text: [u8; 50],
    /// Used length.
    pub len: u8,
    /// When it arrived (the link's monotonic clock, µs).
    pub stamp_us: u64,
}

impl StatusText {
    /// The text, lossily (invalid UTF-8 gives an empty string).
    pub fn as_str(&self) -> &str {
        std::str::from_utf8(&self.text[..self.len as usize]).unwrap_or("")
    }
}

/// What the link has seen and thrown away.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LinkCounters {
    /// Bytes received.
    pub rx_bytes: u64,
    /// Frames with a good CRC (from anyone).
    pub rx_frames: u64,
    /// Frames from the autopilot that passed every check and were used.
    pub rx_accepted: u64,
    /// Candidates dropped for a bad CRC or impossible header.
    pub drop_bad_crc: u64,
    /// Candidates with a message id the dialect does not know.
    pub drop_unknown_msg: u64,
    /// Frames from another system/component than the configured autopilot.
    pub drop_foreign: u64,
    /// Unsigned frames while signing is on.
    pub drop_unsigned: u64,
    /// Frames with a wrong signature while signing is on.
    pub drop_bad_signature: u64,
    /// Correctly signed frames with an old timestamp (replay).
    pub drop_replayed: u64,
    /// Frames whose payload the dialect refused (e.g. an unknown enum value).
    pub drop_parse: u64,
    /// UDP datagrams from another endpoint than the autopilot's (pinned at first contact
    /// on `udpin`, the configured one on `udpout`), dropped unread.
    pub drop_other_endpoint: u64,
    /// Bytes skipped looking for a frame start.
    pub skipped_bytes: u64,
    /// Frames written.
    pub tx_frames: u64,
    /// Frames dropped because the writer queue was full.
    pub tx_dropped_full: u64,
    /// Frames dropped because they could not be written (no UDP peer yet, write error).
    pub tx_failed: u64,
    /// Times the link was re-established after it went away.
    pub reconnects: u64,
    /// Setpoints replaced in the slot by a newer one before the writer got to them.
    pub setpoints_superseded: u64,
    /// Setpoints dropped by the writer because they were older than one tick period.
    pub setpoints_expired: u64,
    /// Queued frames (commands, GCS text) dropped older than `link.command_max_age_ms`.
    pub commands_expired: u64,
    /// `tcpin`: peers that connected while another was served, named in the log and closed
    /// at once (only one peer owns the link).
    pub tcp_peers_refused: u64,
    /// Times the serial writer held frames back because the bytes already on their way to
    /// the wire reached `link.serial_backlog_ms`.
    pub tx_deferred: u64,
}

/// Everything the loop needs from the autopilot, copied out in one piece.
///
/// Stamps are the link's monotonic clock in microseconds (the same clock the loop's `now`
/// comes from); `None` means "never received".
#[derive(Clone, Copy, Debug, Default)]
pub struct VehicleSnapshot {
    /// Position/velocity from LOCAL_POSITION_NED and yaw/yaw rate from ATTITUDE.
    pub telemetry: Telemetry,
    /// Stamp of the older of the two telemetry parts, so staleness checks are
    /// conservative; `None` until both have arrived.
    pub telemetry_us: Option<u64>,
    /// When LOCAL_POSITION_NED last arrived.
    pub position_us: Option<u64>,
    /// When ATTITUDE last arrived.
    pub attitude_us: Option<u64>,
    /// The autopilot's `time_boot_ms` from its last LOCAL_POSITION_NED.
    pub autopilot_time_boot_ms: u32,
    /// Last HEARTBEAT.
    pub heartbeat: Option<HeartbeatInfo>,
    /// Last EXTENDED_SYS_STATE.
    pub extended: Option<ExtendedState>,
    /// Height above home (m, up) from the last GLOBAL_POSITION_INT `relative_alt`.
    pub relative_alt_m: f32,
    /// When GLOBAL_POSITION_INT last arrived.
    pub global_position_us: Option<u64>,
    /// Last DISTANCE_SENSOR from a downward rangefinder (orientation PITCH_270): the
    /// height above the ground itself, where the local position only knows the height
    /// above the take-off point.
    pub rangefinder: Option<Rangefinder>,
    /// Last RC_CHANNELS (the pilot's hand-over switch).
    pub rc: Option<RcChannels>,
    /// Last COMMAND_ACK.
    pub ack: Option<CommandAck>,
    /// Last STATUSTEXT.
    pub statustext: Option<StatusText>,
    /// Last frame of any kind accepted from the autopilot.
    pub last_rx_us: Option<u64>,
    /// The transport is open (serial/TCP connected, UDP socket bound).
    pub connected: bool,
    /// Counters.
    pub counters: LinkCounters,
}

/// Age (µs) at `now_us` of something stamped `stamp_us`; `None` if it never came. Every
/// "how old is it" in the daemon goes through here, so a future stamp counts as age 0.
pub fn age_us(now_us: u64, stamp_us: Option<u64>) -> Option<u64> {
    stamp_us.map(|t| now_us.saturating_sub(t))
}

/// The one freshness rule: an age exists and is at most `max_age_us`.
pub fn fresh(age_us: Option<u64>, max_age_us: u64) -> bool {
    age_us.is_some_and(|a| a <= max_age_us)
}

impl VehicleSnapshot {
    /// The autopilot's last HEARTBEAT if it is at most `timeout_us` old at `now_us`: the
    /// one liveness rule (the handshake's `heartbeat_timeout_s`, the stream requests and
    /// the loop's `autopilot_seen`/`autopilot_lost` events all ask this).
    pub fn live_heartbeat(&self, now_us: u64, timeout_us: u64) -> Option<HeartbeatInfo> {
        self.heartbeat
            .filter(|h| fresh(age_us(now_us, Some(h.stamp_us)), timeout_us))
    }

    /// Height above home (m, up) no older than `max_age_us` at `now_us`: GLOBAL_POSITION_INT
    /// `relative_alt` (home is where the vehicle armed), else LOCAL_POSITION_NED `-z` (the
    /// local origin, usually the same place); `None` if neither is fresh.
    pub fn height_above_home(&self, now_us: u64, max_age_us: u64) -> Option<f32> {
        let fresh = |t: Option<u64>| fresh(age_us(now_us, t), max_age_us);
        if fresh(self.global_position_us) && self.relative_alt_m.is_finite() {
            return Some(self.relative_alt_m);
        }
        let z = self.telemetry.pos_ned[2];
        (fresh(self.position_us) && z.is_finite()).then_some(-z)
    }
}
