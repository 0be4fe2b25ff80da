//! Helpers shared by the link tests: an independent MAVLink implementation (the mavlink
//! crate's own framing and reader) to play the autopilot and to check what we send.
#![allow(dead_code)]

use mavlink::dialects::common::*;
use mavlink::{MavHeader, MavlinkReader, SigningConfig, SigningData};

/// The test signing key of the committed vectors: 0x01..0x20.
pub fn test_key() -> [u8; 32] {
    let mut k = [0u8; 32];
    for (i, b) in k.iter_mut().enumerate() {
        *b = i as u8 + 1;
    }
    k
}

/// Frame `msg` as the autopilot (sys/comp) would, with the crate's own writer.
pub fn frame(msg: &MavMessage, sys: u8, comp: u8, seq: u8) -> Vec<u8> {
    let mut out = Vec::new();
    let h = MavHeader {
        system_id: sys.into(),
        component_id: comp,
        sequence: seq,
    };
    mavlink::write_v2_msg(&mut out, h, msg).expect("write");
    out
}

/// MAVLink 1 framing of `msg`.
pub fn frame_v1(msg: &MavMessage, sys: u8, comp: u8, seq: u8) -> Vec<u8> {
    let mut out = Vec::new();
    let h = MavHeader {
        system_id: sys.into(),
        component_id: comp,
        sequence: seq,
    };
    mavlink::write_v1_msg(&mut out, h, msg).expect("write");
    out
}

/// Crate-side signing state for `key` (signs outgoing, rejects unsigned).
pub fn signer(key: [u8; 32], link_id: u8) -> SigningData {
    SigningData::from_config(SigningConfig::new(key, link_id, true, false))
}

/// Signed framing of `msg` with the crate's own signer.
pub fn frame_signed(msg: &MavMessage, sys: u8, comp: u8, seq: u8, s: &SigningData) -> Vec<u8> {
    let mut out = Vec::new();
    let h = MavHeader {
        system_id: sys.into(),
        component_id: comp,
        sequence: seq,
    };
    mavlink::write_v2_msg_signed(&mut out, h, msg, Some(s)).expect("write");
    out
}

/// Every message in `bytes`, read with the crate's reader (unsigned or unverified).
pub fn read_all(bytes: &[u8]) -> Vec<(MavHeader, MavMessage)> {
    let mut r = MavlinkReader::new(bytes);
    let mut out = Vec::new();
    while let Ok(m) = r.read_message::<MavMessage>(mavlink::MavlinkVersion::V2) {
        out.push(m);
    }
    out
}

/// Every message in `bytes` whose signature verifies with `s`.
pub fn read_all_signed(bytes: &[u8], s: &SigningData) -> Vec<(MavHeader, MavMessage)> {
    let mut r = MavlinkReader::new(bytes);
    let mut out = Vec::new();
    while let Ok(m) = r.read_message_signed::<MavMessage>(mavlink::MavlinkVersion::V2, Some(s)) {
        out.push(m);
    }
    out
}

/// PX4 heartbeat: `main_mode` in byte 2 of custom_mode, armed or not.
pub fn hb_px4(main_mode: u32, sub_mode: u32, armed: bool) -> MavMessage {
    let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if armed {
        base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: (main_mode << 16) | (sub_mode << 24),
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: base,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// ArduCopter heartbeat in `mode`.
pub fn hb_apm(mode: u32, armed: bool) -> MavMessage {
    let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if armed {
        base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: mode,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode: base,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// ATTITUDE with the given yaw and body yaw rate.
pub fn attitude(yaw: f32, yawspeed: f32) -> MavMessage {
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: 1000,
        roll: 0.0,
        pitch: 0.0,
        yaw,
        rollspeed: 0.0,
        pitchspeed: 0.0,
        yawspeed,
    })
}

/// LOCAL_POSITION_NED.
pub fn position(p: [f32; 3], v: [f32; 3]) -> MavMessage {
    MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
        time_boot_ms: 1000,
        x: p[0],
        y: p[1],
        z: p[2],
        vx: v[0],
        vy: v[1],
        vz: v[2],
    })
}

/// A small deterministic PRNG (xorshift64*), so fuzz-ish tests are reproducible.
pub struct Rng(pub u64);

impl Rng {
    pub fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    pub fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}
