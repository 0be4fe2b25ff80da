//! The safety supervisor: the last word on every setpoint before it is encoded.
//!
//! It overrides the policy, and says so: its [`SafetyVerdict`] names the rule that fired and
//! the measured value, and becomes part of the explanation ("holding: depth frame stale
//! (230 ms); policy: speed up, ...") on the GCS and in the flight record.
//!
//! Rules, first match wins:
//! 1. anything non-finite (policy output, state features, explanation, telemetry) → hold;
//! 2. no depth frame, or one older than `depth_stale` → hold;
//! 3. no telemetry, or older than `telemetry_stale` → hold;
//! 4. outside the geofence (radius and altitude band around home; the floor with a
//!    [`FLOOR_HOLD_MARGIN_M`] margin) → hold;
//! 5. clearance guard: the forward speed is held to what can still stop before the nearest
//!    depth, keeping `d_min` (guard = v·(t_lat + lag) + v²/2a + d_min, with the measured
//!    frame-to-setpoint latency, the autopilot's velocity-loop lag and its braking
//!    deceleration); nearest depth
//!    under `d_min` → no forward speed (turning and climbing stay allowed, so the policy can
//!    get itself out);
//! 6. clamp forward speed to `0..max_v_xy`, climb/descent and yaw rate to their limits;
//!    at or below `min_height_m` above the ground, or at or below the geofence's floor, no
//!    descent (climbing stays allowed).
//!
//! A forced hold (rules 1-4) that lasts `action_after` escalates to the configured action:
//! keep holding, or ask the autopilot to land / return. Escalation to land/return latches:
//! the supervisor never hands control back to the policy after asking for it.
//!
//! What the supervisor cannot do itself, the loop's structure does: a stalled loop sends
//! no setpoints at all (setpoints are made fresh in each tick and never re-sent), so the
//! autopilot's own offboard-loss failsafe takes over.
//!
//! Pure logic: no clock, no I/O, no allocation; the loop passes ages and the time in.

use xnav_policy::{StateVec, Telemetry, MAX_ACTIONS};

use serde::{Deserialize, Serialize};

/// What the supervisor asks the autopilot to do when a hold has lasted too long.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FailsafeAction {
    /// Keep streaming zero-velocity setpoints.
    Hold,
    /// Ask the autopilot to land (`MAV_CMD_NAV_LAND`) and stop commanding.
    Land,
    /// Ask the autopilot to return to launch (`MAV_CMD_NAV_RETURN_TO_LAUNCH`) and stop commanding.
    Return,
    /// Hand the vehicle back to the autopilot's own position hold (`handshake.hand_back`:
    /// LOITER, or BRAKE on ArduPilot), then stop sending setpoints for good; a hand-back the
    /// autopilot refuses escalates along `handshake.escalation`, then the setpoints stop and
    /// its own offboard-loss failsafe acts (PX4 `COM_OF_LOSS_T` / `COM_OBL_RC_ACT`;
    /// ArduPilot `GUID_TIMEOUT`).
    Stop,
}

/// Limits every setpoint is clamped to (physical units).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Limits {
    /// Largest forward speed (m/s); the smallest is 0.
    pub max_v_xy: f32,
    /// Largest climb rate (m/s up).
    pub max_climb: f32,
    /// Largest descent rate (m/s down).
    pub max_descent: f32,
    /// Largest yaw rate either way (rad/s).
    pub max_yaw_rate: f32,
    /// Lowest height above the ground (m) a descent may go on at; `None` = no floor.
    pub min_height_m: Option<f32>,
}

/// The geofence: a cylinder around home.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Geofence {
    /// Horizontal radius (m).
    pub radius_m: f32,
    /// Lowest altitude relative to home (m, up positive).
    pub min_rel_alt_m: f32,
    /// Highest altitude relative to home (m, up positive).
    pub max_rel_alt_m: f32,
}

