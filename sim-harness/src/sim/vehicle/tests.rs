use super::*;

fn hover() -> Vehicle {
    Vehicle::new(
        VehicleParams::default(),
        Vec3::new(0.0, 0.0, -2.0),
        0.0,
        false,
    )
    .unwrap()
}

fn fly(v: &mut Vehicle, secs: f32) {
    for _ in 0..(secs / 0.01).round() as usize {
        v.step(0.01);
    }
}

#[test]
fn tracks_forward_velocity_with_limits() {
    let mut v = hover();
    v.set_command(Command::Velocity {
        frame: Frame::BodyNed,
        vel: [4.0, 0.0, 0.0],
        yaw_rate: 0.0,
    })
    .unwrap();
    let mut max_acc = 0.0f32;
    let mut max_jerk = 0.0f32;
    let mut prev_acc = Vec3::ZERO;
    let mut t90 = None;
    for i in 0..800 {
        v.step(0.01);
        let s = v.state();
        max_acc = max_acc.max(s.acc.length());
        max_jerk = max_jerk.max((s.acc - prev_acc).length() / 0.01);
        prev_acc = s.acc;
        if t90.is_none() && s.vel.x > 3.6 {
            t90 = Some(i as f32 * 0.01);
        }
    }
    let s = v.state();
    assert!((s.vel.x - 4.0).abs() < 0.01, "{:?}", s.vel);
    assert!(s.vel.y.abs() < 1e-4 && s.vel.z.abs() < 1e-4);
    assert!(max_acc <= 5.0 + 1e-3, "{max_acc}");
    assert!(max_jerk <= 8.0 + 1e-2, "{max_jerk}");
    let t90 = t90.unwrap();
    assert!((1.0..3.5).contains(&t90), "{t90}");
    // nose down while accelerating: pitch negative early, level at cruise
    assert!(s.euler()[1].abs() < 1e-3);
}

#[test]
fn pitches_nose_down_when_accelerating_forward() {
    let mut v = hover();
    v.set_command(Command::Velocity {
        frame: Frame::BodyNed,
        vel: [4.0, 0.0, 0.0],
        yaw_rate: 0.0,
    })
    .unwrap();
    fly(&mut v, 0.5);
    let [roll, pitch, yaw] = v.state().euler();
    assert!(pitch < -0.05, "{pitch}");
    assert!(roll.abs() < 1e-4 && yaw.abs() < 1e-4);
}

#[test]
fn body_frame_rotates_with_heading_and_yaw_rate_is_limited() {
    let mut v = Vehicle::new(
        VehicleParams::default(),
        Vec3::new(0.0, 0.0, -2.0),
        std::f32::consts::FRAC_PI_2,
        false,
    )
    .unwrap();
    v.set_command(Command::Velocity {
        frame: Frame::BodyNed,
        vel: [2.0, 0.0, 0.0],
        yaw_rate: 0.0,
    })
    .unwrap();
    fly(&mut v, 6.0);
    let s = *v.state();
    assert!(
        (s.vel.y - 2.0).abs() < 0.01 && s.vel.x.abs() < 0.01,
        "facing east flies east: {:?}",
        s.vel
    );
    v.set_command(Command::Velocity {
        frame: Frame::LocalNed,
        vel: [0.0, 0.0, 0.0],
        yaw_rate: 10.0,
    })
    .unwrap();
    fly(&mut v, 2.0);
    assert!((v.state().yaw_rate - VehicleParams::default().yaw_rate_max).abs() < 1e-3);
}

#[test]
fn vertical_speed_limits_and_up_is_negative_z() {
    let mut v = hover();
    v.set_command(Command::Velocity {
        frame: Frame::LocalNed,
        vel: [0.0, 0.0, -10.0],
        yaw_rate: 0.0,
    })
    .unwrap();
    fly(&mut v, 5.0);
    assert!((v.state().vel.z + 3.0).abs() < 1e-3);
    assert!(v.state().height() > 10.0);
}

