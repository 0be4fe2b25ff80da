//! Receive side without I/O: bytes in, a [`VehicleSnapshot`] out.
//!
//! Pure logic (the link task feeds it; tests feed it directly): frame scanning, the
//! autopilot id filter, signature and replay checks, and decoding of the messages the
//! daemon uses.

use mavlink::dialects::common::{
    MavSensorOrientation, ATTITUDE_DATA, LOCAL_POSITION_NED_DATA, STATUSTEXT_DATA,
};
use mavlink::{MavlinkVersion, MessageData};

use super::{
    CommandAck, ExtendedState, HeartbeatInfo, Rangefinder, RcChannels, StatusText, VehicleSnapshot,
};
use xnav_proto::mav::frame::{padded, FrameParser, RawFrame};
use xnav_proto::mav::{
    compute_signature, msg, signing_timestamp_now, NEW_STREAM_WINDOW, SIGNATURE_LEN,
};

/// `MAV_SENSOR_ROTATION_PITCH_270`: looking down.
const SENSOR_PITCH_270: u8 = MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270 as u8;

/// What a frame turned out to be (for tests and logs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameVerdict {
    /// Used.
    Accepted,
    /// From another system/component.
    Foreign,
    /// Unsigned while signing is on.
    Unsigned,
    /// Wrong signature.
    BadSignature,
    /// Signature fine, timestamp not newer than the stream's last.
    Replayed,
    /// Payload refused by the dialect.
    Parse,
}

/// Incoming-frame processing state for one link.
pub struct RxState {
    parser: FrameParser,
    inner: Inner,
}

/// Everything but the parser, so the parser's callback can borrow it.
struct Inner {
    autopilot: (u8, u8),
    key: Option<[u8; 32]>,
    /// Last accepted signature timestamp per link id (the only stream key left once
    /// frames are filtered to one system/component).
    stream_ts: [Option<u64>; 256],
    local_ts: u64,
    snap: VehicleSnapshot,
    last_verdict: Option<FrameVerdict>,
    new_statustext: bool,
}

impl RxState {
    /// Listen to `autopilot` (system id, component id); with `key`, require signatures.
    pub fn new(autopilot: (u8, u8), key: Option<[u8; 32]>) -> Self {
        Self {
            parser: FrameParser::new(),
            inner: Inner {
                autopilot,
                key,
                stream_ts: [None; 256],
                local_ts: 0,
                snap: VehicleSnapshot::default(),
                last_verdict: None,
                new_statustext: false,
            },
        }
    }

    /// The vehicle state so far (counters included, except the writer's).
    pub fn snapshot(&self) -> &VehicleSnapshot {
        &self.inner.snap
    }

    /// Mutable access for the link task's own fields (connected flag, tx counters).
    pub(crate) fn snapshot_mut(&mut self) -> &mut VehicleSnapshot {
        &mut self.inner.snap
    }

    /// FrameVerdict on the last complete frame.
    pub fn last_verdict(&self) -> Option<FrameVerdict> {
        self.inner.last_verdict
    }

    /// True (once) if a STATUSTEXT arrived since the last call.
    pub fn take_new_statustext(&mut self) -> bool {
        std::mem::take(&mut self.inner.new_statustext)
    }

    /// Bytes held waiting for the rest of a frame.
    pub fn pending_bytes(&self) -> usize {
        self.parser.pending()
    }

    /// Drop any partial frame (datagram ends, reconnects).
    pub fn reset_stream(&mut self) {
        self.parser.reset();
    }

    /// Feed received bytes stamped `now_us`; returns the number of accepted frames.
    pub fn feed(&mut self, bytes: &[u8], now_us: u64) -> usize {
        let mut accepted = 0;
        let inner = &mut self.inner;
        self.parser.push(bytes, |f| {
            let v = inner.on_frame(&f, now_us);
            inner.last_verdict = Some(v);
            if v == FrameVerdict::Accepted {
                accepted += 1;
            }
        });
        let p = self.parser.counters();
        let c = &mut self.inner.snap.counters;
        c.rx_bytes = p.bytes;
        c.rx_frames = p.frames;
        c.drop_bad_crc = p.bad_crc;
        c.drop_unknown_msg = p.unknown_msg;
        c.skipped_bytes = p.skipped_bytes;
        accepted
    }
}

