//! MAVLink 2 as both ends of the link speak it: the wire constants, the signing key (its
//! file format, timestamps and signature) and the encoder, used by the daemon and by the
//! harness's flight-controller emulator alike, so the two cannot drift apart.
//!
//! Encoding goes into caller-owned buffers with no heap allocation, ever: a setpoint is
//! encoded every tick, on the control loop's thread when the link lets it, so encoding must
//! not allocate, lock or block. [`Encoder`] writes the MAVLink 2 framing itself (STX,
//! header, the crate's `MessageData::ser` for the payload with its trailing-zero
//! truncation, CRC-16/MCRF4XX with the message's CRC_EXTRA, and optionally the 13-byte
//! signature) straight into an [`OutFrame`], a fixed 280-byte array: the largest MAVLink 2
//! frame.
//!
//! Sequence numbers and signing timestamps must be one monotonic stream per link. When
//! frames go out through the daemon's link, its writer stamps every frame with its own
//! encoder right before writing: a [`Setpoint`] is encoded there, once, and other frames
//! are re-stamped with [`Encoder::finalize`] (its own sequence number, CRC, signature), so
//! any number of producers (the loop, the GCS explainer, the heartbeat) share one sequence
//! and one signing clock without sharing state.

use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavComponent, MavFrame, MavMessage, MavModeFlag, MavSeverity, MavState,
    MavType, PositionTargetTypemask, COMMAND_LONG_DATA, DEBUG_FLOAT_ARRAY_DATA, HEARTBEAT_DATA,
    NAMED_VALUE_FLOAT_DATA, SET_POSITION_TARGET_LOCAL_NED_DATA, STATUSTEXT_DATA,
};
use mavlink::{MAVLinkV2MessageRaw, MavlinkVersion, Message, MessageData};

pub mod cmd;
pub mod frame;
pub mod msg;

/// Largest MAVLink 2 frame: 10 header + 255 payload + 2 CRC + 13 signature bytes.
pub const MAX_FRAME_LEN: usize = 280;
/// MAVLink 2 start-of-frame marker.
pub const STX_V2: u8 = 0xFD;
/// MAVLink 1 start-of-frame marker.
pub const STX_V1: u8 = 0xFE;
/// MAVLink 2 header length including the STX byte.
pub const V2_HEADER_LEN: usize = 10;
/// MAVLink 2 signature length (link id, 48-bit timestamp, 48-bit signature).
pub const SIGNATURE_LEN: usize = 13;
/// Incompatibility flag: the frame carries a signature.
pub const IFLAG_SIGNED: u8 = 0x01;
/// A new signing stream may start at most this far (10 µs units: one minute) behind the
/// receiver's clock or newest timestamp: the MAVLink signing spec's replay window.
pub const NEW_STREAM_WINDOW: u64 = 60 * 100_000;

/// `type_mask` for a velocity + yaw-rate setpoint: ignore position (bits 0-2),
/// acceleration (bits 6-8) and yaw (bit 10); use vx, vy, vz and yaw rate.
pub const TYPE_MASK_VELOCITY_YAW_RATE: u16 = 0x05C7;
/// `MAV_COMP_ID_ONBOARD_COMPUTER`: the component id a companion computer uses.
pub const COMP_ID_ONBOARD_COMPUTER: u8 = MavComponent::MAV_COMP_ID_ONBOARD_COMPUTER as u8;
/// `MAV_FRAME_BODY_NED` (8): x forward, y right, z down, relative to the vehicle heading.
// MAVLink marks it superseded by BODY_FRD (12), but frame 8 is the one both PX4 offboard
// and ArduPilot GUIDED take for body-frame velocity.
#[allow(deprecated)]
pub const FRAME_BODY_NED: u8 = MavFrame::MAV_FRAME_BODY_NED as u8;
/// `MAV_FRAME_LOCAL_NED` (1): north, east, down from the autopilot's origin.
pub const FRAME_LOCAL_NED: u8 = MavFrame::MAV_FRAME_LOCAL_NED as u8;
/// STATUSTEXT text field length.
pub const STATUSTEXT_LEN: usize = 50;
/// NAMED_VALUE_FLOAT / DEBUG_FLOAT_ARRAY name field length.
pub const NAME_LEN: usize = 10;
/// DEBUG_FLOAT_ARRAY data field length.
pub const DEBUG_ARRAY_LEN: usize = 58;

