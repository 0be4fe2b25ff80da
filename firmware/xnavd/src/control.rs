//! The control loop: one thread, an absolute-deadline ticker, and per tick
//! depth → preprocess → state features → policy + explanation → safety → handshake →
//! encode → hand-off to the link writer → explanation to the GCS → snapshot to the recorder.
//!
//! Everything the tick touches is allocated in [`ControlLoop::new`]: the network input,
//! the explanation, the outgoing frame, the sentence, the recorder's snapshot pool. The
//! tick takes the newest depth frame and vehicle snapshot without waiting, holds no lock
//! across its work, does no I/O of its own (no logging either: its events go to the
//! recorder thread, which logs them) and allocates nothing — `tests/zero_alloc.rs` proves
//! it with a counting allocator over 10 000 ticks.
//!
//! A setpoint is computed fresh in each tick from that tick's inputs and handed to the
//! writer once; nothing ever re-sends it. If the loop stalls, setpoints stop and the
//! autopilot's own offboard-loss failsafe takes over.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use xnav_policy::preprocess::depth_to_input;
use xnav_policy::{state_features, DepthImage, Explanation, Policy, StateVec, DEPTH_LEN};

use crate::config::{Config, FailsafeAction, GoalConfig, GoalFrame};
use crate::depth::{NoReturn, Watchdog, WatchdogEvent, WatchdogHandle};
use crate::engagement::{Engagement, EngagementTx, Status};
use crate::gcs::Gcs;
use crate::handshake::{Handover, Handshake};
use crate::hw::{Clock, DepthSource, FlightLink};
use crate::link::VehicleSnapshot;
use crate::recording::RecorderTx;
use crate::safety::{
    compose_sentence, override_clause, Rule, SafetyConfig, SafetyInput, Setpoint, Supervisor,
    Verdict, SENTENCE_CAP,
};
use crate::sdnotify::LoopHeartbeat;
use crate::streams::{StreamEvent, StreamRequests};
use crate::ticker::{FrameTicker, TickCause, TickInfo, Ticker};
use xnav_proto::mav::{Encoder, OutFrame};

/// The loop's settings, taken from the [`Config`] at start-up.
#[derive(Clone, Debug)]
pub struct LoopSettings {
    /// Tick rate (Hz): the cap when frame-driven, the deadline rate otherwise.
    pub rate_hz: f32,
    /// `Some(fallback rate)` to tick on each new frame (`control.frame_driven`), `None`
    /// for fixed deadlines at `rate_hz`.
    pub frame_driven_fallback_hz: Option<f32>,
    /// The goal.
    pub goal: GoalConfig,
    /// Store the network input every this many ticks (0 = never).
    pub input_decimation: u32,
    /// Frame watchdog timeout (µs).
    pub watchdog_us: u64,
    /// Overruns are logged at most this often (µs).
    pub overrun_log_interval_us: u64,
    /// The supervisor's rules.
    pub safety: SafetyConfig,
    /// Blank frames are flown on above this height (`depth.blank_frame_min_height_m`).
    pub blank_frame_min_height_m: Option<f32>,
    /// Frames with more no-return pixels than this fraction are not flown on below
    /// `blank_frame_min_height_m` (`depth.max_no_return_fraction`).
    pub max_no_return_fraction: f32,
    /// The same for the central third of the image (`depth.max_no_return_fraction_centre`).
    pub max_no_return_fraction_centre: f32,
    /// Returns nearer than this count as an obstacle at this range (`depth.min_range_m`).
    pub min_range_m: f32,
    /// An input thread whose heartbeat stops this long (µs) is stuck
    /// (`failsafe.thread_stall_ms`).
    pub thread_stall_us: u64,
}

impl LoopSettings {
    /// From the daemon configuration.
    pub fn from_config(cfg: &Config) -> Self {
        Self {
            rate_hz: cfg.control.rate_hz,
            frame_driven_fallback_hz: cfg.control.frame_driven.then_some(cfg.control.fallback_hz),
            goal: cfg.goal.clone(),
            input_decimation: if cfg.recorder.enabled {
                cfg.recorder.input_decimation
            } else {
                0
            },
            watchdog_us: cfg.depth.watchdog_ms as u64 * 1000,
            overrun_log_interval_us: (cfg.control.overrun_log_interval_s as f64 * 1e6) as u64,
            safety: cfg.safety_config(),
            blank_frame_min_height_m: cfg.depth.blank_frame_min_height_m,
            max_no_return_fraction: cfg.depth.max_no_return_fraction,
            max_no_return_fraction_centre: cfg.depth.max_no_return_fraction_centre,
            min_range_m: cfg.depth.min_range_m,
            thread_stall_us: cfg.failsafe.thread_stall_ms as u64 * 1000,
        }
    }
}

/// Tick durations in 10 µs buckets up to 40.95 ms (the last bucket holds everything above):
/// percentiles without storing samples or allocating per tick.
#[derive(Clone, Debug)]
pub struct TickHistogram {
    buckets: Box<[u32; Self::BUCKETS]>,
    count: u64,
    max_us: u32,
}

impl TickHistogram {
    const BUCKETS: usize = 4096;
    const WIDTH_US: u32 = 10;

    /// An empty histogram.
    pub fn new() -> Self {
        Self {
            buckets: Box::new([0; Self::BUCKETS]),
            count: 0,
            max_us: 0,
        }
    }

