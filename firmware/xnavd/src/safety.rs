//! The safety supervisor: the last word on every setpoint before it is encoded.
//!
//! It overrides the policy, and says so: its [`Verdict`] names the rule that fired and
//! the measured value, and becomes part of the explanation ("holding: depth frame stale
//! (230 ms); policy: speed up, ...") on the GCS and in the flight record.
//!
//! Rules, first match wins:
//! 1. anything non-finite (policy output, state features, explanation, telemetry) → hold;
//! 2. no depth frame, or one older than `depth_stale` → hold;
//! 3. no telemetry, or older than `telemetry_stale` → hold;
//! 4. outside the geofence (radius and altitude band around home) → hold;
//! 5. clearance guard: nearest depth under `d_min` → no forward speed (turning and climbing
//!    stay allowed, so the policy can get itself out);
//! 6. clamp forward speed to `0..max_v_xy`, climb/descent and yaw rate to their limits;
//!    at or below `min_height_m` above the ground, no descent (climbing stays allowed).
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

use crate::config::{Config, FailsafeAction};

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

/// Everything the supervisor is configured with (from [`Config`]).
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
    /// Minimum clearance (m), when the guard is enabled.
    pub clearance_m: Option<f32>,
}

impl SafetyConfig {
    /// The supervisor's part of the daemon configuration.
    pub fn from_config(cfg: &Config) -> Self {
        Self {
            limits: Limits {
                max_v_xy: cfg.limits.max_v_xy,
                max_climb: cfg.limits.max_climb,
                max_descent: cfg.limits.max_descent,
                max_yaw_rate: cfg.limits.max_yaw_rate_deg_s.to_radians(),
                min_height_m: (cfg.limits.min_height_m > 0.0).then_some(cfg.limits.min_height_m),
            },
            depth_stale_us: cfg.failsafe.depth_stale_ms as u64 * 1000,
            telemetry_stale_us: cfg.failsafe.telemetry_stale_ms as u64 * 1000,
            action_after_us: (cfg.failsafe.action_after_s as f64 * 1e6) as u64,
            action: cfg.failsafe.action,
            hold_limit_us: (cfg.failsafe.hold_limit_s > 0.0)
                .then_some((cfg.failsafe.hold_limit_s as f64 * 1e6) as u64),
            hold_limit_action: cfg.failsafe.hold_limit_action,
            geofence: cfg.geofence.enabled.then_some(Geofence {
                radius_m: cfg.geofence.radius_m,
                min_rel_alt_m: cfg.geofence.min_rel_alt_m,
                max_rel_alt_m: cfg.geofence.max_rel_alt_m,
            }),
            clearance_m: cfg.clearance.enabled.then_some(cfg.clearance.d_min_m),
        }
    }
}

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
            Rule::Nominal | Rule::Clamped | Rule::Clearance | Rule::MinHeight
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
pub struct Verdict {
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
    /// The escalation that fired (`Land`/`Return` ask the autopilot; `Hold` keeps holding).
    pub escalated: Option<FailsafeAction>,
}

impl Verdict {
    fn new(rule: Rule, value: f32, limit: f32) -> Self {
        Self {
            rule,
            value,
            limit,
            non_finite: None,
            hold_ms: 0.0,
            escalated: None,
        }
    }