/// One encoded frame, ready to be written to the wire: a fixed buffer plus its length.
///
/// `Copy` and allocation-free so it can be built on the loop's stack and copied into the
/// link's preallocated queue.
#[derive(Clone, Copy)]
pub struct OutFrame {
    buf: [u8; MAX_FRAME_LEN],
    len: u16,
}

impl Default for OutFrame {
    fn default() -> Self {
        Self::new()
    }
}

impl core::fmt::Debug for OutFrame {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_struct("OutFrame")
            .field("msg_id", &self.msg_id())
            .field("len", &self.len)
            .finish()
    }
}

impl OutFrame {
    /// An empty frame (length 0); the encoder fills it.
    pub const fn new() -> Self {
        Self {
            buf: [0; MAX_FRAME_LEN],
            len: 0,
        }
    }

    /// The encoded bytes, exactly what goes on the wire.
    pub fn as_bytes(&self) -> &[u8] {
        &self.buf[..self.len as usize]
    }

    /// Encoded length in bytes (0 when nothing was encoded).
    pub fn len(&self) -> usize {
        self.len as usize
    }

    /// True when nothing has been encoded into this frame.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Copy raw bytes in (e.g. a captured frame in a test). Returns `false`, leaving the
    /// frame empty, if `bytes` is longer than a MAVLink frame can be.
    pub fn set_bytes(&mut self, bytes: &[u8]) -> bool {
        if bytes.len() > MAX_FRAME_LEN {
            self.len = 0;
            return false;
        }
        self.buf[..bytes.len()].copy_from_slice(bytes);
        self.len = bytes.len() as u16;
        true
    }

    /// Message id of a MAVLink 2 frame, `None` if this is not a (complete) MAVLink 2 header.
    pub fn msg_id(&self) -> Option<u32> {
        if self.len() < V2_HEADER_LEN || self.buf[0] != STX_V2 {
            return None;
        }
        Some(u32::from_le_bytes([
            self.buf[7],
            self.buf[8],
            self.buf[9],
            0,
        ]))
    }

    /// Sequence number of a MAVLink 2 frame.
    pub fn sequence(&self) -> Option<u8> {
        (self.len() >= V2_HEADER_LEN && self.buf[0] == STX_V2).then_some(self.buf[4])
    }

    /// True if the frame carries a MAVLink 2 signature.
    pub fn is_signed(&self) -> bool {
        self.len() >= V2_HEADER_LEN && self.buf[0] == STX_V2 && self.buf[2] & IFLAG_SIGNED != 0
    }
}

/// A velocity + yaw-rate setpoint as the control loop means it, not yet a frame.
///
/// The loop hands this to the link, which encodes, stamps and signs it once, as it leaves
/// ([`Encoder::setpoint`]): the link knows what it holds without reading bytes, and the
/// frame's sequence number and signature timestamp are those of the moment it goes on the
/// wire. Plain `Copy` data, so the latest-wins slot between loop and link is a small copy.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Setpoint {
    /// Velocity along `frame`'s x axis (m/s; forward in `MAV_FRAME_BODY_NED`).
    pub vx: f32,
    /// Velocity along `frame`'s y axis (m/s; right in `MAV_FRAME_BODY_NED`).
    pub vy: f32,
    /// Velocity along `frame`'s z axis (m/s; down).
    pub vz: f32,
    /// Yaw rate (rad/s, positive clockwise seen from above).
    pub yaw_rate: f32,
    /// Our `time_boot_ms`, the loop's clock when it decided this setpoint: what lines the
    /// autopilot's log up with ours.
    pub time_boot_ms: u32,
    /// The frame the velocity is in (`MAV_FRAME_BODY_NED` or `MAV_FRAME_LOCAL_NED`); the
    /// `type_mask` is always [`TYPE_MASK_VELOCITY_YAW_RATE`]: velocity and yaw rate are all
    /// this setpoint carries.
    pub frame: MavFrame,
}