    /// Add one tick duration.
    pub fn record(&mut self, us: u32) {
        let i = ((us / Self::WIDTH_US) as usize).min(Self::BUCKETS - 1);
        self.buckets[i] = self.buckets[i].saturating_add(1);
        self.count += 1;
        self.max_us = self.max_us.max(us);
    }

    /// Ticks recorded.
    pub fn count(&self) -> u64 {
        self.count
    }

    /// Longest tick (µs).
    pub fn max_us(&self) -> u32 {
        self.max_us
    }

    /// The `p`-th percentile (0..=100) as the upper edge of its bucket (µs); 0 if empty.
    pub fn percentile_us(&self, p: f64) -> u32 {
        if self.count == 0 {
            return 0;
        }
        let want = ((p / 100.0) * self.count as f64).ceil().max(1.0) as u64;
        let mut seen = 0u64;
        for (i, &n) in self.buckets.iter().enumerate() {
            seen += n as u64;
            if seen >= want {
                if i == Self::BUCKETS - 1 {
                    return self.max_us;
                }
                return ((i as u32 + 1) * Self::WIDTH_US).min(self.max_us.max(Self::WIDTH_US));
            }
        }
        self.max_us
    }
}

impl Default for TickHistogram {
    fn default() -> Self {
        Self::new()
    }
}

/// Counters the loop publishes for other threads (health report, shutdown summary).
#[derive(Debug, Default)]
pub struct LoopCounters {
    /// Ticks run.
    pub ticks: AtomicU64,
    /// Ticks whose work took longer than the period.
    pub overruns: AtomicU64,
    /// Frame-driven ticks that ran on the fallback deadline (no new frame in time).
    pub deadline_ticks: AtomicU64,
    /// Deadlines skipped because a tick ran past the next one.
    pub missed_deadlines: AtomicU64,
    /// Setpoints handed to the link.
    pub setpoints_sent: AtomicU64,
    /// Setpoints the link refused (queue full).
    pub setpoints_refused: AtomicU64,
    /// Depth frames rejected (bad size or scale, or more pixels without a return than
    /// `depth.max_no_return_fraction[_centre]` allow below the blank-frame height).
    pub frames_rejected: AtomicU64,
    /// Ticks the supervisor overrode (anything but nominal).
    pub overrides: AtomicU64,
}

/// Watches an input thread's heartbeat counter: a counter that stops moving for longer
/// than the limit is a stuck thread (its input is then treated as stale).
#[derive(Clone, Copy, Debug, Default)]
pub struct BeatWatch {
    last: Option<u64>,
    since_us: u64,
    stalled: bool,
}

impl BeatWatch {
    /// Look at `count` (`None`: this input has no counter, or it does not apply now) at
    /// `now_us`; returns `Some(true)` when the thread just got stuck, `Some(false)` when it
    /// just came back.
    pub fn observe(&mut self, now_us: u64, count: Option<u64>, limit_us: u64) -> Option<bool> {
        let Some(c) = count else {
            self.last = None;
            return self.stalled.then(|| {
                self.stalled = false;
                false
            });
        };
        if self.last != Some(c) {
            self.last = Some(c);
            self.since_us = now_us;
            if self.stalled {
                self.stalled = false;
                return Some(false);
            }
            return None;
        }
        if !self.stalled && now_us.saturating_sub(self.since_us) > limit_us {
            self.stalled = true;
            return Some(true);
        }
        None
    }

    /// Stuck now.
    pub fn stalled(&self) -> bool {
        self.stalled
    }

    /// How long the counter has not moved (µs).
    pub fn still_for_us(&self, now_us: u64) -> u64 {
        now_us.saturating_sub(self.since_us)
    }
}

/// Where home and the goal are, fixed when navigation starts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Anchor {
    /// Position NED where navigation started (the geofence's centre).
    pub home_ned: [f32; 3],
    /// The goal NED.
    pub goal_ned: [f32; 3],
}

/// Straight-line (3-D) distance from `pos` to the goal (m): the one goal rule of the
/// daemon and the harness (`success_radius_m`), within `goal.tolerance_m`.
pub fn goal_distance(goal_ned: [f32; 3], pos_ned: [f32; 3]) -> f32 {
    let d = [
        goal_ned[0] - pos_ned[0],
        goal_ned[1] - pos_ned[1],
        goal_ned[2] - pos_ned[2],
    ];
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

/// The goal NED for a vehicle at `pos` with heading `yaw` (used at anchoring).
pub fn goal_from(goal: &GoalConfig, pos: [f32; 3], yaw: f32) -> [f32; 3] {
    let p = goal.position;
    match goal.frame {
        GoalFrame::Ned => p,
        GoalFrame::StartNed => [pos[0] + p[0], pos[1] + p[1], pos[2] + p[2]],
        GoalFrame::StartBody => {
            let (s, c) = yaw.sin_cos();
            [
                pos[0] + p[0] * c - p[1] * s,
                pos[1] + p[0] * s + p[1] * c,
                pos[2] - p[2],
            ]
        }
    }
}

/// What one tick did (for tests and the zero-allocation proof).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TickOutcome {
    /// A setpoint was handed to the link (and accepted).
    pub sent: bool,
    /// The setpoint (body NED), whether or not it was sent.
    pub setpoint: Setpoint,
    /// The supervisor's verdict.
    pub verdict: Verdict,
    /// The handshake state after this tick.
    pub mode: &'static str,
    /// The tick's work time (µs).
    pub tick_us: u32,
}

