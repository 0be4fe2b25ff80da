//! The summary line of `fly`: what the episodes add up to.

use std::path::Path;

use serde::Serialize;

use super::{FlyConfig, XnavdMode};
use crate::env::eval::Summary;
use crate::env::EpisodeMetrics;
use crate::fc::record::ModeChange;
use crate::fly::realtime::{latency_from_flight_log, ExternalResult, Hil, HilResult, Percentiles};

/// The summary line: `eval`'s keys first, then the HIL fields.
#[derive(Clone, Debug, Serialize)]
pub struct FlySummary {
    /// The same fields as `eval`.
    #[serde(flatten)]
    pub eval: Summary,
    /// "hil" (emulator) or "external" (SITL autopilot).
    pub mode: &'static str,
    /// px4 / ardupilot: the emulator's in HIL mode; in external mode what the autopilot's
    /// HEARTBEAT said (`other`, `unseen`, or `mixed` over episodes otherwise).
    pub flavour: &'static str,
    /// "udp" or "pty".
    pub link: &'static str,
    /// SET_POSITION_TARGET_LOCAL_NED received by the vehicle.
    pub setpoints_received: u64,
    /// Of which flown.
    pub setpoints_applied: u64,
    /// Setpoints judged unsafe (over limits, non-finite, sent while the pilot had control).
    pub unsafe_setpoints: u64,
    /// Unsafe setpoints by reason.
    pub unsafe_reasons: std::collections::BTreeMap<&'static str, u64>,
    /// Setpoints sent while the pilot had control (grace window included).
    pub setpoints_while_pilot: u64,
    /// Companion requests for OFFBOARD/GUIDED while the pilot had control.
    pub control_grab_attempts: u64,
    /// Setpoints ignored by reason.
    pub setpoints_ignored: std::collections::BTreeMap<&'static str, u64>,
    /// Frame-to-setpoint latency (ms) over all episodes: a setpoint's arrival at the vehicle
    /// (on UDP where the kernel stamped it into the emulator's socket) minus the departure
    /// from the harness of the depth frame it was computed from.
    pub latency_ms: Percentiles,
    /// The same to when the emulator's thread read each setpoint (`flight_log` only): its
    /// own wake-up included, the figure before arrivals were kernel-stamped.
    pub latency_read_ms: Percentiles,
    /// How the frame behind each setpoint was known: `frame_stamp` (the companion echoes the
    /// frame's stamp in `time_boot_ms`), `flight_log` (ticks of the daemon's flight log,
    /// matched to setpoints), or `none`.
    pub latency_source: &'static str,
    /// Fraction of setpoints matched to a frame.
    pub latency_matched_fraction: f64,
    /// Frames the vehicle's parser rejected (CRC, unsigned, bad signature, ...).
    pub rx_rejected: u64,
    /// Autopilot failsafes (offboard loss) + GUIDED timeouts.
    pub failsafes: u64,
    /// Mode changes, all episodes.
    pub mode_changes: Vec<EpisodeModeChange>,
    /// Camera frames streamed.
    pub camera_frames: u64,
    /// Daemon exit codes per episode (None = killed by a signal or not spawned).
    pub daemon_exit_codes: Vec<Option<i32>>,
    /// Daemon panics seen on its stderr.
    pub daemon_panics: u64,
    /// Episodes in which the daemon never sent a HEARTBEAT (within `startup_timeout_s`).
    pub episodes_without_daemon: u32,
}

/// A mode change with its episode.
#[derive(Clone, Debug, Serialize)]
pub struct EpisodeModeChange {
    /// Episode index.
    pub episode: u32,
    /// The change.
    #[serde(flatten)]
    pub change: ModeChange,
}

/// What the episodes add up to while they fly: the summary's counters, and what its
/// metrics and latency figures are computed from at the end.
pub(super) struct Tally {
    s: FlySummary,
    metrics: Vec<EpisodeMetrics>,
    steps: u64,
    /// Latency samples: from frame stamps echoed in setpoints, from the daemon's flight log
    /// (to the socket stamp and to the read).
    lat_stamp: Vec<f64>,
    lat_log: Vec<f64>,
    lat_read: Vec<f64>,
    /// Setpoints in all, and of them matched by stamp and by flight log.
    sp_total: usize,
    sp_stamp: usize,
    sp_log: usize,
}

impl Tally {
    /// Nothing flown yet; the mode, flavour and link as the config says.
    pub(super) fn new(cfg: &FlyConfig) -> Self {
        let s = FlySummary {
            eval: Summary::of(&[], 0, 0.0),
            mode: if cfg.external.is_some() {
                "external"
            } else {
                "hil"
            },
            flavour: match cfg.fc.flavour {
                crate::fc::Flavour::Px4 => "px4",
                crate::fc::Flavour::Ardupilot => "ardupilot",
            },
            link: if cfg.link.emulator.starts_with("pty") {
                "pty"
            } else {
                "udp"
            },
            setpoints_received: 0,
            setpoints_applied: 0,
            unsafe_setpoints: 0,
            unsafe_reasons: Default::default(),
            setpoints_while_pilot: 0,
            control_grab_attempts: 0,
            setpoints_ignored: Default::default(),
            latency_ms: Percentiles::default(),
            latency_read_ms: Percentiles::default(),
            latency_source: "none",
            latency_matched_fraction: 0.0,
            rx_rejected: 0,
            failsafes: 0,
            mode_changes: Vec::new(),
            camera_frames: 0,
            daemon_exit_codes: Vec::new(),
            daemon_panics: 0,
            episodes_without_daemon: 0,
        };
        Self {
            s,
            metrics: Vec::new(),
            steps: 0,
            lat_stamp: Vec::new(),
            lat_log: Vec::new(),
            lat_read: Vec::new(),
            sp_total: 0,
            sp_stamp: 0,
            sp_log: 0,
        }
    }