impl Setpoint {
    /// A body-frame velocity + yaw-rate setpoint: `vx_fwd` forward, `vy_right` right,
    /// `vz_down` down (m/s), `yaw_rate` rad/s positive clockwise seen from above.
    pub const fn body(
        vx_fwd: f32,
        vy_right: f32,
        vz_down: f32,
        yaw_rate: f32,
        time_boot_ms: u32,
    ) -> Self {
        // MAVLink marks MAV_FRAME_BODY_NED as superseded by BODY_FRD (12), but frame 8 is the
        // one both PX4 offboard and ArduPilot GUIDED take for body-frame velocity.
        #[allow(deprecated)]
        let frame = MavFrame::MAV_FRAME_BODY_NED;
        Self {
            vx: vx_fwd,
            vy: vy_right,
            vz: vz_down,
            yaw_rate,
            time_boot_ms,
            frame,
        }
    }
}

/// A MAVLink 2 signing key and this end's signing stream state.
///
/// Timestamps are in the MAVLink signing unit (10 µs since 2015-01-01 UTC), taken from the
/// wall clock and forced strictly increasing, as the signing spec requires.
#[derive(Clone)]
pub struct SigningKey {
    key: [u8; 32],
    link_id: u8,
    last_timestamp: u64,
    wall_clock: bool,
}

impl core::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        // Never print the secret.
        f.debug_struct("SigningKey")
            .field("link_id", &self.link_id)
            .finish_non_exhaustive()
    }
}

/// Seconds from the unix epoch to 2015-01-01 00:00:00 UTC (the signing epoch).
const SIGNING_EPOCH_UNIX_S: u64 = 1_420_070_400;

/// The current wall-clock time in MAVLink signing units (10 µs since 2015-01-01); 0 if the
/// clock is before 2015 (an unset RTC), so timestamps then just count up from 0.
pub fn signing_timestamp_now() -> u64 {
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0);
    now.saturating_sub(SIGNING_EPOCH_UNIX_S * 1_000_000) / 10
}

impl SigningKey {
    /// A signing state for `key`, stamping outgoing frames with `link_id`.
    pub fn new(key: [u8; 32], link_id: u8) -> Self {
        Self {
            key,
            link_id,
            last_timestamp: 0,
            wall_clock: true,
        }
    }

    /// A signing state whose timestamps ignore the wall clock: the first frame carries
    /// `first_timestamp`, each next one one more. For reproducible byte streams (parity
    /// tests, the harness); in flight use [`SigningKey::new`].
    pub fn with_counter(key: [u8; 32], link_id: u8, first_timestamp: u64) -> Self {
        Self {
            key,
            link_id,
            last_timestamp: first_timestamp.saturating_sub(1),
            wall_clock: false,
        }
    }

    /// The 32-byte secret (to verify incoming frames with the same key).
    pub fn secret(&self) -> &[u8; 32] {
        &self.key
    }

    /// The link id written into outgoing signatures.
    pub fn link_id(&self) -> u8 {
        self.link_id
    }

    /// Sign with another secret and link id from now on, keeping this stream's timestamps
    /// (they stay strictly increasing across the change): a test peer that sends one frame
    /// with a wrong key in the middle of its own stream.
    pub fn rekey(&mut self, key: [u8; 32], link_id: u8) {
        self.key = key;
        self.link_id = link_id;
    }

    /// Next timestamp: the wall clock, but always at least one more than the last one.
    fn next_timestamp(&mut self) -> u64 {
        let clock = if self.wall_clock {
            signing_timestamp_now()
        } else {
            0
        };
        let ts = clock.max(self.last_timestamp + 1) & 0xFFFF_FFFF_FFFF;
        self.last_timestamp = ts;
        ts
    }