/// Everything the supervisor is configured with (the daemon makes it from its config).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SafetyConfig {
    /// Setpoint envelope.
    pub limits: Limits,
    /// Depth older than this is stale (µs).
    pub depth_stale_us: u64,
    /// Telemetry older than this is stale (µs).
    pub telemetry_stale_us: u64,
    /// A forced hold lasting this long escalates (µs).
    pub action_after_us: u64,
    /// What escalation does.
    pub action: FailsafeAction,
    /// How long a failsafe hold may last (µs) before `hold_limit_action`; `None` = forever.
    pub hold_limit_us: Option<u64>,
    /// What ends a failsafe hold (`Stop`, `Land` or `Return`).
    pub hold_limit_action: FailsafeAction,
    /// The fence, when enabled.
    pub geofence: Option<Geofence>,
    /// The clearance guard, when enabled.
    pub clearance: Option<ClearanceGuard>,
}

/// The clearance guard's numbers: what it takes to stop.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClearanceGuard {
    /// Clearance kept at standstill (m): nothing nearer, ever.
    pub margin_m: f32,
    /// The autopilot's braking deceleration (m/s²).
    pub decel_m_s2: f32,
    /// From the depth frame's exposure to the autopilot acting on the setpoint (s).
    pub latency_s: f32,
    /// The autopilot's velocity-loop time constant (s): a loop that brakes in proportion
    /// to its speed error trails a falling command by about `lag_s` times its
    /// deceleration, and flies `v * lag_s` more after a zero command.
    pub lag_s: f32,
}

impl ClearanceGuard {
    /// Distance (m) an obstacle must be beyond to stop short of it, keeping `margin_m`,
    /// from `v` m/s: v·(t_lat + lag) + v²/(2a) + margin.
    pub fn guard_m(&self, v: f32) -> f32 {
        let v = v.max(0.0);
        v * (self.latency_s + self.lag_s) + v * v / (2.0 * self.decel_m_s2) + self.margin_m
    }

    /// The highest speed (m/s) whose guard distance is within `d` m (0 when `d` is within
    /// the margin or not a number).
    pub fn max_speed(&self, d: f32) -> f32 {
        self.speed_within(d - self.margin_m, self.latency_s + self.lag_s)
    }

    /// The forward speed (m/s) to command `d` m from an obstacle while flying `flying`
    /// m/s: what still stops, with the latency and the braking deceleration, within what is
    /// left after the velocity loop's lag has been flown out (`d - flying * lag_s`). With
    /// the loop's own time constant as `lag_s` the approach to the margin has no
    /// overshoot (both poles of the closed loop are real), where the cap from `d` alone
    /// lets a proportional loop trail it into the margin.
    pub fn cap(&self, d: f32, flying: f32) -> f32 {
        let s = d - self.margin_m - flying.max(0.0) * self.lag_s;
        self.speed_within(s, self.latency_s)
    }

    /// The speed that stops within `s` m after `t` s at constant speed, braking at the
    /// deceleration (0 when `s` is not positive or not a number).
    fn speed_within(&self, s: f32, t: f32) -> f32 {
        if s.is_nan() || s <= 0.0 {
            return 0.0;
        }
        let a = self.decel_m_s2;
        (a * (-t + (t * t + 2.0 * s / a).sqrt())).max(0.0)
    }
}

/// How far below the geofence's floor (m) the vehicle is outside the fence (a hold): above
/// that, at the floor, only the descent is removed ([`Rule::FenceFloor`]), so that a vehicle
/// flying on a floor at its start height is not held by its altitude controller's
/// centimetres of noise.
pub const FLOOR_HOLD_MARGIN_M: f32 = 1.0;

