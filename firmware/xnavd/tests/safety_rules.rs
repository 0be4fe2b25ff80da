//! The safety supervisor's rules, one by one, with the daemon's configuration (the
//! supervisor lives in `xnav-logic`; its settings come from `xnavd::config`).

use xnav_logic::safety::*;
use xnav_policy::{StateVec, Telemetry};
use xnavd::config::{Config, FailsafeAction};

fn cfg() -> SafetyConfig {
    Config::default().safety_config()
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
            // Navigation started 3 m lower: the vehicle is inside the altitude band, above
            // its floor.
            home: Some([0.0, 0.0, 3.0]),
            action: [0.0; 3],
            command: [2.0, 0.5, 0.3],
            state: [0.5; 6],
            explanation_finite: true,
            depth_min_m: 5.0,
            height_m: 5.0,
        }
    }
    fn run(&self, s: &mut Supervisor) -> (Setpoint, SafetyVerdict) {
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
            depth_ahead_m: self.depth_min_m,
            height_m: self.height_m,
        })
    }
}

fn text(v: &SafetyVerdict) -> String {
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
    let mut s = Supervisor::new(c.safety_config());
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
    // The default floor is the start height. On it or below it (an altitude controller's
    // centimetres of noise, or a sag) the policy flies on, but never descends; only 1 m
    // below it is outside the fence.
    assert_eq!(Config::default().geofence.min_rel_alt_m, 0.0);
    c.command = [1.0, -0.5, 0.1];
    for dz in [0.0, 0.05, 0.9] {
        c.telemetry.pos_ned = [10.0, 10.0, -3.0 + dz];
        let (sp, v) = c.run(&mut s);
        assert_eq!(v.rule, Rule::FenceFloor, "{dz} m below home");
        assert_eq!((sp.vx_fwd, sp.vz_down), (1.0, 0.0), "no descent");
        assert!(text(&v).starts_with("no descent: "), "{}", text(&v));
    }
    c.command = [1.0, 0.5, 0.1];
    c.telemetry.pos_ned = [10.0, 10.0, -3.0 + 0.5];
    let (sp, v) = c.run(&mut s);
    assert_eq!(v.rule, Rule::Nominal, "climbing back is allowed");
    assert_eq!(sp.vz_down, -0.5);
    c.telemetry.pos_ned = [10.0, 10.0, -3.0 + 1.1];
    let (sp, v) = c.run(&mut s);
    assert_eq!((sp, v.rule), (Setpoint::HOLD, Rule::Geofence));
    c.command = [1.0, -0.5, 0.1];
    c.telemetry.pos_ned = [10.0, 10.0, -3.0 - 0.5];
    assert_eq!(
        c.run(&mut s).1.rule,
        Rule::Nominal,
        "above the floor: descent allowed"
    );
    c.telemetry.pos_ned = [10.0, 10.0, -3.0 - 4.5];
    assert_eq!(c.run(&mut s).1.rule, Rule::Nominal);
    // No home yet: no fence.
    c.home = None;
    c.telemetry.pos_ned = [500.0, 0.0, 0.0];
    assert_eq!(c.run(&mut s).1.rule, Rule::Nominal);
    // Disabled: no fence.
    let mut cf = Config::default();
    cf.geofence.enabled = false;
    let mut s = Supervisor::new(cf.safety_config());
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
    let mut s = Supervisor::new(cf.safety_config());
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
    let mut s = Supervisor::new(cf.safety_config());
    c.command = [2.0, -0.8, 0.3];
    assert_eq!(c.run(&mut s).0.vz_down, 0.8);
}

#[test]
fn a_long_hold_escalates_to_the_configured_action_and_latches() {
    let mut cf = Config::default();
    cf.failsafe.action = FailsafeAction::Land;
    cf.failsafe.action_after_s = 2.0;
    let mut s = Supervisor::new(cf.safety_config());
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
    let mut s = Supervisor::new(cf.safety_config());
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
    let mut s = Supervisor::new(cf.safety_config());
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
        let mut s = Supervisor::new(cf.safety_config());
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
        let mut s = Supervisor::new(cf.safety_config());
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
    let mut s = Supervisor::new(cf.safety_config());
    let mut c = Case::nominal();
    c.depth_age_us = None;
    c.now_us = 0;
    c.run(&mut s);
    c.now_us = 600_000_000;
    assert_eq!(c.run(&mut s).1.rule, Rule::FailsafeHold);
}