    /// The timestamp of the last signed frame (0 before the first): what a restart must
    /// start above.
    pub fn last_timestamp(&self) -> u64 {
        self.last_timestamp
    }

    /// Force the next timestamp to be at least `ts + 1` (tests, and a peer clock ahead of ours).
    pub fn advance_to(&mut self, ts: u64) {
        self.last_timestamp = self.last_timestamp.max(ts);
    }
}

/// The 6-byte `sha256_48` signature of a MAVLink 2 frame: SHA-256 over the key and every
/// frame byte up to and including the 7-byte link id + timestamp, truncated to 6 bytes.
///
/// `frame` must be a complete signed frame (header, payload, CRC and 13 signature bytes);
/// the last 6 bytes (the signature itself) are not hashed.
pub fn compute_signature(key: &[u8; 32], frame: &[u8]) -> Option<[u8; 6]> {
    if frame.len() < V2_HEADER_LEN + 2 + SIGNATURE_LEN || frame.len() > MAX_FRAME_LEN {
        return None;
    }
    // The crate's own sha256_48, on its raw-frame type: no allocation, stack only.
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.as_mut_slice()[..frame.len()].copy_from_slice(frame);
    let payload_len = frame[1] as usize;
    if frame.len() != V2_HEADER_LEN + payload_len + 2 + SIGNATURE_LEN {
        return None;
    }
    let mut sig = [0u8; 6];
    raw.calculate_signature(key, &mut sig);
    Some(sig)
}

/// CRC-16/MCRF4XX (the MAVLink "X.25" checksum) over `data`, then the CRC_EXTRA byte.
pub fn mavlink_crc(data: &[u8], extra: u8) -> u16 {
    mavlink::calculate_crc(data, extra)
}

/// Encodes the messages xnavd sends, as one MAVLink system/component.
///
/// Owns the sequence number, the system and component ids, and (optionally) the MAVLink 2
/// signing state. Every method writes a complete MAVLink 2 frame into the caller's
/// [`OutFrame`] and never allocates.
#[derive(Clone, Debug)]
pub struct Encoder {
    system_id: u8,
    component_id: u8,
    target: (u8, u8),
    sequence: u8,
    signing: Option<SigningKey>,
}

impl Encoder {
    /// An encoder sending as `system_id`/`component_id` to the autopilot at
    /// `target` (system id, component id), signing when `signing` is set.
    pub fn new(
        system_id: u8,
        component_id: u8,
        target: (u8, u8),
        signing: Option<SigningKey>,
    ) -> Self {
        Self {
            system_id,
            component_id,
            target,
            sequence: 0,
            signing,
        }
    }

    /// Our system id.
    pub fn system_id(&self) -> u8 {
        self.system_id
    }

    /// Our component id.
    pub fn component_id(&self) -> u8 {
        self.component_id
    }

    /// The autopilot (system id, component id) commands and setpoints are addressed to.
    pub fn target(&self) -> (u8, u8) {
        self.target
    }

    /// The sequence number the next frame will carry.
    pub fn next_sequence(&self) -> u8 {
        self.sequence
    }

    /// Set the sequence number of the next frame (to resume a stream, or in tests).
    pub fn set_sequence(&mut self, seq: u8) {
        self.sequence = seq;
    }

    /// True if this encoder signs its frames.
    pub fn is_signing(&self) -> bool {
        self.signing.is_some()
    }

    /// The signing timestamp of the last frame signed, if this encoder signs.
    pub fn signing_last_timestamp(&self) -> Option<u64> {
        self.signing.as_ref().map(SigningKey::last_timestamp)
    }

    /// Frame `data` (any message of the common dialect) into `out`.
    pub fn encode<D: MessageData>(&mut self, data: &D, out: &mut OutFrame) {
        let payload_len = data.ser(
            MavlinkVersion::V2,
            &mut out.buf[V2_HEADER_LEN..V2_HEADER_LEN + 255],
        );
        self.header(D::ID, payload_len, out);
        seal(out, D::EXTRA_CRC, self.signing.as_mut());
    }