    /// Write the override as a clause ("holding: depth frame stale (230 ms)"); nothing for
    /// [`Rule::Nominal`]. Formatting into a `heapless::String` does not allocate.
    pub fn describe<W: core::fmt::Write>(&self, w: &mut W) -> core::fmt::Result {
        match self.rule {
            Rule::Nominal => Ok(()),
            Rule::Clamped => write!(w, "limited to the configured envelope"),
            Rule::Clearance => write!(
                w,
                "no forward speed: obstacle at {:.1} m (minimum {:.1} m)",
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
    verdict: &Verdict,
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
pub fn override_clause(verdict: &Verdict, out: &mut heapless::String<CLAUSE_CAP>) -> bool {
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
    latched: Option<Verdict>,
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
    pub fn check(&mut self, input: &SafetyInput<'_>) -> (Setpoint, Verdict) {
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
    fn hold_rule(&self, i: &SafetyInput<'_>) -> Option<Verdict> {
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
            let mut v = Verdict::new(Rule::NonFinite, f32::NAN, f32::NAN);
            v.non_finite = Some(w);
            return Some(v);
        }
        let ms = |us: u64| us as f32 / 1000.0;
        match i.depth_age_us {
            None => return Some(Verdict::new(Rule::DepthStale, f32::INFINITY, f32::NAN)),
            Some(a) if a > self.cfg.depth_stale_us => {
                return Some(Verdict::new(
                    Rule::DepthStale,
                    ms(a),
                    ms(self.cfg.depth_stale_us),
                ))
            }
            _ => {}
        }
        match i.telemetry_age_us {
            None => return Some(Verdict::new(Rule::TelemetryStale, f32::INFINITY, f32::NAN)),
            Some(a) if a > self.cfg.telemetry_stale_us => {
                return Some(Verdict::new(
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
                return Some(Verdict::new(Rule::Geofence, r, g.radius_m));
            }
            let rel_alt = home[2] - t.pos_ned[2];
            if rel_alt > g.max_rel_alt_m {
                return Some(Verdict::new(Rule::Geofence, rel_alt, g.max_rel_alt_m));
            }
            if rel_alt < g.min_rel_alt_m {
                return Some(Verdict::new(Rule::Geofence, rel_alt, g.min_rel_alt_m));
            }
        }
        None
    }

    /// Rules 5-6 on a command that may fly.
    fn shape(&self, i: &SafetyInput<'_>) -> (Setpoint, Verdict) {
        let l = &self.cfg.limits;
        let [fwd, up, yaw] = i.command;
        let mut v = Verdict::new(Rule::Nominal, f32::NAN, f32::NAN);
        let fwd_c = fwd.clamp(0.0, l.max_v_xy);
        let mut up_c = up.clamp(-l.max_descent, l.max_climb);
        let yaw_c = yaw.clamp(-l.max_yaw_rate, l.max_yaw_rate);
        let beyond =
            |x: f32, c: f32, scale: f32| (x - c).abs() > CLAMP_REPORT_SLACK * scale.max(1.0);
        if beyond(fwd, fwd_c, l.max_v_xy)
            || beyond(up, up_c, l.max_climb.max(l.max_descent))
            || beyond(yaw, yaw_c, l.max_yaw_rate)
        {
            v = Verdict::new(Rule::Clamped, f32::NAN, f32::NAN);
        }
        if let Some(h0) = l.min_height_m {
            // Unknown (NaN) height is not "high enough".
            if up_c < 0.0 && (i.height_m.is_nan() || i.height_m <= h0) {
                up_c = 0.0;
                v = Verdict::new(Rule::MinHeight, i.height_m, h0);
            }
        }
        let mut sp = Setpoint {
            vx_fwd: fwd_c,
            vz_down: -up_c,
            yaw_rate: yaw_c,
        };
        if let Some(d_min) = self.cfg.clearance_m {
            // NaN depth_min is not "clear": treat it like an obstacle at unknown range.
            if i.depth_min_m.is_nan() || i.depth_min_m < d_min {
                sp.vx_fwd = 0.0;
                v = Verdict::new(Rule::Clearance, i.depth_min_m, d_min);
            }
        }
        (sp, v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> SafetyConfig {
        SafetyConfig::from_config(&Config::default())
    }

    struct Case {
        now_us: u64,
        depth_age_us: Option<u64>,
        telemetry_age_us: Option<u64>,
        telemetry: Telemetry,
        home: Option<[f32; 3]>,
        action: [f32; 3],
        command: [f32; 3],
        state: StateVec,
        explanation_finite: bool,
        depth_min_m: f32,
        height_m: f32,
    }

    impl Case {
        fn nominal() -> Self {
            Self {
                now_us: 10_000_000,
                depth_age_us: Some(20_000),
                telemetry_age_us: Some(30_000),
                telemetry: Telemetry::default(),
                home: Some([0.0; 3]),
                action: [0.0; 3],
                command: [2.0, 0.5, 0.3],
                state: [0.5; 6],
                explanation_finite: true,
                depth_min_m: 5.0,
                height_m: 5.0,
            }
        }
        fn run(&self, s: &mut Supervisor) -> (Setpoint, Verdict) {
            s.check(&SafetyInput {
                now_us: self.now_us,
                depth_age_us: self.depth_age_us,
                telemetry_age_us: self.telemetry_age_us,
                telemetry: &self.telemetry,
                home_ned: self.home,
                action: &self.action,
                command: self.command,
                state: &self.state,
                explanation_finite: self.explanation_finite,
                depth_min_m: self.depth_min_m,
                height_m: self.height_m,
            })
        }
    }

    fn text(v: &Verdict) -> String {
        let mut s = heapless::String::<160>::new();
        v.describe(&mut s).unwrap();
        s.to_string()
    }

    #[test]
    fn nominal_passes_the_command_with_vz_negated() {
        let mut s = Supervisor::new(cfg());
        let (sp, v) = Case::nominal().run(&mut s);
        assert_eq!(v.rule, Rule::Nominal);
        assert_eq!(
            sp,
            Setpoint {
                vx_fwd: 2.0,
                vz_down: -0.5,
                yaw_rate: 0.3
            }
        );
    }

    #[test]
    fn stale_depth_holds_and_says_how_old() {
        let mut s = Supervisor::new(cfg());
        let mut c = Case::nominal();
        c.depth_age_us = Some(230_000);
        let (sp, v) = c.run(&mut s);
        assert_eq!(sp, Setpoint::HOLD);
        assert_eq!(v.rule, Rule::DepthStale);
        assert_eq!(text(&v), "holding: depth frame stale (230 ms)");
        // Exactly at the threshold is still fresh; just above is not.
        c.depth_age_us = Some(100_000);
        assert_eq!(c.run(&mut s).1.rule, Rule::Nominal);
        c.depth_age_us = Some(100_001);
        assert_eq!(c.run(&mut s).1.rule, Rule::DepthStale);
        c.depth_age_us = None;
        let (_, v) = c.run(&mut s);
        assert_eq!(text(&v), "holding: no depth frame yet");
    }

    #[test]
    fn stale_or_missing_telemetry_holds() {
        let mut s = Supervisor::new(cfg());
        let mut c = Case::nominal();
        c.telemetry_age_us = Some(200_001);
        let (sp, v) = c.run(&mut s);
        assert_eq!((sp, v.rule), (Setpoint::HOLD, Rule::TelemetryStale));
        assert_eq!(text(&v), "holding: telemetry stale (200 ms)");
        c.telemetry_age_us = None;
        let (sp, v) = c.run(&mut s);
        assert_eq!((sp, v.rule), (Setpoint::HOLD, Rule::TelemetryStale));
        c.telemetry_age_us = Some(200_000);
        assert_eq!(c.run(&mut s).1.rule, Rule::Nominal);
    }

    #[test]
    fn any_non_finite_value_holds() {
        let mut s = Supervisor::new(cfg());
        type Mutation = (&'static str, fn(&mut Case), NonFiniteIn);
        let mutations: [Mutation; 7] = [
            (
                "action nan",
                |c| c.action[1] = f32::NAN,
                NonFiniteIn::Action,
            ),
            (
                "command inf",
                |c| c.command[0] = f32::INFINITY,
                NonFiniteIn::Action,
            ),
            ("state nan", |c| c.state[3] = f32::NAN, NonFiniteIn::State),
            (
                "shap",
                |c| c.explanation_finite = false,
                NonFiniteIn::Explanation,
            ),
            (
                "pos",
                |c| c.telemetry.pos_ned[2] = f32::NAN,
                NonFiniteIn::Telemetry,
            ),
            (
                "vel",
                |c| c.telemetry.vel_ned[0] = f32::NEG_INFINITY,
                NonFiniteIn::Telemetry,
            ),
            (
                "yaw rate",
                |c| c.telemetry.yaw_rate = f32::NAN,
                NonFiniteIn::Telemetry,
            ),
        ];
        for (name, m, want) in mutations {
            let mut c = Case::nominal();
            m(&mut c);
            let (sp, v) = c.run(&mut s);
            assert_eq!(sp, Setpoint::HOLD, "{name}");
            assert_eq!(v.rule, Rule::NonFinite, "{name}");
            assert_eq!(v.non_finite, Some(want), "{name}");
            assert!(sp.as_array().iter().all(|x| x.is_finite()));
        }
        // Non-finite wins over staleness: it is the more serious fault.
        let mut c = Case::nominal();
        c.action[0] = f32::NAN;
        c.depth_age_us = None;
        assert_eq!(c.run(&mut s).1.rule, Rule::NonFinite);
    }

    #[test]
    fn commands_are_clamped_to_the_limits() {
        let mut s = Supervisor::new(cfg());
        let mut c = Case::nominal();
        c.command = [9.0, 3.0, 4.0];
        let (sp, v) = c.run(&mut s);
        assert_eq!(v.rule, Rule::Clamped);
        assert_eq!(sp.vx_fwd, 4.0);
        assert_eq!(sp.vz_down, -1.0);
        assert!((sp.yaw_rate - 60f32.to_radians()).abs() < 1e-6);
        c.command = [-2.0, -3.0, -4.0];
        let (sp, v) = c.run(&mut s);
        assert_eq!(v.rule, Rule::Clamped);
        assert_eq!(sp.vx_fwd, 0.0, "never backwards");
        assert_eq!(sp.vz_down, 1.0);
        assert!((sp.yaw_rate + 60f32.to_radians()).abs() < 1e-6);
        // The paper model's yaw range (1.0472 rad/s) saturates a hair above 60 deg/s:
        // clamped, but not reported as an override.
        #[allow(clippy::approx_constant)] // the model's rounded range, on purpose
        let model_high = 1.0472;
        c.command = [4.0, 1.0, model_high];
        let (sp, v) = c.run(&mut s);
        assert_eq!(v.rule, Rule::Nominal);
        assert!(sp.yaw_rate <= 60f32.to_radians());
    }

    #[test]
    fn tighter_limits_from_the_config_apply() {
        let mut c = Config::default();
        c.limits.max_v_xy = 1.0;
        c.limits.max_climb = 0.2;
        c.limits.max_descent = 0.3;
        c.limits.max_yaw_rate_deg_s = 30.0;
        let mut s = Supervisor::new(SafetyConfig::from_config(&c));
        let mut case = Case::nominal();
        case.command = [3.0, -1.0, -1.0];
        let (sp, _) = case.run(&mut s);
        assert_eq!((sp.vx_fwd, sp.vz_down), (1.0, 0.3));
        assert!((sp.yaw_rate + 30f32.to_radians()).abs() < 1e-6);
        case.command = [3.0, 1.0, 1.0];
        assert_eq!(case.run(&mut s).0.vz_down, -0.2);
    }

    #[test]
    fn geofence_radius_and_altitude_band_hold() {
        let mut s = Supervisor::new(cfg());
        let mut c = Case::nominal();
        c.home = Some([10.0, 10.0, -3.0]);
        c.telemetry.pos_ned = [10.0 + 80.0, 10.0 + 61.0, -3.0]; // 100.6 m out
        let (sp, v) = c.run(&mut s);
        assert_eq!((sp, v.rule), (Setpoint::HOLD, Rule::Geofence));
        assert!(
            text(&v).starts_with("holding: outside the geofence (100.6 m"),
            "{}",
            text(&v)
        );
        c.telemetry.pos_ned = [10.0, 10.0, -3.0 - 10.5]; // 10.5 m above home
        assert_eq!(c.run(&mut s).1.rule, Rule::Geofence);
        c.telemetry.pos_ned = [10.0, 10.0, -3.0 + 5.5]; // 5.5 m below home
        assert_eq!(c.run(&mut s).1.rule, Rule::Geofence);
        c.telemetry.pos_ned = [10.0, 10.0, -3.0 + 4.5];
        assert_eq!(c.run(&mut s).1.rule, Rule::Nominal);
        // No home yet: no fence.
        c.home = None;
        c.telemetry.pos_ned = [500.0, 0.0, 0.0];
        assert_eq!(c.run(&mut s).1.rule, Rule::Nominal);
        // Disabled: no fence.
        let mut cf = Config::default();
        cf.geofence.enabled = false;
        let mut s = Supervisor::new(SafetyConfig::from_config(&cf));
        c.home = Some([0.0; 3]);
        assert_eq!(c.run(&mut s).1.rule, Rule::Nominal);
    }

    #[test]
    fn clearance_guard_removes_only_forward_speed() {
        let mut s = Supervisor::new(cfg());
        let mut c = Case::nominal();
        c.depth_min_m = 0.8;
        let (sp, v) = c.run(&mut s);
        assert_eq!(v.rule, Rule::Clearance);
        assert_eq!(
            sp,
            Setpoint {
                vx_fwd: 0.0,
                vz_down: -0.5,
                yaw_rate: 0.3
            }
        );
        assert_eq!(
            text(&v),
            "no forward speed: obstacle at 0.8 m (minimum 1.0 m)"
        );
        c.depth_min_m = f32::NAN;
        assert_eq!(c.run(&mut s).0.vx_fwd, 0.0);
        c.depth_min_m = f32::INFINITY; // nothing in range: clear
        assert_eq!(c.run(&mut s).1.rule, Rule::Nominal);
        let mut cf = Config::default();
        cf.clearance.enabled = false;
        let mut s = Supervisor::new(SafetyConfig::from_config(&cf));
        c.depth_min_m = 0.1;
        assert_eq!(c.run(&mut s).0.vx_fwd, 2.0);
    }

    #[test]
    fn at_the_minimum_height_descent_stops_but_climbing_does_not() {
        let mut s = Supervisor::new(cfg());
        let mut c = Case::nominal();
        c.command = [2.0, -0.8, 0.3];
        // Above the floor: the descent flies.
        c.height_m = 1.01;
        let (sp, v) = c.run(&mut s);
        assert_eq!((sp.vz_down, v.rule), (0.8, Rule::Nominal));
        // At and below it (or not known): no vertical speed, everything else unchanged.
        for h in [1.0, 0.4, f32::NAN] {
            c.height_m = h;
            let (sp, v) = c.run(&mut s);
            assert_eq!(v.rule, Rule::MinHeight, "height {h}");
            assert_eq!(
                sp,
                Setpoint {
                    vx_fwd: 2.0,
                    vz_down: 0.0,
                    yaw_rate: 0.3
                },
                "height {h}"
            );
        }
        c.height_m = 0.4;
        assert_eq!(
            text(&c.run(&mut s).1),
            "no descent: 0.4 m above the ground (minimum 1.0 m)"
        );
        // Climbing is always allowed.
        c.command = [2.0, 0.5, 0.3];
        let (sp, v) = c.run(&mut s);
        assert_eq!((sp.vz_down, v.rule), (-0.5, Rule::Nominal));
        // 0 turns the floor off.
        let mut cf = Config::default();
        cf.limits.min_height_m = 0.0;
        let mut s = Supervisor::new(SafetyConfig::from_config(&cf));
        c.command = [2.0, -0.8, 0.3];
        assert_eq!(c.run(&mut s).0.vz_down, 0.8);
    }

    #[test]
    fn a_long_hold_escalates_to_the_configured_action_and_latches() {
        let mut cf = Config::default();
        cf.failsafe.action = FailsafeAction::Land;
        cf.failsafe.action_after_s = 2.0;
        let mut s = Supervisor::new(SafetyConfig::from_config(&cf));
        let mut c = Case::nominal();
        c.depth_age_us = Some(500_000);
        c.now_us = 1_000_000;
        assert_eq!(c.run(&mut s).1.rule, Rule::DepthStale);
        c.now_us = 2_999_999;
        let (_, v) = c.run(&mut s);
        assert_eq!(v.rule, Rule::DepthStale);
        assert!(v.escalated.is_none());
        c.now_us = 3_000_000;
        let (sp, v) = c.run(&mut s);
        assert_eq!((sp, v.rule), (Setpoint::HOLD, Rule::FailsafeLand));
        assert_eq!(v.escalated, Some(FailsafeAction::Land));
        assert!(s.latched());
        // Fresh inputs do not give control back to the policy after a land request.
        let mut fresh = Case::nominal();
        fresh.now_us = 3_100_000;
        let (sp, v) = fresh.run(&mut s);
        assert_eq!((sp, v.rule), (Setpoint::HOLD, Rule::FailsafeLand));
        assert!(
            text(&v).starts_with("landing: forced hold for 2.1 s"),
            "{}",
            text(&v)
        );
    }

    #[test]
    fn a_hold_that_ends_resets_the_escalation_timer() {
        let mut cf = Config::default();
        cf.failsafe.action = FailsafeAction::Return;
        cf.failsafe.action_after_s = 1.0;
        let mut s = Supervisor::new(SafetyConfig::from_config(&cf));
        let mut c = Case::nominal();
        c.telemetry_age_us = Some(300_000);
        c.now_us = 0;
        c.run(&mut s);
        c.now_us = 900_000;
        c.run(&mut s);
        // Recovered briefly: the next hold starts a new timer.
        let mut ok = Case::nominal();
        ok.now_us = 950_000;
        assert_eq!(ok.run(&mut s).1.rule, Rule::Nominal);
        c.now_us = 1_500_000;
        assert_eq!(c.run(&mut s).1.rule, Rule::TelemetryStale);
        c.now_us = 2_500_000;
        let (_, v) = c.run(&mut s);
        assert_eq!(v.rule, Rule::FailsafeReturn);
        assert_eq!(v.escalated, Some(FailsafeAction::Return));
    }

    #[test]
    fn escalation_to_hold_keeps_holding_but_recovers() {
        let mut cf = Config::default();
        cf.failsafe.action = FailsafeAction::Hold;
        cf.failsafe.action_after_s = 1.0;
        let mut s = Supervisor::new(SafetyConfig::from_config(&cf));
        let mut c = Case::nominal();
        c.depth_age_us = None;
        c.now_us = 0;
        c.run(&mut s);
        c.now_us = 1_000_000;
        let (sp, v) = c.run(&mut s);
        assert_eq!((sp, v.rule), (Setpoint::HOLD, Rule::FailsafeHold));
        assert!(!s.latched());
        let mut ok = Case::nominal();
        ok.now_us = 1_100_000;
        assert_eq!(ok.run(&mut s).1.rule, Rule::Nominal);
    }

    #[test]
    fn a_failsafe_hold_ends_after_its_limit_and_latches() {
        let mut cf = Config::default();
        cf.failsafe.action = FailsafeAction::Hold;
        cf.failsafe.action_after_s = 1.0;
        cf.failsafe.hold_limit_s = 2.0;
        for (then, rule) in [
            (FailsafeAction::Stop, Rule::FailsafeStop),
            (FailsafeAction::Land, Rule::FailsafeLand),
            (FailsafeAction::Return, Rule::FailsafeReturn),
        ] {
            cf.failsafe.hold_limit_action = then;
            let mut s = Supervisor::new(SafetyConfig::from_config(&cf));
            let mut c = Case::nominal();
            c.depth_age_us = None;
            c.now_us = 0;
            c.run(&mut s);
            c.now_us = 2_999_999;
            assert_eq!(c.run(&mut s).1.rule, Rule::FailsafeHold);
            assert!(!s.latched());
            c.now_us = 3_000_000;
            let (sp, v) = c.run(&mut s);
            assert_eq!(
                (sp, v.rule, v.escalated),
                (Setpoint::HOLD, rule, Some(then))
            );
            assert!(s.latched());
            let mut ok = Case::nominal();
            ok.now_us = 3_100_000;
            assert_eq!(ok.run(&mut s).1.rule, rule, "latched");
        }
        let v = {
            let mut s = Supervisor::new(SafetyConfig::from_config(&cf));
            let mut c = Case::nominal();
            c.depth_age_us = None;
            c.now_us = 0;
            c.run(&mut s);
            c.now_us = 3_000_000;
            c.run(&mut s).1
        };
        assert!(text(&v).starts_with("returning"), "{}", text(&v));
        // 0 = the old behaviour: hold forever.
        cf.failsafe.hold_limit_s = 0.0;
        let mut s = Supervisor::new(SafetyConfig::from_config(&cf));
        let mut c = Case::nominal();
        c.depth_age_us = None;
        c.now_us = 0;
        c.run(&mut s);
        c.now_us = 600_000_000;
        assert_eq!(c.run(&mut s).1.rule, Rule::FailsafeHold);
    }

    #[test]
    fn composed_sentence_keeps_the_policy_sentence_after_the_marker() {
        let mut out = heapless::String::<SENTENCE_CAP>::new();
        let v = Verdict::new(Rule::Nominal, f32::NAN, f32::NAN);
        compose_sentence(&v, "speed up, hold altitude, turn right", &mut out);
        assert_eq!(out.as_str(), "speed up, hold altitude, turn right");
        let v = Verdict::new(Rule::DepthStale, 230.0, 100.0);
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
