//! Scripted events (pilot, faults, reboots) and the autopilot's timers: offboard-loss and stream schedules.

use super::*;

impl FcEmulator {
    pub(super) fn apply_event(&mut self, now: f64, e: &EventKind) {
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
            EventKind::RcSwitch { channel, pwm } => {
                self.note(
                    now,
                    "rc_switch",
                    format!("pilot: RC channel {channel} to {pwm} us"),
                );
                self.rc[usize::from(*channel) - 1] = *pwm;
                self.send_rc(now);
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

    pub(super) fn start_reboot(&mut self, now: f64, down_s: f64, why: &str) {
        self.rec.counters.reboots += 1;
        self.note(now, "reboot", format!("{why}: silent for {down_s} s"));
        self.down_until = Some(now + down_s);
        self.out.clear();
    }

    pub(super) fn finish_reboot(&mut self, now: f64) {
        self.down_until = None;
        self.boot_t = now;
        let from = self.mode_name();
        self.mode = boot_mode(self.cfg.flavour);
        self.rec.modes.push(ModeChange {
            t: now,
            from: from.into(),
            to: self.mode_name().into(),
            cause: "reboot".into(),
            announced_t: None,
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
        self.tel = Periodic::new(self.cfg.position_hz(), now);
        self.att_s = Periodic::new(self.cfg.attitude_rate_hz(), now);
        self.alt_s = Periodic::new(self.cfg.altitude_rate_hz(), now);
        self.ext = ext_schedule(&self.cfg, now);
        self.pos_on = true;
        self.att_on = true;
        self.alt_on = true;
        self.note(now, "booted", "autopilot back after reboot".into());
    }

    // ---------------------------------------------------------------- timers

    pub(super) fn timeouts(&mut self, now: f64, s: &VehicleState) {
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

    pub(super) fn telemetry(&mut self, now: f64, s: &VehicleState) {
        if self.hb.due(now) {
            self.send_heartbeat(now);
        }
        let due = [self.tel.due(now), self.att_s.due(now), self.alt_s.due(now)];
        let ext_due = self.ext.due(now);
        if self.tel_stall_until.is_none() && due.contains(&true) {
            self.send_telemetry_parts(now, s, due);
        }
        if ext_due {
            self.send_ext(s);
        }
        if self.rc_stream.due(now) {
            self.send_rc(now);
        }
    }
}