#[test]
fn holds_position_without_setpoint() {
    let mut v = hover();
    v.set_command(Command::Velocity {
        frame: Frame::LocalNed,
        vel: [3.0, 1.0, 0.0],
        yaw_rate: 0.3,
    })
    .unwrap();
    fly(&mut v, 4.0);
    v.set_command(Command::Hold).unwrap();
    fly(&mut v, 3.0);
    let p1 = v.state().pos;
    fly(&mut v, 10.0);
    let s = v.state();
    assert!(s.vel.length() < 0.02, "{:?}", s.vel);
    assert!((s.pos - p1).length() < 0.5, "{:?} {:?}", s.pos, p1);
    assert!(s.yaw_rate.abs() < 0.01);
    assert!((s.pos.z + 2.0).abs() < 0.05);
}

#[test]
fn nan_commands_are_refused_and_counted() {
    let mut v = hover();
    let good = Command::Velocity {
        frame: Frame::BodyNed,
        vel: [1.0, 0.0, 0.0],
        yaw_rate: 0.0,
    };
    v.set_command(good).unwrap();
    for bad in [
        Command::Velocity {
            frame: Frame::BodyNed,
            vel: [f32::NAN, 0.0, 0.0],
            yaw_rate: 0.0,
        },
        Command::Velocity {
            frame: Frame::LocalNed,
            vel: [0.0, 0.0, 0.0],
            yaw_rate: f32::INFINITY,
        },
        Command::Position {
            target: [0.0, f32::NAN, 0.0],
            yaw: None,
        },
        Command::Position {
            target: [0.0; 3],
            yaw: Some(f32::NAN),
        },
    ] {
        assert_eq!(v.set_command(bad), Err(CommandError::NotFinite));
    }
    assert_eq!(v.rejected(), 4);
    assert_eq!(v.command(), good);
    fly(&mut v, 1.0);
    assert!(v.state().pos.is_finite());
    assert_eq!(v.step(f32::NAN), Touchdown::None);
    assert_eq!(v.step(-1.0), Touchdown::None);
}

#[test]
fn takeoff_land_and_hard_touchdown() {
    let mut v = Vehicle::new(VehicleParams::default(), Vec3::ZERO, 0.0, true).unwrap();
    assert!(v.state().landed);
    fly(&mut v, 1.0);
    assert!(v.state().landed && v.state().vel == Vec3::ZERO);
    v.set_command(Command::Position {
        target: [0.0, 0.0, -3.0],
        yaw: Some(1.0),
    })
    .unwrap();
    fly(&mut v, 12.0);
    let s = *v.state();
    assert!(
        !s.landed && (s.pos.z + 3.0).abs() < 0.05 && (s.yaw - 1.0).abs() < 0.01,
        "{s:?}"
    );
    v.set_command(Command::Velocity {
        frame: Frame::LocalNed,
        vel: [0.0, 0.0, 0.7],
        yaw_rate: 0.0,
    })
    .unwrap();
    let mut td = Touchdown::None;
    for _ in 0..2000 {
        td = v.step(0.01);
        if td != Touchdown::None {
            break;
        }
    }
    assert_eq!(td, Touchdown::Landed);
    assert!(v.state().landed);
    // a fast descent is a crash
    let p = VehicleParams {
        vel_down_max: 5.0,
        ..Default::default()
    };
    let mut v = Vehicle::new(p, Vec3::new(0.0, 0.0, -6.0), 0.0, false).unwrap();
    v.set_command(Command::Velocity {
        frame: Frame::LocalNed,
        vel: [0.0, 0.0, 5.0],
        yaw_rate: 0.0,
    })
    .unwrap();
    let mut td = Touchdown::None;
    for _ in 0..2000 {
        td = v.step(0.01);
        if td != Touchdown::None {
            break;
        }
    }
    assert_eq!(td, Touchdown::Hard);
}

#[test]
fn attitude_level_at_hover_matches_yaw() {
    let q = attitude_from_acc(Vec3::ZERO, 0.7);
    let s = VehicleState {
        pos: Vec3::ZERO,
        vel: Vec3::ZERO,
        acc: Vec3::ZERO,
        attitude: q,
        yaw: 0.7,
        yaw_rate: 0.0,
        body_rates: Vec3::ZERO,
        landed: false,
    };
    let [r, p, y] = s.euler();
    assert!(r.abs() < 1e-5 && p.abs() < 1e-5 && (y - 0.7).abs() < 1e-5);
    // body x maps to the heading
    let fwd = q * Vec3::X;
    assert!((fwd - Vec3::new(0.7f32.cos(), 0.7f32.sin(), 0.0)).length() < 1e-5);
}
