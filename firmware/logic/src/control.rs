//! The control loop: one thread, a tick per new depth frame (or on absolute deadlines),
//! and per tick the stages of `tick`: inputs → depth → engage → policy + explanation +
//! safety → setpoint to the link writer → escalation → explanation to the GCS →
//! engagement → events → timing → snapshot to the recorder.
//!
//! Everything the tick touches is allocated in [`ControlLoop::new`]: the network input,
//! the explanation, the outgoing frame, the sentence, the recorder's snapshot pool. The
//! tick takes the newest depth frame and vehicle snapshot without waiting, holds no lock
//! across its work, does no I/O of its own (no logging either: its events go to the
//! recorder thread, which logs them) and allocates nothing — `xnavd/tests/zero_alloc.rs` proves
//! it with a counting allocator over 10 000 ticks.
//!
//! It lives in the crate that cannot reach I/O: the daemon hands it its clock, camera,
//! flight link and the sinks for records, exact explanations and the engagement as the
//! traits of [`crate::ports`], so the whole tick runs the same under a mock clock and fakes.
//!
//! A setpoint is computed fresh in each tick from that tick's inputs and handed to the
//! writer once; nothing ever re-sends it. If the loop stalls, setpoints stop and the
//! autopilot's own offboard-loss failsafe takes over.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use xnav_policy::{DepthImage, Explanation, Policy, StateVec, DEPTH_LEN};

use crate::camera::{Watchdog, WatchdogHandle};
use crate::engagement::{Engagement, Status};
use crate::gcs::Gcs;
use crate::handback::HandBackShare;
use crate::handshake::Handshake;
use crate::ports::{
    Clock, DepthSource, EngagementSink, ExactShapley, FlightLink, LoopHeartbeat, TickSink,
};
use crate::safety::{Rule, SafetyConfig, SafetyVerdict, Setpoint, Supervisor, SENTENCE_CAP};
use crate::streams::StreamRequests;
use crate::ticker::{FrameTicker, TickCause, Ticker};
use crate::vehicle::VehicleSnapshot;
use xnav_proto::mav::{Encoder, OutFrame};

mod snapshot;
mod tick;

pub use snapshot::TickSnapshot;

/// How the goal's coordinates are meant.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GoalFrame {
    /// `[forward, right, up]` metres from where navigation starts, along the heading there
    /// (the paper's "goal 70 m away at a bearing").
    StartBody,
    /// `[north, east, down]` metres offset from where navigation starts.
    StartNed,
    /// `[north, east, down]` in the autopilot's local NED frame.
    Ned,
}

/// `[goal]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GoalConfig {
    /// `start_body`, `start_ned` or `ned` (see [`GoalFrame`]).
    pub frame: GoalFrame,
    /// The three coordinates in that frame (m).
    pub position: [f32; 3],
    /// The goal counts as reached within this straight-line (3-D) distance (m; paper: 2),
    /// the same rule as the harness's `success_radius_m`.
    pub tolerance_m: f32,
}

impl Default for GoalConfig {
    fn default() -> Self {
        Self {
            frame: GoalFrame::StartBody,
            position: [70.0, 0.0, 0.0],
            tolerance_m: 2.0,
        }
    }
}

/// The loop's settings, taken from the daemon's configuration at start-up.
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
    pub verdict: SafetyVerdict,
    /// The handshake state after this tick.
    pub mode: &'static str,
    /// The tick's work time (µs).
    pub tick_us: u32,
}

/// What a control loop is made of, handed over once to [`ControlLoop::new`]: its settings,
/// the ports it drives (clock, camera, link) and the parts it owns.
pub struct LoopParts<C: Clock, D: DepthSource, L: FlightLink> {
    /// Rates, limits and the safety rules.
    pub settings: LoopSettings,
    /// The time source every tick reads.
    pub clock: C,
    /// The depth frames.
    pub depth: D,
    /// The autopilot link.
    pub link: L,
    /// The actor network and its explanation.
    pub policy: Policy,
    /// Frames the loop stamps and sends itself.
    pub encoder: Encoder,
    /// The mode handshake with the autopilot.
    pub handshake: Handshake,
    /// The ground station's explanations.
    pub gcs: Gcs,
    /// Where each tick's record goes (the flight recorder), if anywhere.
    pub recorder: Option<Box<dyn TickSink>>,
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
    recorder: Option<Box<dyn TickSink>>,
    heartbeat: Option<Arc<LoopHeartbeat>>,
    counters: Arc<LoopCounters>,
    hist: TickHistogram,