/// Which rule decided the setpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rule {
    /// The policy's command, unchanged.
    Nominal,
    /// The policy's command, clamped to the limits.
    Clamped,
    /// Forward speed removed: an obstacle is nearer than the minimum clearance.
    Clearance,
    /// Descent removed: at or below the minimum height above the ground.
    MinHeight,
    /// Descent removed: at or below the geofence's floor (`min_rel_alt_m` relative to
    /// home). The vehicle hovering on the floor, a few centimetres either side, flies on;
    /// only one [`FLOOR_HOLD_MARGIN_M`] below it is outside the fence (a hold).
    FenceFloor,
    /// Hold: a non-finite value somewhere in the tick.
    NonFinite,
    /// Hold: no depth frame, or a stale one.
    DepthStale,
    /// Hold: no telemetry, or stale telemetry.
    TelemetryStale,
    /// Hold: outside the geofence.
    Geofence,
    /// A hold lasted too long: holding for good (configured action `hold`).
    FailsafeHold,
    /// A hold lasted too long: landing requested.
    FailsafeLand,
    /// A hold lasted too long: return to launch requested.
    FailsafeReturn,
    /// A hold lasted too long: no more setpoints, the autopilot's own failsafe acts.
    FailsafeStop,
}

impl Rule {
    /// Stable name for the flight record's `safety` field and logs.
    pub fn name(self) -> &'static str {
        match self {
            Rule::Nominal => "nominal",
            Rule::Clamped => "clamped",
            Rule::Clearance => "clearance",
            Rule::MinHeight => "min_height",
            Rule::FenceFloor => "fence_floor",
            Rule::NonFinite => "non_finite",
            Rule::DepthStale => "depth_stale",
            Rule::TelemetryStale => "telemetry_stale",
            Rule::Geofence => "geofence",
            Rule::FailsafeHold => "failsafe_hold",
            Rule::FailsafeLand => "failsafe_land",
            Rule::FailsafeReturn => "failsafe_return",
            Rule::FailsafeStop => "failsafe_stop",
        }
    }

    /// Whether this rule replaces the policy's command by a zero-velocity hold.
    pub fn is_hold(self) -> bool {
        !matches!(
            self,
            Rule::Nominal | Rule::Clamped | Rule::Clearance | Rule::MinHeight | Rule::FenceFloor
        )
    }
}

/// Which input a non-finite value was found in (for the sentence).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NonFiniteIn {
    /// The policy's output.
    Action,
    /// The state features.
    State,
    /// The explanation (SHAP values, CNN features).
    Explanation,
    /// The telemetry.
    Telemetry,
}

/// The supervisor's decision for one tick, with what it measured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SafetyVerdict {
    /// The rule that decided.
    pub rule: Rule,
    /// The measured value the rule is about (age in ms, distance in m, ...; NaN if none).
    pub value: f32,
    /// The limit it was compared with (same unit; NaN if none).
    pub limit: f32,
    /// For [`Rule::NonFinite`]: where.
    pub non_finite: Option<NonFiniteIn>,
    /// For holds: how long the forced hold has lasted (ms).
    pub hold_ms: f32,
    /// For [`Rule::Clearance`] slowing rather than stopping: the speed allowed (m/s; NaN
    /// when the forward speed is removed altogether).
    pub capped_to: f32,
    /// The escalation that fired (`Land`/`Return` ask the autopilot; `Hold` keeps holding).
    pub escalated: Option<FailsafeAction>,
}

impl SafetyVerdict {
    fn new(rule: Rule, value: f32, limit: f32) -> Self {
        Self {
            rule,
            value,
            limit,
            non_finite: None,
            hold_ms: 0.0,
            capped_to: f32::NAN,
            escalated: None,
        }
    }