/// The control loop with everything it owns.
pub struct ControlLoop<C: Clock, D: DepthSource, L: FlightLink> {
    settings: LoopSettings,
    clock: C,
    depth: D,
    link: L,
    policy: Policy,
    encoder: Encoder,
    handshake: Handshake,
    streams: StreamRequests,
    gcs: Gcs,
    supervisor: Supervisor,
    watchdog: Watchdog,
    recorder: Option<RecorderTx>,
    heartbeat: Option<Arc<LoopHeartbeat>>,
    counters: Arc<LoopCounters>,
    hist: TickHistogram,

    period_us: u64,
    start_us: u64,
    depth_max_m: f32,
    input: Box<DepthImage>,
    input_received_us: Option<u64>,
    input_frame_id: u32,
    depth_min_m: f32,
    depth_mean: f32,
    state: StateVec,
    expl: Box<Explanation>,
    sentence: heapless::String<SENTENCE_CAP>,
    frame: OutFrame,
    anchor: Option<Anchor>,
    tick: u64,

    prev_mode: &'static str,
    prev_rule: Rule,
    prev_connected: bool,
    prev_heartbeat: bool,
    overruns_logged: u64,
    last_overrun_log_us: Option<u64>,
    frames_rejected_logged: u64,
    /// Exact head Shapley beside the loop (`control.exact_head_shapley_hz`), if on.
    exact: Option<crate::exact::ExactLane>,
    /// The head inputs of the DeepSHAP reference: the "absent" values of exact Shapley.
    reference_head: [f32; xnav_policy::HEAD_INPUTS],
    /// Where engagement changes go to be kept across a restart ([`crate::engagement`]).
    engagement: Option<EngagementTx>,
    /// The companion's uptime (µs) minus this clock, for the autopilot's boot instant.
    uptime_offset_us: i64,
    /// The last status handed to the writer.
    saved_status: Option<Status>,
    /// A previous run's anchor, used if control is resumed.
    resume_anchor: Option<Anchor>,
    /// The camera producer thread's heartbeat.
    camera_beat: BeatWatch,
    /// The link task's heartbeat (watched while the link is up).
    link_beat: BeatWatch,
    /// A warning for the GCS (STATUSTEXT), sent once the autopilot is heard.
    notice: Option<&'static str>,
}