    period_us: u64,
    start_us: u64,
    depth_max_m: f32,
    input: Box<DepthImage>,
    /// Where the age of the frame in `input` counts from ([`FrameBuf::age_origin_us`]:
    /// its exposure where the backend gives it, else its receipt).
    input_received_us: Option<u64>,
    input_frame_id: u32,
    depth_min_m: f32,
    /// Nearest depth in the frame's central third (the flight path ahead).
    depth_ahead_m: f32,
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
    exact: Option<Box<dyn ExactShapley>>,
    /// The head inputs of the DeepSHAP reference: the "absent" values of exact Shapley.
    reference_head: [f32; xnav_policy::HEAD_INPUTS],
    /// Where engagement changes go to be kept across a restart ([`crate::engagement`]).
    engagement: Option<Box<dyn EngagementSink>>,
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
    /// Where the exit path reads what there is to hand back.
    hand_back: Option<Arc<HandBackShare>>,
    /// See [`ControlLoop::set_model_hash`].
    model_hash: u64,
}

impl<C: Clock, D: DepthSource, L: FlightLink> ControlLoop<C, D, L> {
    /// Assemble the loop; allocates everything the ticks will use.
    pub fn new(parts: LoopParts<C, D, L>) -> Self {
        let LoopParts {
            settings,
            clock,
            depth,
            link,
            policy,
            encoder,
            handshake,
            gcs,
            recorder,
        } = parts;
        let now = clock.now_us();
        let period_us = (1e6 / settings.rate_hz as f64).round().max(1.0) as u64;
        let depth_max_m = policy.meta().depth_max_m;
        Self {
            supervisor: Supervisor::new(settings.safety),
            watchdog: Watchdog::new(settings.watchdog_us, now),
            streams: StreamRequests::new(
                handshake.config().request_messages,
                handshake.config().heartbeat_timeout_us(),
            ),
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
            depth_ahead_m: f32::INFINITY,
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
            hand_back: None,
            model_hash: 0,
        }
    }

    /// Publish after every tick what a stopping daemon must hand back (see
    /// [`crate::handback`]).
    pub fn set_hand_back_share(&mut self, share: Arc<HandBackShare>) {
        self.hand_back = Some(share);
    }

    /// Tell the GCS `text` once (STATUSTEXT, severity WARNING) when the autopilot is first
    /// heard, and record it as a `notice` event: e.g. that the flight log is off.
    pub fn set_notice(&mut self, text: &'static str) {
        self.notice = Some(text);
    }

    /// The hash of the model this loop flies (the first 8 bytes of its file's SHA-256),
    /// written into the engagement record; a record of another model is never resumed.
    pub fn set_model_hash(&mut self, hash: u64) {
        self.model_hash = hash;
        self.handshake.set_model_hash(hash);
    }

    /// Keep the engagement across restarts: changes are posted to `tx`; `prior` is what a
    /// previous run left for this companion boot (see [`Handshake::set_prior`]);
    /// `uptime_offset_us` is the companion's uptime minus this loop's clock (µs), so that
    /// the autopilot's `time_boot_ms` gives its boot instant on a clock that outlives us.
    pub fn set_engagement(
        &mut self,
        tx: Option<impl EngagementSink + 'static>,
        prior: Option<Engagement>,
        uptime_offset_us: i64,
    ) {
        self.engagement = tx.map(|t| Box::new(t) as Box<dyn EngagementSink>);
        self.uptime_offset_us = uptime_offset_us;
        self.resume_anchor = prior.map(|p| Anchor {
            home_ned: p.home_ned,
            goal_ned: p.goal_ned,
        });
        // The record is the previous run's, about a flight the handshake has yet to judge:
        // this run writes its own (for this autopilot boot) whatever it says.
        self.saved_status = None;
        self.handshake.set_prior(prior);
    }

    /// The autopilot's boot instant on the companion's uptime clock (ms), from the last
    /// LOCAL_POSITION_NED's `time_boot_ms`.
    fn autopilot_boot_ms(&self, snap: &VehicleSnapshot) -> Option<i64> {
        snap.position_us.map(|t| {
            (self.uptime_offset_us + t as i64) / 1000 - i64::from(snap.autopilot_time_boot_ms)
        })
    }

    /// Explain ticks exactly on the worker behind `lane` (the daemon's exact lane).
    pub fn set_exact_lane(&mut self, lane: impl ExactShapley + 'static) {
        self.reference_head = self.policy.reference_head_features();
        self.exact = Some(Box::new(lane));
    }

    /// Beat `hb` after every tick (the daemon's systemd watchdog feeder watches it).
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
