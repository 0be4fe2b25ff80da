//! Outputs: HEARTBEAT, telemetry, EXTENDED_SYS_STATE, STATUSTEXT and the outgoing queue (with signing and spoofing for the fault scripts).

use super::*;

impl FcEmulator {
    pub(super) fn heartbeat_msg(&self, claim: Option<Mode>) -> MavMessage {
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

    pub(super) fn send_heartbeat(&mut self, now: f64) {
        let msg = self.heartbeat_msg(None);
        if self.push(&msg) {
            if self.pilot && self.pilot_notice.is_none() {
                self.pilot_notice = Some(now);
            }
            if let Some(m) = self.rec.modes.last_mut() {
                m.announced_t.get_or_insert(now);
            }
        }
    }

    pub(super) fn send_telemetry(&mut self, now: f64, s: &VehicleState) {
        self.send_telemetry_parts(now, s, [true; 3]);
    }

    /// LOCAL_POSITION_NED, ATTITUDE, ALTITUDE: those of `parts` that are due (and on).
    pub(super) fn send_telemetry_parts(&mut self, now: f64, s: &VehicleState, parts: [bool; 3]) {
        let ms = ((now - self.boot_t).max(0.0) * 1000.0) as u32;
        if self.pos_on && parts[0] {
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
        if self.att_on && parts[1] {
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
        if self.alt_on && parts[2] {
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

    /// RC_CHANNELS: the pilot's radio (sticks centred, switches where the script put them).
    pub(super) fn send_rc(&mut self, now: f64) {
        let ms = ((now - self.boot_t).max(0.0) * 1000.0) as u32;
        let c = self.rc;
        self.push(&MavMessage::RC_CHANNELS(RC_CHANNELS_DATA {
            time_boot_ms: ms,
            chan1_raw: c[0],
            chan2_raw: c[1],
            chan3_raw: c[2],
            chan4_raw: c[3],
            chan5_raw: c[4],
            chan6_raw: c[5],
            chan7_raw: c[6],
            chan8_raw: c[7],
            chan9_raw: c[8],
            chan10_raw: c[9],
            chan11_raw: c[10],
            chan12_raw: c[11],
            chan13_raw: c[12],
            chan14_raw: c[13],
            chan15_raw: c[14],
            chan16_raw: c[15],
            chan17_raw: c[16],
            chan18_raw: c[17],
            chancount: 16,
            rssi: 255,
        }));
    }

    pub(super) fn send_ext(&mut self, s: &VehicleState) {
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

    pub(super) fn status(&mut self, severity: MavSeverity, text: &str) {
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
    pub(super) fn push(&mut self, msg: &MavMessage) -> bool {
        let key = self.key.clone();
        self.push_msg(msg, key.as_ref(), false)
    }

    pub(super) fn push_msg(
        &mut self,
        msg: &MavMessage,
        key: Option<&SigningKey>,
        spoof: bool,
    ) -> bool {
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

    pub(super) fn send_payload(&mut self, id: u32, payload: &[u8]) {
        if self.is_down(self.now) || self.link_is_down(self.now) {
            self.rec.counters.frames_suppressed += 1;
            return;
        }
        let mut buf = [0u8; MAX_FRAME];
        let key = self.key.clone();
        let n = self.enc.encode_payload(id, payload, key.as_ref(), &mut buf);
        self.queue(&buf[..n]);
    }

    pub(super) fn queue(&mut self, frame: &[u8]) {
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