impl<C: Clock, D: DepthSource, L: FlightLink> ControlLoop<C, D, L> {
    /// Assemble the loop; allocates everything the ticks will use.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        settings: LoopSettings,
        clock: C,
        depth: D,
        link: L,
        policy: Policy,
        encoder: Encoder,
        handshake: Handshake,
        gcs: Gcs,
        recorder: Option<RecorderTx>,
    ) -> Self {
        let now = clock.now_us();
        let period_us = (1e6 / settings.rate_hz as f64).round().max(1.0) as u64;
        let depth_max_m = policy.meta().depth_max_m;
        Self {
            supervisor: Supervisor::new(settings.safety),
            watchdog: Watchdog::new(settings.watchdog_us, now),
            streams: StreamRequests::new(handshake.config().request_messages),
            settings,
            clock,
            depth,
            link,
            policy,
            encoder,
            handshake,
            gcs,
            recorder,
            heartbeat: None,
            counters: Arc::new(LoopCounters::default()),
            hist: TickHistogram::new(),
            period_us,
            start_us: now,
            depth_max_m,
            input: Box::new([0.0; DEPTH_LEN]),
            input_received_us: None,
            input_frame_id: 0,
            depth_min_m: f32::INFINITY,
            depth_mean: 0.0,
            state: [0.0; 6],
            expl: Explanation::new(),
            sentence: heapless::String::new(),
            frame: OutFrame::new(),
            anchor: None,
            tick: 0,
            prev_mode: "start",
            prev_rule: Rule::Nominal,
            prev_connected: false,
            prev_heartbeat: false,
            overruns_logged: 0,
            last_overrun_log_us: None,
            frames_rejected_logged: 0,
            exact: None,
            reference_head: [0.0; xnav_policy::HEAD_INPUTS],
            engagement: None,
            uptime_offset_us: 0,
            saved_status: None,
            resume_anchor: None,
            camera_beat: BeatWatch::default(),
            link_beat: BeatWatch::default(),
            notice: None,
        }
    }

    /// Tell the GCS `text` once (STATUSTEXT, severity WARNING) when the autopilot is first
    /// heard, and record it as a `notice` event: e.g. that the flight log is off.
    pub fn set_notice(&mut self, text: &'static str) {
        self.notice = Some(text);
    }

    /// Keep the engagement across restarts: changes are posted to `tx`; `prior` is what a
    /// previous run left for this companion boot (see [`Handshake::set_prior`]);
    /// `uptime_offset_us` is the companion's uptime minus this loop's clock (µs), so that
    /// the autopilot's `time_boot_ms` gives its boot instant on a clock that outlives us.
    pub fn set_engagement(
        &mut self,
        tx: Option<EngagementTx>,
        prior: Option<Engagement>,
        uptime_offset_us: i64,
    ) {
        self.engagement = tx;
        self.uptime_offset_us = uptime_offset_us;
        self.resume_anchor = prior.map(|p| Anchor {
            home_ned: p.home_ned,
            goal_ned: p.goal_ned,
        });
        self.saved_status = prior.map(|p| p.status).filter(|s| *s == Status::Released);
        self.handshake.set_prior(prior);
    }

    /// The autopilot's boot instant on the companion's uptime clock (ms), from the last
    /// LOCAL_POSITION_NED's `time_boot_ms`.
    fn autopilot_boot_ms(&self, snap: &VehicleSnapshot) -> Option<i64> {
        snap.position_us.map(|t| {
            (self.uptime_offset_us + t as i64) / 1000 - i64::from(snap.autopilot_time_boot_ms)
        })
    }

    /// Explain ticks exactly on the worker behind `lane` (see [`crate::exact`]).
    pub fn set_exact_lane(&mut self, lane: crate::exact::ExactLane) {
        self.reference_head = self.policy.reference_head_features();
        self.exact = Some(lane);
    }

    /// Beat `hb` after every tick (systemd watchdog: see [`crate::sdnotify`]).
    pub fn set_heartbeat(&mut self, hb: Arc<LoopHeartbeat>) {
        self.heartbeat = Some(hb);
    }

    /// The counters other threads may read.
    pub fn counters(&self) -> Arc<LoopCounters> {
        self.counters.clone()
    }

    /// The frame watchdog's shared verdict (for a backend that restarts its device).
    pub fn watchdog(&self) -> WatchdogHandle {
        self.watchdog.handle()
    }

    /// Publish the frame watchdog's verdict through `h` (the one given to the backend).
    pub fn set_watchdog_handle(&mut self, h: WatchdogHandle) {
        self.watchdog.set_handle(h);
    }

    /// Tick durations so far.
    pub fn histogram(&self) -> &TickHistogram {
        &self.hist
    }

    /// The anchor, once navigation started.
    pub fn anchor(&self) -> Option<Anchor> {
        self.anchor
    }

    /// The last tick's explanation.
    pub fn explanation(&self) -> &Explanation {
        &self.expl
    }

    /// The last tick's sentence (with the supervisor's clause).
    pub fn sentence(&self) -> &str {
        &self.sentence
    }

    /// The depth source (tests reach their fake camera).
    pub fn depth(&self) -> &D {
        &self.depth
    }

    /// The link (tests inspect their fake).
    pub fn link(&self) -> &L {
        &self.link
    }

    /// The clock.
    pub fn clock(&self) -> &C {
        &self.clock
    }

    /// The period (µs).
    pub fn period_us(&self) -> u64 {
        self.period_us
    }

    /// Run ticks until `stop` is set; returns the loop (for its statistics). After it
    /// returns no setpoint is sent any more. Frame-driven by default (a tick per new frame,
    /// at most `rate_hz`, and one at the latest every `1 / fallback_hz`), else on absolute
    /// deadlines at `rate_hz`.
    pub fn run(mut self, stop: &AtomicBool) -> Self {
        let Some(fallback_hz) = self.settings.frame_driven_fallback_hz else {
            let mut ticker = Ticker::new(self.clock.now_us(), self.period_us);
            while !stop.load(Ordering::Relaxed) {
                let info = ticker.wait(&self.clock);
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                self.tick(&info);
            }
            return self;
        };
        let rate = self.settings.rate_hz as f64;
        let mut sched = FrameTicker::new(self.clock.now_us(), rate, fallback_hz as f64);
        while !stop.load(Ordering::Relaxed) {
            let fallback_at = sched.fallback_at();
            let ok_at = sched.frame_ok_at(self.clock.now_us());
            let cause = if ok_at < fallback_at {
                self.clock.sleep_until(ok_at);
                if self.depth.wait_frame(&self.clock, fallback_at) {
                    TickCause::Frame
                } else {
                    TickCause::Deadline
                }
            } else {
                self.clock.sleep_until(fallback_at);
                TickCause::Deadline
            };
            if stop.load(Ordering::Relaxed) {
                break;
            }
            let info = sched.release(self.clock.now_us(), cause);
            if cause == TickCause::Deadline {
                self.counters.deadline_ticks.fetch_add(1, Ordering::Relaxed);
            }
            self.tick(&info);
        }
        self
    }

    fn event(&mut self, now: u64, name: &'static str, detail: core::fmt::Arguments<'_>) {
        let t = now.saturating_sub(self.start_us);
        if let Some(r) = self.recorder.as_mut() {
            r.event(t, name, detail);
        }
    }

    /// One tick at the time `info` released it. Public so tests and the zero-allocation
    /// proof can drive the loop with a mock clock.
    pub fn tick(&mut self, info: &TickInfo) -> TickOutcome {
        let t0 = self.clock.now_us();
        let now = info.now_us;
        let snap: VehicleSnapshot = self.link.snapshot();

        // --- depth: the newest frame, preprocessed once when it is new ---
        // A blank frame is open space only high above the ground, on fresh telemetry.
        let blank_is_open = self.settings.blank_frame_min_height_m.is_some_and(|h0| {
            snap.position_us
                .is_some_and(|t| now.saturating_sub(t) <= self.settings.safety.telemetry_stale_us)
                && -snap.telemetry.pos_ned[2] > h0
        });
        let status = {
            let frame = self.depth.latest();
            let status = self.watchdog.observe(now, frame);
            if status.new_frame {
                if let Some(f) = frame {
                    let df = f.as_frame();
                    // A frame without a single return, or mostly without (whole frame or
                    // its central third), is a covered or failed sensor, not open space
                    // (the ground is in view): not flown on, unless the vehicle is above
                    // `blank_frame_min_height_m`.
                    let nr = NoReturn::measure(df.width, df.height, df.data);
                    let too_blank = nr.whole > self.settings.max_no_return_fraction
                        || nr.centre > self.settings.max_no_return_fraction_centre;
                    match depth_to_input(&df, self.depth_max_m, &mut self.input) {
                        Ok(d)
                            if (!too_blank || blank_is_open)
                                && (d.is_finite() || (d == f32::INFINITY && blank_is_open)) =>
                        {
                            // Nearer than the sensor's minimum range: something right at
                            // the lens, an obstacle at that range, never open space.
                            self.depth_min_m = d.max(self.settings.min_range_m);
                            self.input_received_us = Some(f.received_us);
                            self.input_frame_id = f.frame_id;
                            self.depth_mean = self.input.iter().sum::<f32>() / DEPTH_LEN as f32;
                        }
                        _ => {
                            self.counters
                                .frames_rejected
                                .fetch_add(1, Ordering::Relaxed);
                        }
                    }
                }
            }
            status
        };
        let src = self.depth.name();
        match status.event {
            Some(WatchdogEvent::FirstFrame) => {
                self.event(now, "camera_first_frame", format_args!("{src}"))
            }
            Some(WatchdogEvent::Stalled { since_ms }) => self.event(
                now,
                "camera_stalled",
                format_args!("{src}: no new frame for {since_ms} ms"),
            ),
            Some(WatchdogEvent::Resumed { after_ms }) => self.event(
                now,
                "camera_resumed",
                format_args!("{src}: frames back after {after_ms} ms"),
            ),
            None => {}
        }
        let rejected = self.counters.frames_rejected.load(Ordering::Relaxed);
        if rejected != self.frames_rejected_logged
            && (self.frames_rejected_logged == 0 || rejected.is_power_of_two())
        {
            self.frames_rejected_logged = rejected;
            self.event(
                now,
                "frame_rejected",
                format_args!(
                    "{rejected} depth frames rejected (bad size/scale, or too many pixels without a return)"
                ),
            );
        }
        // --- input threads: a stuck one's input is stale, whatever its slot holds ---
        let limit = self.settings.thread_stall_us;
        let src = self.depth.name();
        match self.camera_beat.observe(now, self.depth.beats(), limit) {
            Some(true) => self.event(
                now,
                "thread_stalled",
                format_args!(
                    "camera thread ({src}) stuck for {} ms: depth counts as stale",
                    limit / 1000
                ),
            ),
            Some(false) => self.event(
                now,
                "thread_resumed",
                format_args!("camera thread ({src}) runs again"),
            ),
            None => {}
        }
        let link_beats = self.link.io_beats().filter(|_| snap.connected);
        match self.link_beat.observe(now, link_beats, limit) {
            Some(true) => self.event(
                now,
                "thread_stalled",
                format_args!(
                    "MAVLink link task stuck for {} ms: telemetry counts as stale, nothing reaches the autopilot (its own failsafe acts)",
                    limit / 1000
                ),
            ),
            Some(false) => self.event(now, "thread_resumed", format_args!("MAVLink link task runs again")),
            None => {}
        }
        let depth_age_us = self
            .input_received_us
            .map(|t| now.saturating_sub(t))
            .filter(|_| !self.camera_beat.stalled());

        // --- telemetry, handshake, anchor ---
        let tel = snap.telemetry;
        let telemetry_age_us = snap
            .telemetry_us
            .map(|t| now.saturating_sub(t))
            .filter(|_| !self.link_beat.stalled());
        let telemetry_fresh = telemetry_age_us
            .is_some_and(|a| a <= self.settings.safety.telemetry_stale_us)
            && tel.pos_ned.iter().all(|v| v.is_finite())
            && tel.yaw.is_finite();
        let at_goal = match self.anchor {
            Some(a) if telemetry_fresh => {
                // 3-D, the harness's and the paper's rule: a horizontal test let a vehicle
                // arriving high stop short of what the evaluation counts as reached.
                goal_distance(a.goal_ned, tel.pos_ned) <= self.settings.goal.tolerance_m
            }
            _ => false,
        };
        let autopilot_boot = self.autopilot_boot_ms(&snap);
        self.handshake.set_autopilot_boot(autopilot_boot);
        let step = self.handshake.step(now, &snap, at_goal);
        if step.may_navigate && self.anchor.is_none() && self.handshake.resumed() {
            if let Some(a) = self.resume_anchor.take() {
                self.anchor = Some(a);
                self.event(
                    now,
                    "navigation_resumed",
                    format_args!(
                        "control kept from a previous run: goal N{:.1} E{:.1} D{:.1}",
                        a.goal_ned[0], a.goal_ned[1], a.goal_ned[2]
                    ),
                );
            }
        }
        if step.may_navigate && self.anchor.is_none() && telemetry_fresh {
            let a = Anchor {
                home_ned: tel.pos_ned,
                goal_ned: goal_from(&self.settings.goal, tel.pos_ned, tel.yaw),
            };
            self.anchor = Some(a);
            self.event(
                now,
                "navigation_start",
                format_args!(
                    "home N{:.1} E{:.1} D{:.1}, goal N{:.1} E{:.1} D{:.1}",
                    a.home_ned[0],
                    a.home_ned[1],
                    a.home_ned[2],
                    a.goal_ned[0],
                    a.goal_ned[1],
                    a.goal_ned[2]
                ),
            );
        }
        // Before anchoring the goal moves with the vehicle (the policy still runs and
        // explains, so its output can be watched before it flies).
        let goal_ned = match self.anchor {
            Some(a) => a.goal_ned,
            None => goal_from(&self.settings.goal, tel.pos_ned, tel.yaw),
        };

        // --- policy and explanation ---
        self.state = state_features(&tel, goal_ned, &self.policy.meta().state_scale);
        self.policy
            .explain(&self.input, &self.state, &mut self.expl);
        // Height above the local origin (the take-off point) for a 2-action model's hold.
        let c = self.policy.command(&self.expl.action, -tel.pos_ned[2]);
        let command = [c.v_xy, c.v_z_up, c.yaw_rate];
        let explanation_finite = self.expl.head_features.iter().all(|v| v.is_finite())
            && self.expl.head_shap.iter().flatten().all(|v| v.is_finite());
        if let Some(lane) = &mut self.exact {
            lane.post(self.tick, &self.expl.head_features, &self.reference_head);
        }

        // --- safety ---
        // Height above the ground for the floor: the downward rangefinder when the link
        // has a fresh in-range reading, else height above the local origin.
        let height_m = snap
            .rangefinder
            .and_then(|r| r.height_m(now, self.settings.safety.telemetry_stale_us))
            .unwrap_or(-tel.pos_ned[2]);
        // Only a hold we fly counts towards escalation.
        if !step.may_navigate {
            self.supervisor.reset_hold();
        }
        let (setpoint, verdict) = self.supervisor.check(&SafetyInput {
            now_us: now,
            depth_age_us,
            telemetry_age_us,
            telemetry: &tel,
            home_ned: self.anchor.map(|a| a.home_ned),
            action: &self.expl.action,
            command,
            state: &self.state,
            explanation_finite,
            depth_min_m: self.depth_min_m,
            height_m,
        });
        if verdict.rule != Rule::Nominal {
            self.counters.overrides.fetch_add(1, Ordering::Relaxed);
        }

        // --- setpoint: fresh, encoded into our buffer, handed over once ---
        // Our `time_boot_ms`: the loop's clock in ms (as the GCS explainer stamps its own).
        let time_boot_ms = (now / 1000) as u32;
        if self.tick == 0 {
            // Ties the setpoints' time_boot_ms to this log's tick clock (for matching
            // what the autopilot received with the ticks that made it).
            let t = self.clock.now_us().saturating_sub(self.start_us);
            self.event(
                now,
                "clock_sync",
                format_args!("time_boot_ms={time_boot_ms} t_us={t}"),
            );
        }
        let out = if verdict.rule == Rule::FailsafeStop {
            // Stopped for good: silence, so the autopilot's own failsafe acts.
            None
        } else if step.may_navigate {
            Some(setpoint)
        } else if step.stream_zero {
            Some(Setpoint::HOLD)
        } else {
            None
        };
        let mut sent = false;
        if let Some(sp) = out {
            self.encoder.setpoint_body(
                sp.vx_fwd,
                0.0,
                sp.vz_down,
                sp.yaw_rate,
                time_boot_ms,
                &mut self.frame,
            );
            sent = self.link.try_send(&self.frame);
            if sent {
                self.counters.setpoints_sent.fetch_add(1, Ordering::Relaxed);
            } else {
                self.counters
                    .setpoints_refused
                    .fetch_add(1, Ordering::Relaxed);
            }
        }
        if let Some(cmd) = step.command {
            self.encoder
                .command_long(cmd.command, cmd.params, 0, &mut self.frame);
            let ok = self.link.try_send(&self.frame);
            self.event(
                now,
                "command",
                format_args!(
                    "{} ({})",
                    cmd.what,
                    if ok { "sent" } else { "link queue full" }
                ),
            );
        }
        // Messages the autopilot does not send on its own (ArduCopter: EXTENDED_SYS_STATE).
        let streams = self.streams.step(now, &snap);
        if let Some(cmd) = streams.command {
            self.encoder
                .command_long(cmd.command, cmd.params, 0, &mut self.frame);
            self.link.try_send(&self.frame);
        }
        match streams.event {
            Some(StreamEvent::Requested { name, hz, n }) => self.event(
                now,
                "stream_request",
                format_args!("asked the autopilot for {name} at {hz} Hz (request {n})"),
            ),
            Some(StreamEvent::Missing { name, n }) => self.event(
                now,
                "stream_missing",
                format_args!("the autopilot does not send {name} after {n} requests; still asking"),
            ),
            Some(StreamEvent::Arriving { name }) => {
                self.event(now, "stream_arriving", format_args!("{name} arriving"))
            }
            None => {}
        }
        // Escalation to land/return: hand the vehicle over through the handshake, which
        // repeats the request until the autopilot has switched and then stops all
        // commanding; the switch reads as ours (`failsafe_land` / `failsafe_rtl`, then
        // `done`), not as a pilot override.
        let mut mode = step.state;
        if verdict.escalated == Some(FailsafeAction::Stop) && self.handshake.stop_streaming() {
            mode = self.handshake.state();
            self.event(
                now,
                "failsafe_stop",
                format_args!(
                    "no more setpoints after {:.1} s of forced hold: the autopilot's offboard-loss failsafe takes over",
                    verdict.hold_ms / 1000.0
                ),
            );
        }
        if let Some(action @ (FailsafeAction::Land | FailsafeAction::Return)) = verdict.escalated {
            let (to, name, what) = match action {
                FailsafeAction::Land => (Handover::Land, "failsafe_land", "land"),
                _ => (Handover::Return, "failsafe_rtl", "return to launch"),
            };
            if let Some(cmd) = self.handshake.hand_over(now, to) {
                mode = self.handshake.state();
                self.encoder
                    .command_long(cmd.command, cmd.params, 0, &mut self.frame);
                let ok = self.link.try_send(&self.frame);
                self.event(
                    now,
                    name,
                    format_args!(
                        "{what} requested after {:.1} s of forced hold ({})",
                        verdict.hold_ms / 1000.0,
                        if ok { "sent" } else { "link queue full" }
                    ),
                );
            }
        }

        // --- explanation to the GCS ---
        compose_sentence(&verdict, &self.expl.text, &mut self.sentence);
        {
            let link = &self.link;
            self.gcs.tick(
                now,
                &self.sentence,
                self.expl.set,
                &self.expl.head_shap,
                &mut self.encoder,
                |f| link.try_send(f),
            );
        }

        if let Some(text) = self.notice {
            if snap.heartbeat.is_some() {
                self.encoder.statustext(
                    mavlink::dialects::common::MavSeverity::MAV_SEVERITY_WARNING,
                    text.as_bytes(),
                    0,
                    0,
                    &mut self.frame,
                );
                if self.link.try_send(&self.frame) {
                    self.notice = None;
                    self.event(now, "notice", format_args!("{text}"));
                }
            }
        }

        // --- engagement kept across restarts ---
        let status = match mode {
            "navigate" | "goal_hold" if self.anchor.is_some() => Some(Status::Engaged),
            "pilot_override" | "control_lost" | "disarmed" | "done" | "released"
            | "failsafe_land" | "failsafe_rtl" | "failsafe_stop" | "goal_handover" | "handover" => {
                Some(Status::Released)
            }
            _ => None,
        };
        if let (Some(st), Some(tx), Some(boot)) = (status, &self.engagement, autopilot_boot) {
            // Released is for good in this flight: never overwritten.
            if self.saved_status != Some(st) && self.saved_status != Some(Status::Released) {
                let a = self
                    .anchor
                    .map_or(([0.0; 3], [0.0; 3]), |a| (a.home_ned, a.goal_ned));
                if tx.post(Engagement {
                    status: st,
                    autopilot_boot_ms: boot,
                    home_ned: a.0,
                    goal_ned: a.1,
                }) {
                    self.saved_status = Some(st);
                }
            }
        }

        // --- transitions worth an event ---
        if mode != self.prev_mode {
            let prev = self.prev_mode;
            self.prev_mode = mode;
            let name = if mode == "pilot_override" {
                "pilot_override"
            } else {
                "mode"
            };
            self.event(now, name, format_args!("{prev} -> {mode}"));
            if matches!(mode, "wait_airborne" | "airborne_unknown") {
                let (_, why) = self.handshake.airborne(now, &snap);
                self.event(now, "engage_refused", format_args!("not engaging: {why}"));
            }
        }
        if verdict.rule != self.prev_rule {
            let prev = self.prev_rule;
            self.prev_rule = verdict.rule;
            let mut clause = heapless::String::<160>::new();
            let _ = verdict.describe(&mut clause);
            self.event(
                now,
                "safety",
                format_args!("{} -> {}: {}", prev.name(), verdict.rule.name(), clause),
            );
        }
        if snap.connected != self.prev_connected {
            self.prev_connected = snap.connected;
            let name = if snap.connected {
                "link_up"
            } else {
                "link_lost"
            };
            self.event(
                now,
                name,
                format_args!("reconnects {}", snap.counters.reconnects),
            );
        }
        let hb = snap
            .heartbeat
            .is_some_and(|h| now.saturating_sub(h.stamp_us) <= 3_000_000);
        if hb != self.prev_heartbeat {
            self.prev_heartbeat = hb;
            let name = if hb {
                "autopilot_seen"
            } else {
                "autopilot_lost"
            };
            self.event(
                now,
                name,
                format_args!("heartbeat {}", if hb { "fresh" } else { "older than 3 s" }),
            );
        }

        // --- timing ---
        let tick_us = self.clock.now_us().saturating_sub(t0).min(u32::MAX as u64) as u32;
        let overrun = tick_us as u64 > self.period_us;
        self.hist.record(tick_us);
        self.counters.ticks.fetch_add(1, Ordering::Relaxed);
        if info.missed > 0 {
            self.counters
                .missed_deadlines
                .fetch_add(info.missed, Ordering::Relaxed);
        }
        if overrun {
            self.counters.overruns.fetch_add(1, Ordering::Relaxed);
        }
        let overruns = self.counters.overruns.load(Ordering::Relaxed)
            + self.counters.missed_deadlines.load(Ordering::Relaxed);
        if overruns != self.overruns_logged
            && self
                .last_overrun_log_us
                .is_none_or(|t| now.saturating_sub(t) >= self.settings.overrun_log_interval_us)
        {
            self.overruns_logged = overruns;
            self.last_overrun_log_us = Some(now);
            let over = self.counters.overruns.load(Ordering::Relaxed);
            let missed = self.counters.missed_deadlines.load(Ordering::Relaxed);
            let period = self.period_us;
            let late = info.late_us();
            self.event(
                now,
                "overrun",
                format_args!(
                    "{over} ticks over the {period} us period and {missed} deadlines skipped so far (this tick {tick_us} us, released {late} us late)"
                ),
            );
        }

        // --- record ---
        let dec = self.settings.input_decimation as u64;
        let with_input = dec > 0 && self.tick % dec == 0;
        let tick_no = self.tick;
        let t_rel = now.saturating_sub(self.start_us);
        let ms = |a: Option<u64>| a.map_or(f32::INFINITY, |us| us as f32 / 1000.0);
        let anchor_goal = self.anchor.map_or([f32::NAN; 3], |a| a.goal_ned);
        if let Some(rec) = self.recorder.as_mut() {
            let (input, expl, state) = (&self.input, &self.expl, &self.state);
            let (frame_id, depth_min_m, depth_mean) =
                (self.input_frame_id, self.depth_min_m, self.depth_mean);
            let exact = self
                .exact
                .as_mut()
                .and_then(|l| l.take())
                .map(|r| (r.tick, r.values));
            rec.push_tick(|s| {
                s.tick = tick_no;
                s.t_us = t_rel;
                s.frame_id = frame_id;
                s.frame_age_ms = ms(depth_age_us);
                s.telemetry_age_ms = ms(telemetry_age_us);
                s.pos_ned = tel.pos_ned;
                s.vel_ned = tel.vel_ned;
                s.yaw = tel.yaw;
                s.goal_ned = anchor_goal;
                s.state = *state;
                s.depth_min_m = depth_min_m;
                s.depth_mean = depth_mean;
                s.has_input = with_input;
                if with_input {
                    s.depth_input.copy_from_slice(&input[..]);
                }
                s.action = expl.action;
                s.n_actions = expl.set.len();
                s.exact = exact;
                s.reference_action = expl.reference_action;
                s.head_features = expl.head_features;
                s.head_shap = expl.head_shap;
                s.shap_cam = expl.shap_cam;
                s.policy_text.clone_from(&expl.text);
                override_clause(&verdict, &mut s.override_text);
                s.command = out.unwrap_or(Setpoint::HOLD).as_array();
                s.sent = sent;
                s.safety = verdict.rule.name();
                s.mode = mode;
                s.tick_us = tick_us;
                s.overrun = overrun;
            });
        }
        if let Some(hb) = &self.heartbeat {
            hb.beat();
        }
        self.tick += 1;
        TickOutcome {
            sent,
            setpoint: out.unwrap_or(Setpoint::HOLD),
            verdict,
            mode,
            tick_us,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn goal_in_the_start_body_frame_follows_the_heading() {
        let g = GoalConfig {
            frame: GoalFrame::StartBody,
            position: [70.0, 0.0, 2.0],
            tolerance_m: 2.0,
        };
        let east = goal_from(&g, [1.0, 2.0, -3.0], std::f32::consts::FRAC_PI_2);
        assert!((east[0] - 1.0).abs() < 1e-4 && (east[1] - 72.0).abs() < 1e-4);
        assert_eq!(east[2], -5.0, "2 m up is 2 m less down");
        let g = GoalConfig {
            frame: GoalFrame::StartBody,
            position: [0.0, 10.0, 0.0],
            tolerance_m: 2.0,
        };
        let right_of_north = goal_from(&g, [0.0; 3], 0.0);
        assert!((right_of_north[1] - 10.0).abs() < 1e-5);
        let g = GoalConfig {
            frame: GoalFrame::StartNed,
            position: [5.0, -5.0, 1.0],
            tolerance_m: 2.0,
        };
        assert_eq!(goal_from(&g, [1.0, 1.0, -2.0], 1.0), [6.0, -4.0, -1.0]);
        let g = GoalConfig {
            frame: GoalFrame::Ned,
            position: [5.0, -5.0, 1.0],
            tolerance_m: 2.0,
        };
        assert_eq!(goal_from(&g, [1.0, 1.0, -2.0], 1.0), [5.0, -5.0, 1.0]);
    }

    #[test]
    fn a_heartbeat_counter_that_stops_is_a_stuck_thread() {
        let mut w = BeatWatch::default();
        let limit = 3_000_000;
        assert_eq!(w.observe(0, Some(1), limit), None);
        // Moving: fine, however long.
        for i in 1..100u64 {
            assert_eq!(w.observe(i * 100_000, Some(i + 1), limit), None);
        }
        // Stuck from 9.9 s: reported once, after the limit, then still stalled.
        let t = 9_900_000;
        assert_eq!(w.observe(t + limit, Some(100), limit), None);
        assert_eq!(w.observe(t + limit + 1, Some(100), limit), Some(true));
        assert!(w.stalled());
        assert_eq!(w.observe(t + limit + 2, Some(100), limit), None);
        assert!(w.still_for_us(t + limit + 2) > limit);
        // It moves again.
        assert_eq!(w.observe(t + limit + 3, Some(101), limit), Some(false));
        assert!(!w.stalled());
        // No counter (or the link is down): not judged.
        assert_eq!(w.observe(t + 20 * limit, None, limit), None);
        assert_eq!(w.observe(t + 21 * limit, Some(5), limit), None);
    }

    #[test]
    fn histogram_percentiles() {
        let mut h = TickHistogram::new();
        assert_eq!(h.percentile_us(50.0), 0);
        for us in 1..=1000u32 {
            h.record(us);
        }
        assert_eq!(h.count(), 1000);
        let p50 = h.percentile_us(50.0);
        assert!((500..=510).contains(&p50), "{p50}");
        let p99 = h.percentile_us(99.0);
        assert!((990..=1000).contains(&p99), "{p99}");
        h.record(1_000_000);
        assert_eq!(h.max_us(), 1_000_000);
        assert_eq!(h.percentile_us(100.0), 1_000_000);
    }
}
