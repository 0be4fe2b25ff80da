//! Test doubles for the control loop: a fake camera, a fake autopilot link, and a loop
//! built from the shipped test model. Nothing here allocates after construction, so the
//! zero-allocation proof can use them.
#![allow(dead_code)]

use std::cell::Cell;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;

use xnav_logic::control::{ControlLoop, LoopParts};
use xnav_logic::gcs::Gcs;
use xnav_logic::handshake::Handshake;
use xnav_logic::ports::TickSink;
use xnav_logic::ports::{Clock, DepthSource, FlightLink, FrameBuf};
use xnav_policy::{Policy, Telemetry};
use xnav_proto::mav::{msg, Encoder, OutFrame, Setpoint};
use xnav_proto::modes::px4;
use xnavd::config::Config;
use xnavd::control::loop_settings;
use xnavd::link::{ExtendedState, HeartbeatInfo, RcChannels, VehicleSnapshot};
use xnavd::recording::RecorderTx;

/// `models/test-actor.onnx`.
pub fn test_model() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/test-actor.onnx")
}

/// PX4 OFFBOARD in `custom_mode` (main mode 6 in byte 2).
pub const PX4_OFFBOARD: u32 = px4::custom_mode(px4::OFFBOARD, 0);
/// PX4 POSCTL.
pub const PX4_POSCTL: u32 = px4::custom_mode(px4::POSCTL, 0);

/// A camera that delivers a new 848x480 frame on every `latest()` unless stalled, stamped
/// `delay_us` before the clock's now. The picture: ground in the lower half, an obstacle
/// patch whose distance changes with the frame id.
pub struct FakeCamera<C: Clock> {
    pub clock: C,
    pub frame: FrameBuf,
    pub stalled: Arc<AtomicBool>,
    /// Shared so a test can change it while the loop owns the camera.
    pub delay_us: Arc<AtomicU64>,
    /// 0 = normal picture; 1 = all zero (no return); 2 = wrong size; 3 = mostly without a
    /// return (one band of 4 m returns, 5 % of the rows); 4 = the normal picture with its
    /// central third blank; 5 = the normal picture with a return at 0.1 m (under the
    /// sensor's minimum range) in one corner.
    pub fault: Arc<AtomicU32>,
    /// The producer thread's heartbeat stops (a thread stuck in a driver call) while the
    /// slot keeps handing out fresh-looking frames.
    pub beat_stuck: Arc<AtomicBool>,
    /// Non-zero: the backend reports the exposure this long before the receipt
    /// (`FrameBuf::captured_us`), as the RealSense backend does from its frame metadata.
    pub capture_lag_us: Arc<AtomicU64>,
    beats: u64,
    painted: Option<u32>,
}

impl<C: Clock> FakeCamera<C> {
    pub fn new(clock: C) -> Self {
        let mut frame = FrameBuf::new();
        frame.width = 848;
        frame.height = 480;
        frame.depth_scale_m = 0.001;
        Self {
            clock,
            frame,
            stalled: Arc::new(AtomicBool::new(false)),
            delay_us: Arc::new(AtomicU64::new(5_000)),
            fault: Arc::new(AtomicU32::new(0)),
            beat_stuck: Arc::new(AtomicBool::new(false)),
            capture_lag_us: Arc::new(AtomicU64::new(0)),
            beats: 0,
            painted: None,
        }
    }

    fn paint(&mut self) {
        let (w, h) = (848usize, 480usize);
        let fault = self.fault.load(Ordering::Relaxed);
        if fault == 2 {
            // A header that lies: more pixels than the buffer holds.
            self.frame.width = 4000;
            self.frame.height = 4000;
            return;
        }
        self.frame.width = w;
        self.frame.height = h;
        if self.painted != Some(fault) {
            self.painted = Some(fault);
            for y in 0..h {
                let row = &mut self.frame.pixels[y * w..(y + 1) * w];
                if fault == 1 {
                    row.fill(0);
                } else if fault == 3 {
                    row.fill(if y < h / 20 { 4_000 } else { 0 });
                } else if y >= h / 2 {
                    row.fill((1_500 + (h - y) * 30) as u16);
                } else {
                    row.fill(0);
                    row[300..500].fill(4_000);
                }
            }
        }
        if fault == 4 {
            for y in h / 3..h - h / 3 {
                self.frame.pixels[y * w + w / 3..y * w + w - w / 3].fill(0);
            }
        }
        if fault == 5 {
            for y in 0..4 {
                self.frame.pixels[y * w..y * w + 4].fill(100);
            }
        }
        if fault == 0 {
            // A small patch whose distance changes with the frame: every input differs.
            let d = 2_000 + (self.frame.frame_id % 50) as u16 * 100;
            for y in 100..120 {
                self.frame.pixels[y * w + 400..y * w + 420].fill(d);
            }
        }
    }
}