    /// Write the override as a clause ("holding: depth frame stale (230 ms)"); nothing for
    /// [`Rule::Nominal`]. Formatting into a `heapless::String` does not allocate.
    pub fn describe<W: core::fmt::Write>(&self, w: &mut W) -> core::fmt::Result {
        match self.rule {
            Rule::Nominal => Ok(()),
            Rule::Clamped => write!(w, "limited to the configured envelope"),
            Rule::Clearance if self.capped_to.is_finite() => write!(
                w,
                "slowing to {:.1} m/s: obstacle at {:.1} m, within the stopping distance {:.1} m",
                self.capped_to, self.value, self.limit
            ),
            Rule::Clearance => write!(
                w,
                "no forward speed: obstacle at {:.1} m (minimum {:.1} m)",
                self.value, self.limit
            ),
            Rule::FenceFloor => write!(
                w,
                "no descent: {:.1} m relative to home, at the fence floor ({:.1} m)",
                self.value, self.limit
            ),
            Rule::MinHeight => {
                if self.value.is_nan() {
                    write!(
                        w,
                        "no descent: height unknown (minimum {:.1} m)",
                        self.limit
                    )
                } else {
                    write!(
                        w,
                        "no descent: {:.1} m above the ground (minimum {:.1} m)",
                        self.value, self.limit
                    )
                }
            }
            Rule::NonFinite => {
                let what = match self.non_finite {
                    Some(NonFiniteIn::Action) => "policy output",
                    Some(NonFiniteIn::State) => "state features",
                    Some(NonFiniteIn::Explanation) => "explanation",
                    Some(NonFiniteIn::Telemetry) | None => "telemetry",
                };
                write!(w, "holding: non-finite value in the {what}")
            }
            Rule::DepthStale => {
                if self.value.is_finite() {
                    write!(w, "holding: depth frame stale ({:.0} ms)", self.value)
                } else {
                    write!(w, "holding: no depth frame yet")
                }
            }
            Rule::TelemetryStale => {
                if self.value.is_finite() {
                    write!(w, "holding: telemetry stale ({:.0} ms)", self.value)
                } else {
                    write!(w, "holding: no telemetry yet")
                }
            }
            Rule::Geofence => {
                if self.value.is_nan() {
                    write!(w, "holding: outside the geofence")
                } else {
                    write!(
                        w,
                        "holding: outside the geofence ({:.1} m, limit {:.1} m)",
                        self.value, self.limit
                    )
                }
            }
            Rule::FailsafeHold => write!(
                w,
                "holding for good: forced hold for {:.1} s",
                self.hold_ms / 1000.0
            ),
            Rule::FailsafeLand => {
                write!(w, "landing: forced hold for {:.1} s", self.hold_ms / 1000.0)
            }
            Rule::FailsafeReturn => write!(
                w,
                "returning to launch: forced hold for {:.1} s",
                self.hold_ms / 1000.0
            ),
            Rule::FailsafeStop => write!(
                w,
                "stopped: forced hold for {:.1} s, the autopilot's failsafe is in charge",
                self.hold_ms / 1000.0
            ),
        }
    }
}

/// Separator between the supervisor's clause and the policy's sentence in a composed
/// explanation (the flight log's, so that readers of older logs can split it).
pub use xnav_proto::record::POLICY_MARKER;

/// Capacity of the supervisor's clause (longer is cut: it is a display string).
pub const CLAUSE_CAP: usize = 160;

/// Capacity of a composed sentence (override clause + policy sentence).
pub const SENTENCE_CAP: usize = 512;

/// The sentence shown and recorded: the policy's own when nothing overrode it, else
/// `"<override clause>; policy: <policy sentence>"`. Cut at the capacity (on a char
/// boundary), never an error.
pub fn compose_sentence(
    verdict: &SafetyVerdict,
    policy_text: &str,
    out: &mut heapless::String<SENTENCE_CAP>,
) {
    out.clear();
    let mut clause = heapless::String::<CLAUSE_CAP>::new();
    if !override_clause(verdict, &mut clause) {
        push_cut(out, policy_text);
        return;
    }
    push_cut(out, &clause);
    push_cut(out, POLICY_MARKER);
    push_cut(out, policy_text);
}