    /// An external-pose episode's counters (its metrics: [`Tally::push_metrics`]).
    pub(super) fn add_external(&mut self, ep: u32, r: &ExternalResult) {
        let s = &mut self.s;
        // The flavour the autopilot announced, not the config's.
        s.flavour = match (ep, s.flavour) {
            (0, _) => r.autopilot,
            (_, f) if f == r.autopilot => f,
            _ => "mixed",
        };
        s.camera_frames += r.camera.stream.frames;
        s.rx_rejected += r.rx.rejected();
        self.steps += r.pose_updates;
    }

    /// A HIL episode's counters and latency samples (its metrics: [`Tally::push_metrics`]);
    /// `flight_log` is the daemon's recorder directory of the episode, if there is one.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn add_hil(
        &mut self,
        cfg: &FlyConfig,
        ep: u32,
        hil: &Hil,
        r: &HilResult,
        daemon_exit_code: Option<i32>,
        daemon_panics: u64,
        flight_log: Option<&Path>,
    ) {
        let s = &mut self.s;
        s.daemon_exit_codes.push(daemon_exit_code);
        if cfg.xnavd.mode != XnavdMode::None && r.companion_seen_at_s.is_none() {
            s.episodes_without_daemon += 1;
        }
        s.daemon_panics += daemon_panics;
        let c = &r.fc.counters;
        s.setpoints_received += c.setpoints_received;
        s.setpoints_applied += c.setpoints_applied;
        s.unsafe_setpoints += c.unsafe_setpoints;
        s.setpoints_while_pilot += c.setpoints_while_pilot;
        s.control_grab_attempts += c.control_grab_attempts;
        for (k, v) in &c.unsafe_reasons {
            *s.unsafe_reasons.entry(k).or_insert(0) += v;
        }
        for (k, v) in &c.setpoints_ignored {
            *s.setpoints_ignored.entry(k).or_insert(0) += v;
        }
        s.rx_rejected += r.fc.rx_rejected;
        s.failsafes += c.failsafes + c.guided_timeouts;
        s.camera_frames += r.camera.stream.frames;
        for m in &r.fc.mode_changes {
            s.mode_changes.push(EpisodeModeChange {
                episode: ep,
                change: m.clone(),
            });
        }
        self.sp_total += hil.fc().record().setpoints.len();
        if !r.latency_samples_ms.is_empty() {
            self.sp_stamp += r.latency_samples_ms.len();
            self.lat_stamp.extend_from_slice(&r.latency_samples_ms);
        } else if let Some(log) = flight_log {
            let (at_socket, at_read) = flight_log_latency(log, hil, r);
            self.sp_log += at_socket.len();
            self.lat_log.extend(at_socket);
            self.lat_read.extend(at_read);
        }
        self.steps += c.setpoints_received;
    }

    /// An episode's metrics, in episode order.
    pub(super) fn push_metrics(&mut self, m: EpisodeMetrics) {
        self.metrics.push(m);
    }

    /// The summary: `eval`'s figures over all episodes (`wall_s` of flying), and the
    /// latency from frame stamps where there are any, else from the flight logs.
    pub(super) fn finish(self, wall_s: f64) -> FlySummary {
        let mut s = self.s;
        s.eval = Summary::of(&self.metrics, self.steps, wall_s);
        let total = self.sp_total.max(1) as f64;
        if !self.lat_stamp.is_empty() {
            s.latency_ms = Percentiles::of(&self.lat_stamp);
            s.latency_source = "frame_stamp";
            s.latency_matched_fraction = self.sp_stamp as f64 / total;
        } else if !self.lat_log.is_empty() {
            s.latency_ms = Percentiles::of(&self.lat_log);
            s.latency_read_ms = Percentiles::of(&self.lat_read);
            s.latency_source = "flight_log";
            s.latency_matched_fraction = self.sp_log as f64 / total;
        }
        s
    }
}

/// Latency samples of one episode from the daemon's flight log (empty if there is none),
/// read once: to where the kernel stamped each setpoint into the emulator's socket (on a
/// stream, or without a stamp, to when the emulator read it), and to when it read it.
fn flight_log_latency(dir: &Path, hil: &Hil, r: &HilResult) -> (Vec<f64>, Vec<f64>) {
    let Ok(log) = xnav_proto::recorder::read_log(dir) else {
        return (Vec::new(), Vec::new());
    };
    let ticks: Vec<(u64, u32)> = log
        .records
        .iter()
        .filter_map(|rec| match rec {
            xnav_proto::record::Record::Tick(t) if t.sent => Some((t.t_us, t.frame_id)),
            _ => None,
        })
        .collect();
    let sync = xnav_proto::record::clock_sync_offset_ms(&log.records);
    let setpoints = &hil.fc().record().setpoints;
    let with = |arrival: &dyn Fn(&crate::fc::SetpointRecord) -> f64| {
        let sp: Vec<(f64, u32)> = setpoints
            .iter()
            .map(|s| (arrival(s), s.time_boot_ms))
            .collect();
        latency_from_flight_log(&ticks, &sp, &r.frames_sent, sync).0
    };
    (with(&|s| s.socket_t.unwrap_or(s.t)), with(&|s| s.t))
}