    /// Frame any message of the common dialect given as the enum into `out`, signed with
    /// this encoder's key (if any).
    pub fn encode_message(&mut self, msg: &MavMessage, out: &mut OutFrame) {
        let mut signing = self.signing.take();
        self.encode_message_with(msg, signing.as_mut(), out);
        self.signing = signing;
    }

    /// Frame `msg` into `out`, signed with `signing` instead of this encoder's own key
    /// (`None`: unsigned). The sequence number is this encoder's.
    pub fn encode_message_with(
        &mut self,
        msg: &MavMessage,
        signing: Option<&mut SigningKey>,
        out: &mut OutFrame,
    ) {
        let payload_len = msg.ser(
            MavlinkVersion::V2,
            &mut out.buf[V2_HEADER_LEN..V2_HEADER_LEN + 255],
        );
        self.header(msg.message_id(), payload_len, out);
        seal(out, MavMessage::extra_crc(msg.message_id()), signing);
    }

    /// Frame a payload given as bytes (a message the typed dialect cannot express, e.g. a
    /// COMMAND_ACK for a command id it does not know), signed with `signing` (`None`:
    /// unsigned). MAVLink 2 trailing zeros are truncated, as the spec requires; the CRC_EXTRA
    /// is the dialect's for `msg_id` (0 for an id it does not know).
    pub fn encode_payload_with(
        &mut self,
        msg_id: u32,
        payload: &[u8],
        signing: Option<&mut SigningKey>,
        out: &mut OutFrame,
    ) {
        let mut plen = payload.len().min(255);
        while plen > 1 && payload[plen - 1] == 0 {
            plen -= 1;
        }
        out.buf[V2_HEADER_LEN..V2_HEADER_LEN + plen].copy_from_slice(&payload[..plen]);
        self.header(msg_id, plen, out);
        seal(out, MavMessage::extra_crc(msg_id), signing);
    }

    /// Write the unsigned header of a frame with `payload_len` payload bytes already in
    /// place, and take the next sequence number.
    fn header(&mut self, msg_id: u32, payload_len: usize, out: &mut OutFrame) {
        let id = msg_id.to_le_bytes();
        out.buf[..V2_HEADER_LEN].copy_from_slice(&[
            STX_V2,
            payload_len as u8,
            0,
            0,
            self.sequence,
            self.system_id,
            self.component_id,
            id[0],
            id[1],
            id[2],
        ]);
        out.len = (V2_HEADER_LEN + payload_len + 2) as u16;
        self.sequence = self.sequence.wrapping_add(1);
    }

    /// Re-stamp a frame made by another encoder as ours: our sequence number, a fresh CRC,
    /// and our signature if we sign (an existing signature is replaced, or removed if we
    /// do not sign). Returns `false` and leaves the frame untouched if it is not a
    /// well-formed MAVLink 2 frame of a message in the common dialect.
    pub fn finalize(&mut self, frame: &mut OutFrame) -> bool {
        let len = frame.len();
        if len < V2_HEADER_LEN + 2 || frame.buf[0] != STX_V2 {
            return false;
        }
        let payload_len = frame.buf[1] as usize;
        let signed = frame.buf[2] & IFLAG_SIGNED != 0;
        let expected = V2_HEADER_LEN + payload_len + 2 + if signed { SIGNATURE_LEN } else { 0 };
        if len != expected || frame.buf[2] & !IFLAG_SIGNED != 0 {
            return false;
        }
        let Some(msg_id) = frame.msg_id() else {
            return false;
        };
        let extra = MavMessage::extra_crc(msg_id);
        if extra == 0 && MavMessage::default_message_from_id(msg_id).is_none() {
            return false;
        }
        frame.buf[4] = self.sequence;
        frame.buf[5] = self.system_id;
        frame.buf[6] = self.component_id;
        frame.buf[2] = 0;
        frame.len = (V2_HEADER_LEN + payload_len + 2) as u16;
        self.sequence = self.sequence.wrapping_add(1);
        seal(frame, extra, self.signing.as_mut());
        true
    }