impl Inner {
    fn on_frame(&mut self, f: &RawFrame<'_>, now_us: u64) -> FrameVerdict {
        let c = &mut self.snap.counters;
        if (f.system_id, f.component_id) != self.autopilot {
            c.drop_foreign += 1;
            return FrameVerdict::Foreign;
        }
        if let Some(key) = &self.key {
            if !f.signed {
                c.drop_unsigned += 1;
                return FrameVerdict::Unsigned;
            }
            let n = f.bytes.len();
            let sig = &f.bytes[n - 6..];
            match compute_signature(key, f.bytes) {
                Some(s) if s == sig => {}
                _ => {
                    c.drop_bad_signature += 1;
                    return FrameVerdict::BadSignature;
                }
            }
            let link_id = f.bytes[n - SIGNATURE_LEN] as usize;
            let ts_bytes = &f.bytes[n - 12..n - 6];
            let mut ts8 = [0u8; 8];
            ts8[..6].copy_from_slice(ts_bytes);
            let ts = u64::from_le_bytes(ts8);
            self.local_ts = self.local_ts.max(signing_timestamp_now());
            let fresh = match self.stream_ts[link_id] {
                Some(last) => ts > last,
                None => ts + NEW_STREAM_WINDOW >= self.local_ts,
            };
            if !fresh {
                c.drop_replayed += 1;
                return FrameVerdict::Replayed;
            }
            self.stream_ts[link_id] = Some(ts);
            self.local_ts = self.local_ts.max(ts);
        }
        if !self.decode(f, now_us) {
            self.snap.counters.drop_parse += 1;
            return FrameVerdict::Parse;
        }
        self.snap.counters.rx_accepted += 1;
        self.snap.last_rx_us = Some(now_us);
        FrameVerdict::Accepted
    }