impl<C: Clock> DepthSource for FakeCamera<C> {
    fn latest(&mut self) -> Option<&FrameBuf> {
        if !self.beat_stuck.load(Ordering::Relaxed) {
            self.beats += 1;
        }
        if !self.stalled.load(Ordering::Relaxed) {
            self.frame.frame_id = self.frame.frame_id.wrapping_add(1);
            self.frame.received_us = self
                .clock
                .now_us()
                .saturating_sub(self.delay_us.load(Ordering::Relaxed));
            let lag = self.capture_lag_us.load(Ordering::Relaxed);
            self.frame.captured_us = (lag > 0).then(|| self.frame.received_us.saturating_sub(lag));
            self.paint();
        }
        (self.frame.frame_id > 0).then_some(&self.frame)
    }

    /// A new frame is always there unless stalled (each `latest` makes one).
    fn wait_frame(&mut self, clock: &dyn Clock, deadline_us: u64) -> bool {
        if self.stalled.load(Ordering::Relaxed) {
            clock.sleep_until(deadline_us);
            return false;
        }
        true
    }

    fn name(&self) -> &'static str {
        "fake"
    }

    fn beats(&self) -> Option<u64> {
        Some(self.beats)
    }
}

/// What the fake autopilot received, decoded (`SET_POSITION_TARGET_LOCAL_NED` only).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SentSetpoint {
    pub type_mask: u16,
    pub frame: u8,
    pub vx: f32,
    pub vy: f32,
    pub vz: f32,
    pub yaw_rate: f32,
}

/// Decode a SET_POSITION_TARGET_LOCAL_NED MAVLink 2 frame (trailing zeros of the
/// payload are truncated on the wire).
pub fn decode_setpoint(f: &OutFrame) -> Option<SentSetpoint> {
    if f.msg_id() != Some(msg::SET_POSITION_TARGET_LOCAL_NED) {
        return None;
    }
    let b = f.as_bytes();
    let n = b[1] as usize;
    let mut p = [0u8; 53];
    p[..n.min(53)].copy_from_slice(&b[10..10 + n.min(53)]);
    let f32_at = |o: usize| f32::from_le_bytes([p[o], p[o + 1], p[o + 2], p[o + 3]]);
    Some(SentSetpoint {
        vx: f32_at(16),
        vy: f32_at(20),
        vz: f32_at(24),
        yaw_rate: f32_at(44),
        type_mask: u16::from_le_bytes([p[48], p[49]]),
        frame: p[52],
    })
}

/// A fake autopilot: the snapshot is what the test sets, frames sent are counted and the
/// last setpoint kept. Switches to OFFBOARD when asked (DO_SET_MODE), like PX4.
pub struct FakeLink {
    pub snap: Cell<VehicleSnapshot>,
    pub frames: Cell<u64>,
    pub setpoints: Cell<u64>,
    pub commands: Cell<u64>,
    pub last_setpoint: Cell<Option<SentSetpoint>>,
    pub last_command_id: Cell<u16>,
    pub other: Cell<u64>,
    pub accept: Cell<bool>,
    pub honour_mode_requests: Cell<bool>,
    /// Calls to [`FakeLink::update`] so far.
    pub updates: Cell<u32>,
    /// The `MAV_STATE` the loop last set for our HEARTBEAT.
    pub status: Cell<u8>,
}

impl FakeLink {
    pub fn new() -> Self {
        Self {
            snap: Cell::new(VehicleSnapshot::default()),
            frames: Cell::new(0),
            setpoints: Cell::new(0),
            commands: Cell::new(0),
            last_setpoint: Cell::new(None),
            last_command_id: Cell::new(0),
            other: Cell::new(0),
            accept: Cell::new(true),
            honour_mode_requests: Cell::new(true),
            updates: Cell::new(0),
            status: Cell::new(0),
        }
    }

    /// Refresh the vehicle state at `now_us`: PX4 heartbeat in `custom_mode`, armed, in
    /// the air (EXTENDED_SYS_STATE), and telemetry stamped `age_us` ago. The pilot's
    /// hand-over switch ([`HANDOVER_CHANNEL`]) reads low in the first update and high in
    /// every later one: the pilot hands over once the loop has seen the vehicle.
    pub fn update(&self, now_us: u64, t: Telemetry, custom_mode: u32, telemetry_age_us: u64) {
        let n = self.updates.get() + 1;
        self.updates.set(n);
        let mut s = self.snap.get();
        let mut raw_us = [1500u16; 18];
        raw_us[usize::from(HANDOVER_CHANNEL) - 1] = if n > 1 { 1900 } else { 1000 };
        s.rc = Some(RcChannels {
            raw_us,
            count: 16,
            stamp_us: now_us,
        });
        let count = s.heartbeat.map_or(0, |h| h.count) + 1;
        s.heartbeat = Some(HeartbeatInfo {
            custom_mode,
            base_mode: 0x80 | 0x01,
            autopilot: 12,
            mav_type: 2,
            system_status: 4,
            stamp_us: now_us,
            count,
        });
        s.extended = Some(ExtendedState {
            landed_state: 2,
            vtol_state: 0,
            stamp_us: now_us,
        });
        s.telemetry = t;
        s.telemetry_us = Some(now_us.saturating_sub(telemetry_age_us));
        s.position_us = s.telemetry_us;
        s.attitude_us = s.telemetry_us;
        s.last_rx_us = Some(now_us);
        s.connected = true;
        self.snap.set(s);
    }