/// The supervisor's clause of `verdict` into `out` (cleared first); `false`, leaving it
/// empty, when nothing overrode the policy. The flight log records it beside the policy's
/// own sentence.
pub fn override_clause(verdict: &SafetyVerdict, out: &mut heapless::String<CLAUSE_CAP>) -> bool {
    out.clear();
    if verdict.rule == Rule::Nominal {
        return false;
    }
    // A clause longer than its buffer is cut: fine, it is a display string.
    let _ = verdict.describe(out);
    true
}

fn push_cut<const N: usize>(out: &mut heapless::String<N>, s: &str) {
    let room = N - out.len();
    if s.len() <= room {
        let _ = out.push_str(s);
    } else {
        let mut end = room;
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        let _ = out.push_str(&s[..end]);
    }
}

/// What the supervisor is shown each tick.
#[derive(Clone, Copy, Debug)]
pub struct SafetyInput<'a> {
    /// Now (µs, the daemon clock).
    pub now_us: u64,
    /// Age of the depth frame used (µs); `None` if there never was one.
    pub depth_age_us: Option<u64>,
    /// Age of the telemetry (µs); `None` if there never was any.
    pub telemetry_age_us: Option<u64>,
    /// The telemetry.
    pub telemetry: &'a Telemetry,
    /// Home (NED, m): where navigation started; `None` before (no fence yet).
    pub home_ned: Option<[f32; 3]>,
    /// The policy's output (tanh units), checked for finiteness.
    pub action: &'a [f32; MAX_ACTIONS],
    /// The policy's command in physical units: forward m/s, up m/s, yaw rate rad/s (the
    /// up speed from the height hold for a 2-action model).
    pub command: [f32; 3],
    /// The state features fed to the network.
    pub state: &'a StateVec,
    /// Whether every value of the explanation (head features, head SHAP) is finite.
    pub explanation_finite: bool,
    /// Nearest valid depth in the frame (m; infinity if none).
    pub depth_min_m: f32,
    /// Nearest valid depth in the flight path ahead, the frame's central third (m;
    /// infinity if none): what the vehicle must be able to stop before.
    pub depth_ahead_m: f32,
    /// Height above the ground (m) for the minimum-height floor: the downward
    /// rangefinder's when there is one, else height above the local origin; NaN if
    /// unknown (then no descent at all while the floor is on: it cannot be checked).
    pub height_m: f32,
}

/// The setpoint the supervisor allows, in the encoder's body NED terms.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Setpoint {
    /// Forward speed (m/s).
    pub vx_fwd: f32,
    /// Down speed (m/s; the policy's "up" negated).
    pub vz_down: f32,
    /// Yaw rate (rad/s, positive = turn right).
    pub yaw_rate: f32,
}

impl Setpoint {
    /// Zero velocity, zero yaw rate.
    pub const HOLD: Setpoint = Setpoint {
        vx_fwd: 0.0,
        vz_down: 0.0,
        yaw_rate: 0.0,
    };

    /// As recorded: `[v_forward, v_down, yaw_rate]`.
    pub fn as_array(&self) -> [f32; 3] {
        [self.vx_fwd, self.vz_down, self.yaw_rate]
    }
}

/// Relative slack before a clamp counts as an override worth reporting (a model whose
/// range is the limit, e.g. ±1.0472 rad/s against 60 deg/s, saturates just above it).
const CLAMP_REPORT_SLACK: f32 = 1e-3;

/// The supervisor: the rules above plus the state they need (how long a hold has lasted,
/// whether escalation latched).
#[derive(Clone, Debug)]
pub struct Supervisor {
    cfg: SafetyConfig,
    hold_since_us: Option<u64>,
    latched: Option<SafetyVerdict>,
}