    /// SET_POSITION_TARGET_LOCAL_NED from `sp` (`type_mask` 0x05C7: velocity and yaw
    /// rate), addressed to the autopilot: the one place a setpoint becomes bytes.
    ///
    /// Non-finite inputs are the caller's bug: the safety supervisor guarantees finite
    /// values; here they are encoded as 0 so a NaN can never reach the vehicle.
    pub fn setpoint(&mut self, sp: &Setpoint, out: &mut OutFrame) {
        let finite = |v: f32| if v.is_finite() { v } else { 0.0 };
        let data = SET_POSITION_TARGET_LOCAL_NED_DATA {
            time_boot_ms: sp.time_boot_ms,
            target_system: self.target.0,
            target_component: self.target.1,
            coordinate_frame: sp.frame,
            type_mask: PositionTargetTypemask::from_bits_retain(TYPE_MASK_VELOCITY_YAW_RATE),
            x: 0.0,
            y: 0.0,
            z: 0.0,
            vx: finite(sp.vx),
            vy: finite(sp.vy),
            vz: finite(sp.vz),
            afx: 0.0,
            afy: 0.0,
            afz: 0.0,
            yaw: 0.0,
            yaw_rate: finite(sp.yaw_rate),
        };
        self.encode(&data, out);
    }

    /// A body-frame velocity + yaw-rate setpoint ([`Setpoint::body`]) encoded into `out`:
    /// for peers and tests that build frames themselves.
    pub fn setpoint_body(
        &mut self,
        vx_fwd: f32,
        vy_right: f32,
        vz_down: f32,
        yaw_rate: f32,
        time_boot_ms: u32,
        out: &mut OutFrame,
    ) {
        let sp = Setpoint::body(vx_fwd, vy_right, vz_down, yaw_rate, time_boot_ms);
        self.setpoint(&sp, out);
    }

    /// COMMAND_LONG `command` with `params` (param1..param7) to the autopilot.
    pub fn command_long(
        &mut self,
        command: MavCmd,
        params: [f32; 7],
        confirmation: u8,
        out: &mut OutFrame,
    ) {
        let data = COMMAND_LONG_DATA {
            param1: params[0],
            param2: params[1],
            param3: params[2],
            param4: params[3],
            param5: params[4],
            param6: params[5],
            param7: params[6],
            command,
            target_system: self.target.0,
            target_component: self.target.1,
            confirmation,
        };
        self.encode(&data, out);
    }

    /// Our own HEARTBEAT: `MAV_TYPE_ONBOARD_CONTROLLER`, `MAV_AUTOPILOT_INVALID`, no mode,
    /// with `system_status` saying whether we are active (commanding) or standing by.
    pub fn heartbeat(&mut self, system_status: MavState, out: &mut OutFrame) {
        let data = HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status,
            mavlink_version: 3,
        };
        self.encode(&data, out);
    }

    /// One STATUSTEXT chunk: up to 50 bytes of `text` (longer input is cut at 50 bytes; use
    /// the daemon's GCS module for chunking), with the MAVLink 2 `id`/`chunk_seq` extension fields
    /// (`id` 0 = a single, complete message).
    pub fn statustext(
        &mut self,
        severity: MavSeverity,
        text: &[u8],
        id: u16,
        chunk_seq: u8,
        out: &mut OutFrame,
    ) {
        let mut buf = [0u8; STATUSTEXT_LEN];
        let n = text.len().min(STATUSTEXT_LEN);
        buf[..n].copy_from_slice(&text[..n]);
        let data = STATUSTEXT_DATA {
            severity,
            text: buf.into(),
            id,
            chunk_seq,
        };
        self.encode(&data, out);
    }

    /// NAMED_VALUE_FLOAT `name` = `value` (name cut at 10 bytes).
    pub fn named_value_float(
        &mut self,
        name: &str,
        value: f32,
        time_boot_ms: u32,
        out: &mut OutFrame,
    ) {
        let data = NAMED_VALUE_FLOAT_DATA {
            time_boot_ms,
            value,
            name: name_field(name).into(),
        };
        self.encode(&data, out);
    }

    /// DEBUG_FLOAT_ARRAY `name`/`array_id` with up to 58 values (the rest zero).
    pub fn debug_float_array(
        &mut self,
        name: &str,
        array_id: u16,
        values: &[f32],
        time_usec: u64,
        out: &mut OutFrame,
    ) {
        let mut data = [0f32; DEBUG_ARRAY_LEN];
        let n = values.len().min(DEBUG_ARRAY_LEN);
        data[..n].copy_from_slice(&values[..n]);
        let msg = DEBUG_FLOAT_ARRAY_DATA {
            time_usec,
            array_id,
            name: name_field(name).into(),
            data,
        };
        self.encode(&msg, out);
    }
}

