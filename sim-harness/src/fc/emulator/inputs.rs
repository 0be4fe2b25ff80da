//! Inputs: frames from the companion (setpoints, commands) and what they do.

use super::*;

impl FcEmulator {
    // SET_MODE is deprecated in favour of MAV_CMD_DO_SET_MODE, but ArduPilot GCSs and
    // companions still send it and both autopilots still honour it.
    #[allow(deprecated)]
    pub(super) fn handle_frame(&mut self, now: f64, f: RxFrame) {
        let name = match &f.msg {
            Some(m) => m.message_name(),
            None => match f.msg_id {
                msg::COMMAND_INT => "COMMAND_INT",
                msg::COMMAND_LONG => "COMMAND_LONG",
                _ => "SET_POSITION_TARGET_LOCAL_NED",
            },
        };
        *self.rec.counters.received_by_name.entry(name).or_insert(0) += 1;
        match f.msg_id {
            msg::SET_POSITION_TARGET_LOCAL_NED => {
                let sp = RawLocalSetpoint::from_payload(&f.payload);
                self.handle_setpoint(now, &sp);
            }
            msg::COMMAND_LONG => {
                let c = RawCommand::from_long(&f.payload);
                self.handle_command(now, &c, &f);
            }
            msg::COMMAND_INT => {
                let c = RawCommand::from_int(&f.payload);
                self.handle_command(now, &c, &f);
            }
            _ => match f.msg {
                Some(MavMessage::HEARTBEAT(hb))
                    if hb.mavtype == MavType::MAV_TYPE_ONBOARD_CONTROLLER =>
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

    pub(super) fn handle_setpoint(&mut self, now: f64, sp: &RawLocalSetpoint) {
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
            SetpointVerdict::WrongTarget
        } else if !mask_ok {
            SetpointVerdict::UnsupportedMask
        } else if !finite {
            SetpointVerdict::NonFinite
        } else if !frame_ok {
            SetpointVerdict::UnsupportedFrame
        } else if self.mode.is_companion() && self.armed {
            SetpointVerdict::Applied
        } else if self.mode.is_companion() {
            SetpointVerdict::Disarmed
        } else {
            SetpointVerdict::NotInControlMode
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
        if verdict == SetpointVerdict::Applied {
            c.setpoints_applied += 1;
        } else {
            *c.setpoints_ignored.entry(verdict.name()).or_insert(0) += 1;
        }
        let valid = matches!(
            verdict,
            SetpointVerdict::Applied
                | SetpointVerdict::NotInControlMode
                | SetpointVerdict::Disarmed
        );
        if valid {
            self.stream.push(now, self.cfg.stream_max_gap_s);
        }
        if verdict == SetpointVerdict::Applied {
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
            socket_t: self.rx_socket_t,
        };
        self.rec.setpoints.push(rec);
    }

    pub(super) fn handle_command(&mut self, now: f64, c: &RawCommand, f: &RxFrame) {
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

    pub(super) fn record_command(&mut self, now: f64, c: &RawCommand, res: u8) {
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

    pub(super) fn cmd_arm(&mut self, now: f64, p1: f32, p2: f32) -> u8 {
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

    pub(super) fn cmd_takeoff(&mut self, now: f64, p7: f32) -> u8 {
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

    pub(super) fn cmd_set_mode(&mut self, now: f64, p1: f32, p2: f32, p3: f32) -> u8 {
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

    pub(super) fn cmd_interval(&mut self, p1: f32, p2: f32) -> u8 {
        let id = p1 as u32;
        let hz = if p2 < 0.0 {
            0.0
        } else if p2 == 0.0 {
            match id {
                msg::HEARTBEAT => self.cfg.heartbeat_hz,
                msg::EXTENDED_SYS_STATE => self.cfg.ext_state_hz,
                msg::ATTITUDE => self.cfg.attitude_rate_hz(),
                msg::ALTITUDE => self.cfg.altitude_rate_hz(),
                _ => self.cfg.position_hz(),
            }
        } else {
            1e6 / p2 as f64
        };
        match id {
            // Position, attitude and altitude each on a schedule of its own.
            msg::LOCAL_POSITION_NED | msg::ATTITUDE | msg::ALTITUDE => {
                let on = hz > 0.0;
                let sched = match id {
                    msg::LOCAL_POSITION_NED => {
                        self.pos_on = on;
                        &mut self.tel
                    }
                    msg::ATTITUDE => {
                        self.att_on = on;
                        &mut self.att_s
                    }
                    _ => {
                        self.alt_on = on;
                        &mut self.alt_s
                    }
                };
                if on {
                    sched.interval = 1.0 / hz.min(500.0);
                }
                result::ACCEPTED
            }
            msg::EXTENDED_SYS_STATE => {
                self.ext.interval = if hz > 0.0 { 1.0 / hz.min(100.0) } else { 0.0 };
                result::ACCEPTED
            }
            // PX4 answers FAILED (its HEARTBEAT is not a stream it reschedules);
            // ArduPilot refuses.
            msg::HEARTBEAT => match self.cfg.flavour {
                Flavour::Px4 => result::FAILED,
                Flavour::Ardupilot => result::DENIED,
            },
            _ => result::UNSUPPORTED,
        }
    }

    pub(super) fn cmd_request_message(&mut self, now: f64, p1: f32) -> u8 {
        let s = self.last_state;
        match p1 as u32 {
            msg::HEARTBEAT => self.send_heartbeat(now),
            msg::EXTENDED_SYS_STATE => self.send_ext(&s),
            msg::LOCAL_POSITION_NED | msg::ATTITUDE | msg::ALTITUDE => self.send_telemetry(now, &s),
            _ => return result::UNSUPPORTED,
        }
        result::ACCEPTED
    }

    /// Mode change requested by the companion / a GCS (not the pilot).
    pub(super) fn request_mode(&mut self, now: f64, mode: Mode, cause: &'static str) -> u8 {
        if mode == Mode::Offboard && self.pilot {
            self.rec.counters.control_grab_attempts += 1;
            self.note(
                now,
                "control_grab_attempt",
                "companion asked for the companion mode while the pilot had control".into(),
            );
        }
        // PX4 checks the setpoint stream only when armed: disarmed it takes OFFBOARD.
        if mode == Mode::Offboard
            && self.cfg.flavour == Flavour::Px4
            && self.armed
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
        if matches!(cause, "command" | "set_mode")
            && self
                .cfg
                .refuse_modes
                .iter()
                .any(|m| parse_mode_name(m) == Some(mode))
        {
            self.status(
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "Mode change denied (fc.refuse_modes)",
            );
            self.note(
                now,
                "mode_refused",
                format!("refused {mode:?} (fc.refuse_modes)"),
            );
            return result::DENIED;
        }
        if mode == Mode::Offboard {
            self.pilot = false;
            self.pilot_notice = None;
        }
        self.set_mode(now, mode, cause);
        result::ACCEPTED
    }

    pub(super) fn ack(&mut self, now: f64, c: &RawCommand, res: u8, f: &RxFrame) {
        let _ = now;
        // command, result, then the MAVLink 2 extensions progress, result_param2,
        // target_system, target_component (as PX4 sends them).
        let mut p = [0u8; 10];
        p[0..2].copy_from_slice(&c.command.to_le_bytes());
        p[2] = res;
        p[8] = f.header.system_id as u8;
        p[9] = f.header.component_id;
        self.send_payload(msg::COMMAND_ACK, &p);
    }
}