impl Supervisor {
    /// A supervisor with no hold in progress.
    pub fn new(cfg: SafetyConfig) -> Self {
        Self {
            cfg,
            hold_since_us: None,
            latched: None,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &SafetyConfig {
        &self.cfg
    }

    /// Whether escalation to land/return has latched (the policy never flies again).
    pub fn latched(&self) -> bool {
        self.latched.is_some()
    }

    /// Forget a hold in progress (not a latched escalation): called while the daemon does
    /// not command the vehicle, so that only a hold it flies counts towards escalation.
    pub fn reset_hold(&mut self) {
        if self.latched.is_none() {
            self.hold_since_us = None;
        }
    }

    /// Decide this tick's setpoint.
    pub fn check(&mut self, input: &SafetyInput<'_>) -> (Setpoint, SafetyVerdict) {
        if let Some(mut v) = self.latched {
            if let Some(since) = self.hold_since_us {
                v.hold_ms = input.now_us.saturating_sub(since) as f32 / 1000.0;
            }
            return (Setpoint::HOLD, v);
        }
        match self.hold_rule(input) {
            Some(mut v) => {
                let since = *self.hold_since_us.get_or_insert(input.now_us);
                let held = input.now_us.saturating_sub(since);
                v.hold_ms = held as f32 / 1000.0;
                if held >= self.cfg.action_after_us {
                    // A failsafe hold has a limit of its own, then its own action.
                    let limit = self
                        .cfg
                        .hold_limit_us
                        .map(|l| self.cfg.action_after_us.saturating_add(l));
                    let action = match self.cfg.action {
                        FailsafeAction::Hold if limit.is_some_and(|l| held >= l) => {
                            self.cfg.hold_limit_action
                        }
                        a => a,
                    };
                    v.escalated = Some(action);
                    v.rule = match action {
                        FailsafeAction::Hold => Rule::FailsafeHold,
                        FailsafeAction::Land => Rule::FailsafeLand,
                        FailsafeAction::Return => Rule::FailsafeReturn,
                        FailsafeAction::Stop => Rule::FailsafeStop,
                    };
                    if action != FailsafeAction::Hold {
                        self.latched = Some(v);
                    }
                }
                (Setpoint::HOLD, v)
            }
            None => {
                self.hold_since_us = None;
                self.shape(input)
            }
        }
    }

    /// Rules 1-4: a reason to hold, if any.
    fn hold_rule(&self, i: &SafetyInput<'_>) -> Option<SafetyVerdict> {
        let finite = |xs: &[f32]| xs.iter().all(|x| x.is_finite());
        let t = i.telemetry;
        let nf = if !finite(i.action) || !finite(&i.command) {
            Some(NonFiniteIn::Action)
        } else if !finite(i.state) {
            Some(NonFiniteIn::State)
        } else if !i.explanation_finite {
            Some(NonFiniteIn::Explanation)
        } else if !(finite(&t.pos_ned)
            && finite(&t.vel_ned)
            && t.yaw.is_finite()
            && t.yaw_rate.is_finite())
        {
            Some(NonFiniteIn::Telemetry)
        } else {
            None
        };
        if let Some(w) = nf {
            let mut v = SafetyVerdict::new(Rule::NonFinite, f32::NAN, f32::NAN);
            v.non_finite = Some(w);
            return Some(v);
        }
        let ms = |us: u64| us as f32 / 1000.0;
        match i.depth_age_us {
            None => {
                return Some(SafetyVerdict::new(
                    Rule::DepthStale,
                    f32::INFINITY,
                    f32::NAN,
                ))
            }
            Some(a) if a > self.cfg.depth_stale_us => {
                return Some(SafetyVerdict::new(
                    Rule::DepthStale,
                    ms(a),
                    ms(self.cfg.depth_stale_us),
                ))
            }
            _ => {}
        }
        match i.telemetry_age_us {
            None => {
                return Some(SafetyVerdict::new(
                    Rule::TelemetryStale,
                    f32::INFINITY,
                    f32::NAN,
                ))
            }
            Some(a) if a > self.cfg.telemetry_stale_us => {
                return Some(SafetyVerdict::new(
                    Rule::TelemetryStale,
                    ms(a),
                    ms(self.cfg.telemetry_stale_us),
                ))
            }
            _ => {}
        }
        if let (Some(g), Some(home)) = (self.cfg.geofence, i.home_ned) {
            let dn = t.pos_ned[0] - home[0];
            let de = t.pos_ned[1] - home[1];
            let r = (dn * dn + de * de).sqrt();
            if r > g.radius_m {
                return Some(SafetyVerdict::new(Rule::Geofence, r, g.radius_m));
            }
            let rel_alt = home[2] - t.pos_ned[2];
            if rel_alt > g.max_rel_alt_m {
                return Some(SafetyVerdict::new(Rule::Geofence, rel_alt, g.max_rel_alt_m));
            }
            // At the floor the descent is removed (rule 5); only well below it is outside.
            if rel_alt < g.min_rel_alt_m - FLOOR_HOLD_MARGIN_M {
                return Some(SafetyVerdict::new(Rule::Geofence, rel_alt, g.min_rel_alt_m));
            }
        }
        None
    }

    /// Rules 5-6 on a command that may fly.
    fn shape(&self, i: &SafetyInput<'_>) -> (Setpoint, SafetyVerdict) {
        let l = &self.cfg.limits;
        let [fwd, up, yaw] = i.command;
        let mut v = SafetyVerdict::new(Rule::Nominal, f32::NAN, f32::NAN);
        let fwd_c = fwd.clamp(0.0, l.max_v_xy);
        let mut up_c = up.clamp(-l.max_descent, l.max_climb);
        let yaw_c = yaw.clamp(-l.max_yaw_rate, l.max_yaw_rate);
        let beyond =
            |x: f32, c: f32, scale: f32| (x - c).abs() > CLAMP_REPORT_SLACK * scale.max(1.0);
        if beyond(fwd, fwd_c, l.max_v_xy)
            || beyond(up, up_c, l.max_climb.max(l.max_descent))
            || beyond(yaw, yaw_c, l.max_yaw_rate)
        {
            v = SafetyVerdict::new(Rule::Clamped, f32::NAN, f32::NAN);
        }
        if let Some(h0) = l.min_height_m {
            // Unknown (NaN) height is not "high enough".
            if up_c < 0.0 && (i.height_m.is_nan() || i.height_m <= h0) {
                up_c = 0.0;
                v = SafetyVerdict::new(Rule::MinHeight, i.height_m, h0);
            }
        }
        if let (Some(g), Some(home)) = (self.cfg.geofence, i.home_ned) {
            let rel_alt = home[2] - i.telemetry.pos_ned[2];
            if up_c < 0.0 && (rel_alt.is_nan() || rel_alt <= g.min_rel_alt_m) {
                up_c = 0.0;
                v = SafetyVerdict::new(Rule::FenceFloor, rel_alt, g.min_rel_alt_m);
            }
        }
        let mut sp = Setpoint {
            vx_fwd: fwd_c,
            vz_down: -up_c,
            yaw_rate: yaw_c,
        };
        if let Some(g) = self.cfg.clearance {
            let d = i.depth_min_m;
            // NaN depth_min is not "clear": treat it like an obstacle at unknown range.
            if d.is_nan() || d < g.margin_m {
                sp.vx_fwd = 0.0;
                v = SafetyVerdict::new(Rule::Clearance, d, g.margin_m);
            } else {
                // The stopping distance is judged against what lies ahead (the frame's
                // central third); the whole frame's nearest decides the margin only, as
                // the ground passes underneath.
                let d = if i.depth_ahead_m.is_nan() {
                    d
                } else {
                    i.depth_ahead_m.max(d)
                };
                // Stopping starts from the speed flown now, or the one commanded if higher.
                let [vn, ve, _] = i.telemetry.vel_ned;
                let flying = (vn * vn + ve * ve).sqrt();
                let need = g.guard_m(flying.max(sp.vx_fwd));
                if d < need {
                    let cap = g.cap(d, flying);
                    if sp.vx_fwd > cap {
                        sp.vx_fwd = cap;
                        v = SafetyVerdict::new(Rule::Clearance, d, need);
                        v.capped_to = cap;
                    }
                }
            }
        }
        (sp, v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Distance to a wall at which a vehicle stops, flying at it at 4 m/s under the guard:
    /// 30 Hz ticks (the camera's rate), each command acted on one tick later, and a
    /// velocity loop that brakes in proportion to its error (1.8/s, PX4's
    /// `MPC_XY_VEL_P_ACC`), at most at 3 m/s².
    fn closest_approach(lag_s: f32) -> f32 {
        let g = ClearanceGuard {
            margin_m: 1.0,
            decel_m_s2: 2.5,
            latency_s: 0.15,
            lag_s,
        };
        let (mut x, mut v, dt) = (20.0f32, 4.0f32, 0.001f32);
        let (mut closest, mut pending, mut cmd) = (x, 4.0f32, 4.0f32);
        for step in 0..20_000 {
            if step % 33 == 0 {
                cmd = pending;
                pending = if x < g.guard_m(v.max(4.0)) {
                    g.cap(x, v).min(4.0)
                } else {
                    4.0
                };
            }
            v += (1.8 * (cmd - v)).clamp(-3.0, 3.0) * dt;
            x -= v * dt;
            closest = closest.min(x);
        }
        closest
    }

    #[test]
    fn the_guard_allows_for_the_velocity_loops_lag() {
        // Settles at the margin (the clearance kept) without passing it.
        let with = closest_approach(1.0 / 1.8);
        assert!(
            with > 0.995,
            "stopped {with:.4} m from the wall, margin 1 m"
        );
        assert!(
            with < 1.2,
            "stopped {with:.3} m from the wall: needlessly far"
        );
        // The cap from the distance alone lets the loop trail it into the wall (-0.34 m).
        let without = closest_approach(0.0);
        assert!(without < 0.5, "without the lag: {without:.3} m");
    }

    #[test]
    fn guard_distance_and_max_speed_agree() {
        let g = ClearanceGuard {
            margin_m: 1.0,
            decel_m_s2: 2.5,
            latency_s: 0.15,
            lag_s: 0.56,
        };
        // 4 m/s: 4 * 0.71 + 16 / 5 + 1 = 7.04 m.
        assert!((g.guard_m(4.0) - 7.04).abs() < 1e-4);
        for v in [0.5f32, 1.0, 2.0, 4.0, 8.0] {
            assert!((g.max_speed(g.guard_m(v)) - v).abs() < 1e-3, "{v} m/s");
            // Flying at the cap's own speed at its guard distance: the cap is that speed.
            assert!((g.cap(g.guard_m(v), v) - v).abs() < 1e-3, "{v} m/s");
        }
        assert_eq!(g.cap(1.0, 0.0), 0.0);
        assert_eq!(g.cap(f32::NAN, 1.0), 0.0);
        assert_eq!(g.max_speed(0.5), 0.0);
    }

    #[test]
    fn composed_sentence_keeps_the_policy_sentence_after_the_marker() {
        let mut out = heapless::String::<SENTENCE_CAP>::new();
        let v = SafetyVerdict::new(Rule::Nominal, f32::NAN, f32::NAN);
        compose_sentence(&v, "speed up, hold altitude, turn right", &mut out);
        assert_eq!(out.as_str(), "speed up, hold altitude, turn right");
        let v = SafetyVerdict::new(Rule::DepthStale, 230.0, 100.0);
        compose_sentence(&v, "speed up", &mut out);
        assert_eq!(
            out.as_str(),
            "holding: depth frame stale (230 ms); policy: speed up"
        );
        // Too long is cut on a char boundary, not a panic.
        let long = "é".repeat(400);
        compose_sentence(&v, &long, &mut out);
        assert!(out.len() <= SENTENCE_CAP);
    }
}