/// Set the signed flag if signing, write the CRC and the signature.
fn seal(out: &mut OutFrame, extra_crc: u8, signing: Option<&mut SigningKey>) {
    let payload_len = out.buf[1] as usize;
    let crc_at = V2_HEADER_LEN + payload_len;
    if signing.is_some() {
        out.buf[2] |= IFLAG_SIGNED;
    }
    let crc = mavlink_crc(&out.buf[1..crc_at], extra_crc);
    out.buf[crc_at..crc_at + 2].copy_from_slice(&crc.to_le_bytes());
    out.len = (crc_at + 2) as u16;
    if let Some(signing) = signing {
        let sig_at = crc_at + 2;
        let ts = signing.next_timestamp().to_le_bytes();
        out.buf[sig_at] = signing.link_id;
        out.buf[sig_at + 1..sig_at + 7].copy_from_slice(&ts[..6]);
        let total = sig_at + SIGNATURE_LEN;
        out.len = total as u16;
        // The frame is complete except the signature bytes, which are not hashed.
        if let Some(sig) = compute_signature(&signing.key, &out.buf[..total]) {
            out.buf[sig_at + 7..total].copy_from_slice(&sig);
        }
    }
}

/// Why a signing key could not be read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum KeyError {
    /// Neither 32 raw bytes nor 64 hex digits.
    #[error("expected 32 raw bytes or 64 hex characters, found {0} bytes")]
    Length(usize),
}

/// A key as 64 hex digits (how configs and key files write it; whitespace around ignored);
/// `None` unless it is exactly that.
pub fn key_from_hex(hex: &[u8]) -> Option<[u8; 32]> {
    let hex = hex.trim_ascii();
    if hex.len() != 64 || !hex.iter().all(u8::is_ascii_hexdigit) {
        return None;
    }
    let digit = |c: u8| match c {
        b'0'..=b'9' => c - b'0',
        b'a'..=b'f' => c - b'a' + 10,
        _ => c - b'A' + 10,
    };
    let mut key = [0u8; 32];
    for (k, pair) in key.iter_mut().zip(hex.chunks_exact(2)) {
        *k = digit(pair[0]) << 4 | digit(pair[1]);
    }
    Some(key)
}

/// Key file contents: 32 raw bytes, or 64 hex characters (whitespace around ignored).
pub fn parse_key(bytes: &[u8]) -> Result<[u8; 32], KeyError> {
    if let Some(key) = key_from_hex(bytes) {
        return Ok(key);
    }
    <[u8; 32]>::try_from(bytes).map_err(|_| KeyError::Length(bytes.len()))
}

/// A NUL-padded 10-byte name field (cut at 10 bytes, on a char boundary).
fn name_field(name: &str) -> [u8; NAME_LEN] {
    let mut n = name.len().min(NAME_LEN);
    while !name.is_char_boundary(n) {
        n -= 1;
    }
    let mut out = [0u8; NAME_LEN];
    out[..n].copy_from_slice(&name.as_bytes()[..n]);
    out
}