    /// The mode the heartbeat shows now (POSCTL before the first heartbeat: the pilot's).
    pub fn mode(&self) -> u32 {
        self.snap
            .get()
            .heartbeat
            .map_or(PX4_POSCTL, |h| h.custom_mode)
    }
}

impl Default for FakeLink {
    fn default() -> Self {
        Self::new()
    }
}

impl FlightLink for FakeLink {
    fn snapshot(&self) -> VehicleSnapshot {
        self.snap.get()
    }

    fn set_status(&self, status: u8) {
        self.status.set(status);
    }

    fn send_setpoint(&self, sp: &Setpoint) -> bool {
        if !self.accept.get() {
            return false;
        }
        self.frames.set(self.frames.get() + 1);
        self.setpoints.set(self.setpoints.get() + 1);
        // What the autopilot would read: the setpoint as the link's writer encodes it.
        let mut f = OutFrame::new();
        Encoder::new(1, 191, (1, 1), None).setpoint(sp, &mut f);
        self.last_setpoint.set(decode_setpoint(&f));
        true
    }

    fn try_send(&self, frame: &OutFrame) -> bool {
        if !self.accept.get() {
            return false;
        }
        self.frames.set(self.frames.get() + 1);
        // A setpoint frame here would bypass the latest-wins slot: counted as `other`.
        match frame.msg_id() {
            Some(76) => {
                self.commands.set(self.commands.get() + 1);
                let b = frame.as_bytes();
                // COMMAND_LONG: 7 floats, then command u16 at payload offset 28.
                let n = b[1] as usize;
                let mut p = [0u8; 33];
                p[..n.min(33)].copy_from_slice(&b[10..10 + n.min(33)]);
                let cmd = u16::from_le_bytes([p[28], p[29]]);
                self.last_command_id.set(cmd);
                if cmd == 176 && self.honour_mode_requests.get() {
                    // PX4 numbers: main mode in param2, sub mode in param3.
                    let f = |i: usize| f32::from_le_bytes([p[i], p[i + 1], p[i + 2], p[i + 3]]);
                    let (main, sub) = (f(4) as u32, f(8) as u32);
                    let mut s = self.snap.get();
                    if let Some(h) = s.heartbeat.as_mut() {
                        h.custom_mode = (main << 16) | (sub << 24);
                    }
                    self.snap.set(s);
                }
            }
            _ => self.other.set(self.other.get() + 1),
        }
        true
    }
}

/// The RC channel of the fake pilot's hand-over switch.
pub const HANDOVER_CHANNEL: u8 = 8;

/// The default configuration with the handshake the fake pilot expects: the mode is
/// requested from POSCTL once the hand-over switch flips high.
pub fn test_config() -> Config {
    let mut c = Config::default();
    c.handshake.engage = xnav_logic::handshake::Engage::Request;
    c.handshake.ready_modes = vec![xnav_logic::handshake::ReadyMode::Posctl];
    c.handshake.handover_switch_channel = HANDOVER_CHANNEL;
    c
}

/// The loop as the daemon builds it, with fakes around it.
pub fn build_loop<C: Clock + Clone>(
    cfg: &Config,
    clock: C,
    recorder: Option<RecorderTx>,
) -> ControlLoop<C, FakeCamera<C>, FakeLink> {
    build_loop_with(cfg, clock, recorder, &test_model())
}

/// [`build_loop`] with another model file.
pub fn build_loop_with<C: Clock + Clone>(
    cfg: &Config,
    clock: C,
    recorder: Option<RecorderTx>,
    model: &std::path::Path,
) -> ControlLoop<C, FakeCamera<C>, FakeLink> {
    let policy = Policy::load(model).expect("test model loads");
    ControlLoop::new(LoopParts {
        settings: loop_settings(cfg),
        clock: clock.clone(),
        depth: FakeCamera::new(clock),
        link: FakeLink::new(),
        policy,
        encoder: Encoder::new(1, 191, (1, 1), None),
        handshake: Handshake::new(&cfg.handshake),
        gcs: Gcs::new(&cfg.gcs),
        recorder: recorder.map(|r| Box::new(r) as Box<dyn TickSink>),
    })
}

/// Hovering 2 m up, heading north, slowly turning.
pub fn hover(k: u64) -> Telemetry {
    Telemetry {
        pos_ned: [0.01 * k as f32, 0.0, -2.0],
        vel_ned: [0.5, 0.0, 0.0],
        yaw: 0.001 * (k % 1000) as f32,
        yaw_rate: 0.01,
    }
}