    /// Decode the messages we use into the snapshot; false if the payload is refused.
    fn decode(&mut self, f: &RawFrame<'_>, now_us: u64) -> bool {
        let version = if f.version == 1 {
            MavlinkVersion::V1
        } else {
            MavlinkVersion::V2
        };
        match f.msg_id {
            // HEARTBEAT, COMMAND_ACK and EXTENDED_SYS_STATE are read from the raw payload
            // (fixed layouts): an enum value newer than our dialect (a new MAV_TYPE,
            // MAV_RESULT, ...) must not make the autopilot look silent.
            msg::HEARTBEAT => {
                let p: [u8; 9] = padded(f.payload);
                let count = self.snap.heartbeat.map_or(0, |h| h.count).wrapping_add(1);
                self.snap.heartbeat = Some(HeartbeatInfo {
                    custom_mode: u32::from_le_bytes([p[0], p[1], p[2], p[3]]),
                    mav_type: p[4],
                    autopilot: p[5],
                    base_mode: p[6],
                    system_status: p[7],
                    stamp_us: now_us,
                    count,
                });
            }
            msg::COMMAND_ACK => {
                let p: [u8; 10] = padded(f.payload);
                let count = self.snap.ack.map_or(0, |a| a.count).wrapping_add(1);
                self.snap.ack = Some(CommandAck {
                    command: u16::from_le_bytes([p[0], p[1]]),
                    result: p[2],
                    target: (p[8], p[9]),
                    stamp_us: now_us,
                    count,
                });
            }
            msg::EXTENDED_SYS_STATE => {
                let p: [u8; 2] = padded(f.payload);
                self.snap.extended = Some(ExtendedState {
                    vtol_state: p[0],
                    landed_state: p[1],
                    stamp_us: now_us,
                });
            }
            // Raw layout too: time_boot_ms u32, min/max/current distance u16 (cm), type,
            // id, orientation, covariance. Only a downward sensor is a height.
            msg::DISTANCE_SENSOR => {
                let p: [u8; 14] = padded(f.payload);
                if p[12] == SENSOR_PITCH_270 {
                    let cm = |i: usize| f32::from(u16::from_le_bytes([p[i], p[i + 1]])) / 100.0;
                    self.snap.rangefinder = Some(Rangefinder {
                        distance_m: cm(8),
                        min_m: cm(4),
                        max_m: cm(6),
                        stamp_us: now_us,
                    });
                }
            }
            // Raw layout: time_boot_ms u32, chan1..chan18_raw u16 (µs), chancount, rssi.
            msg::RC_CHANNELS => {
                let p: [u8; 42] = padded(f.payload);
                let mut raw_us = [0u16; 18];
                for (i, v) in raw_us.iter_mut().enumerate() {
                    *v = u16::from_le_bytes([p[4 + 2 * i], p[5 + 2 * i]]);
                }
                self.snap.rc = Some(RcChannels {
                    raw_us,
                    count: p[40],
                    stamp_us: now_us,
                });
            }
            // Raw layout: time_boot_ms u32, lat, lon, alt, relative_alt i32 (mm), ...
            msg::GLOBAL_POSITION_INT => {
                let p: [u8; 28] = padded(f.payload);
                let mm = i32::from_le_bytes([p[16], p[17], p[18], p[19]]);
                self.snap.relative_alt_m = mm as f32 / 1000.0;
                self.snap.global_position_us = Some(now_us);
            }
            msg::LOCAL_POSITION_NED => {
                let Ok(m) = LOCAL_POSITION_NED_DATA::deser(version, f.payload) else {
                    return false;
                };
                let v = [m.x, m.y, m.z, m.vx, m.vy, m.vz];
                if v.iter().any(|x| !x.is_finite()) {
                    return false;
                }
                self.snap.telemetry.pos_ned = [m.x, m.y, m.z];
                self.snap.telemetry.vel_ned = [m.vx, m.vy, m.vz];
                self.snap.autopilot_time_boot_ms = m.time_boot_ms;
                self.snap.position_us = Some(now_us);
                self.update_telemetry_stamp();
            }
            msg::ATTITUDE => {
                let Ok(m) = ATTITUDE_DATA::deser(version, f.payload) else {
                    return false;
                };
                let v = [
                    m.roll,
                    m.pitch,
                    m.yaw,
                    m.rollspeed,
                    m.pitchspeed,
                    m.yawspeed,
                ];
                // Finite body rates can still overflow the heading rate (f32::MAX-sized
                // rates): refused like a non-finite field, so the snapshot never holds one.
                let yaw_rate = heading_rate(m.roll, m.pitch, m.pitchspeed, m.yawspeed);
                if v.iter().any(|x| !x.is_finite()) || !yaw_rate.is_finite() {
                    return false;
                }
                self.snap.telemetry.yaw = m.yaw;
                self.snap.telemetry.yaw_rate = yaw_rate;
                self.snap.attitude_us = Some(now_us);
                self.update_telemetry_stamp();
            }
            msg::STATUSTEXT => {
                let Ok(m) = STATUSTEXT_DATA::deser(version, f.payload) else {
                    return false;
                };
                let raw: [u8; 50] = m.text.into();
                let len = raw.iter().position(|&b| b == 0).unwrap_or(50);
                self.snap.statustext = Some(StatusText {
                    severity: m.severity as u8,
                    text: raw,
                    len: len as u8,
                    stamp_us: now_us,
                });
                self.new_statustext = true;
            }
            _ => {}
        }
        true
    }

    fn update_telemetry_stamp(&mut self) {
        self.snap.telemetry_us = match (self.snap.position_us, self.snap.attitude_us) {
            (Some(p), Some(a)) => Some(p.min(a)),
            _ => None,
        };
    }
}

/// The rate of change of heading (NED yaw) from body rates: `(q sin(roll) + r cos(roll)) /
/// cos(pitch)`; near ±90° pitch, where that is singular, the body z rate itself.
pub fn heading_rate(roll: f32, pitch: f32, q: f32, r: f32) -> f32 {
    let cp = pitch.cos();
    if cp.abs() < 0.1 {
        return r;
    }
    (q * roll.sin() + r * roll.cos()) / cp
}
