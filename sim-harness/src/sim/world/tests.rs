use super::*;

#[test]
fn same_seed_same_world_bit_for_bit() {
    for kind in [WorldKind::Stones, WorldKind::Trees] {
        let cfg = WorldConfig {
            kind,
            ..Default::default()
        };
        let a = World::generate(&cfg, 42).unwrap();
        let b = World::generate(&cfg, 42).unwrap();
        let ja = serde_json::to_string(a.desc()).unwrap();
        let jb = serde_json::to_string(b.desc()).unwrap();
        assert_eq!(ja, jb);
        let bits = |w: &World| -> Vec<u32> {
            w.obstacles()
                .iter()
                .flat_map(|o| match *o {
                    Obstacle::Sphere { center, radius } => {
                        vec![center[0], center[1], center[2], radius]
                    }
                    Obstacle::Cylinder {
                        center_ne,
                        radius,
                        z_top,
                        z_bottom,
                    } => vec![center_ne[0], center_ne[1], radius, z_top, z_bottom],
                    Obstacle::Box {
                        center,
                        half_extents,
                        rotation,
                    } => center
                        .iter()
                        .chain(&half_extents)
                        .chain(&rotation)
                        .copied()
                        .collect(),
                })
                .map(f32::to_bits)
                .collect()
        };
        assert_eq!(bits(&a), bits(&b));
        let c = World::generate(&cfg, 43).unwrap();
        assert_ne!(ja, serde_json::to_string(c.desc()).unwrap());
    }
}

#[test]
fn paper_layout_start_goal_clear() {
    let cfg = WorldConfig::default();
    for seed in 0..10 {
        let w = World::generate(&cfg, seed).unwrap();
        assert!(w.obstacles().len() > 300, "{}", w.obstacles().len());
        let g = w.goal();
        assert!((g.truncate().length() - 70.0).abs() < 1e-3);
        assert_eq!(g.z, -2.0);
        assert_eq!(w.start(), Vec3::new(0.0, 0.0, -2.0));
        let (_, ds) = w.nearest_obstacle(w.start(), 50.0).unwrap();
        assert!(ds >= cfg.start_clear_m);
        let dg = w.nearest_obstacle(g, 50.0).map_or(f32::INFINITY, |x| x.1);
        assert!(dg >= cfg.goal_clear_m);
        for o in w.obstacles() {
            let c = match *o {
                Obstacle::Sphere { center, .. } | Obstacle::Box { center, .. } => {
                    [center[0], center[1]]
                }
                Obstacle::Cylinder { center_ne, .. } => center_ne,
            };
            assert!(c[0].abs() <= 100.0 && c[1].abs() <= 100.0);
        }
    }
}

#[test]
fn density_knob_scales_and_empty_is_empty() {
    let n = |d: f32| {
        World::generate(
            &WorldConfig {
                density: d,
                ..Default::default()
            },
            1,
        )
        .unwrap()
        .obstacles()
        .len()
    };
    assert!(n(0.5) * 3 < n(2.0) * 2);
    assert_eq!(n(0.0), 0);
    let e = World::generate(
        &WorldConfig {
            kind: WorldKind::Empty,
            ..Default::default()
        },
        1,
    )
    .unwrap();
    assert!(e.obstacles().is_empty());
    assert!(e.nearest_obstacle(Vec3::ZERO, 50.0).is_none());
}

#[test]
fn nearest_matches_brute_force() {
    let w = World::generate(&WorldConfig::default(), 7).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for _ in 0..500 {
        let p = Vec3::new(
            rng.gen_range(-100.0..100.0),
            rng.gen_range(-100.0..100.0),
            -rng.gen_range(0.5..6.0),
        );
        let brute = w
            .prims()
            .iter()
            .map(|q| q.distance(p))
            .fold(f32::INFINITY, f32::min);
        let got = w.nearest_obstacle(p, 30.0).map_or(f32::INFINITY, |x| x.1);
        if brute <= 30.0 {
            assert_eq!(got.to_bits(), brute.to_bits(), "at {p:?}");
        } else {
            assert!(got.is_infinite());
        }
    }
}

#[test]
fn bad_config_is_refused_not_panicking() {
    for cfg in [
        WorldConfig {
            size_m: f32::NAN,
            ..Default::default()
        },
        WorldConfig {
            density: -1.0,
            ..Default::default()
        },
        WorldConfig {
            goal_distance_m: 150.0,
            ..Default::default()
        },
        WorldConfig {
            flight_height_m: 0.0,
            ..Default::default()
        },
    ] {
        assert!(World::generate(&cfg, 0).is_err());
    }
    assert!("forest".parse::<WorldKind>().is_err());
    assert_eq!("trees".parse::<WorldKind>(), Ok(WorldKind::Trees));
}

#[test]
fn desc_round_trips_through_json() {
    let w = World::generate(
        &WorldConfig {
            kind: WorldKind::Trees,
            ..Default::default()
        },
        5,
    )
    .unwrap();
    let j = serde_json::to_string(&w.to_json()).unwrap();
    let d: WorldDesc = serde_json::from_str(&j).unwrap();
    let w2 = World::from_desc(d).unwrap();
    assert_eq!(w.desc(), w2.desc());
}

#[test]
fn wrap_pi_range() {
    for a in [-10.0f32, -3.2, -1.0, 0.0, 3.0, 3.2, 7.0, 100.0] {
        let w = wrap_pi(a);
        assert!(w > -std::f32::consts::PI - 1e-6 && w <= std::f32::consts::PI + 1e-6);
        let k = (a - w) / std::f32::consts::TAU;
        assert!((k - k.round()).abs() < 1e-4, "{a} -> {w}");
    }
}

#[test]
fn wall_world_stands_one_wall_across_the_path_halfway() {
    let cfg = WorldConfig {
        kind: WorldKind::Wall,
        goal_distance_m: 40.0,
        ..Default::default()
    };
    let w = World::generate(&cfg, 3).unwrap();
    assert_eq!(w.obstacles().len(), 1);
    assert_eq!("wall".parse::<WorldKind>(), Ok(WorldKind::Wall));
    let p = &w.prims()[0];
    let (s, g) = (w.start(), w.goal());
    // In the way: the point halfway is inside it, start and goal are 20 m - 0.2 m from it.
    assert!(p.distance(0.5 * (s + g)) <= 0.0);
    for end in [s, g] {
        assert!((p.distance(end) - 19.8).abs() < 1e-3, "{}", p.distance(end));
    }
    // 6 m to either side of the path, the way is clear.
    let across = (g - s).normalize().cross(Vec3::Z);
    assert!(p.distance(0.5 * (s + g) + 6.5 * across) > 0.4);
}
