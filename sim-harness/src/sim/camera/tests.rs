use super::*;
use crate::sim::world::{WorldConfig, WorldKind};
use rand::Rng;

fn level(h: f32, yaw: f32) -> CameraPose {
    CameraConfig::default().pose_of(Vec3::new(0.0, 0.0, -h), Quat::from_rotation_z(yaw))
}

#[test]
fn optical_axes_map_to_body_axes() {
    let cfg = CameraConfig::default();
    let p = cfg.pose_of(Vec3::ZERO, Quat::IDENTITY);
    assert!(
        (p.rotation * Vec3::Z - Vec3::X).length() < 1e-6,
        "looks forward"
    );
    assert!(
        (p.rotation * Vec3::X - Vec3::Y).length() < 1e-6,
        "right is east"
    );
    assert!(
        (p.rotation * Vec3::Y - Vec3::Z).length() < 1e-6,
        "image down is down"
    );
    let up = CameraConfig {
        mount_pitch_deg: 30.0,
        ..Default::default()
    };
    let f = up.pose_of(Vec3::ZERO, Quat::IDENTITY).rotation * Vec3::Z;
    assert!(f.z < -0.49 && f.x > 0.86, "tilted up: {f:?}");
    assert!((p.position - Vec3::new(0.1, 0.0, 0.0)).length() < 1e-6);
}

#[test]
fn empty_world_ground_rows_only() {
    let w = World::generate(
        &WorldConfig {
            kind: WorldKind::Empty,
            ..Default::default()
        },
        0,
    )
    .unwrap();
    let mut cam = DepthCamera::new(CameraConfig::default()).unwrap();
    let f = cam.render(&w, &level(2.0, 0.3)).to_vec();
    // top half: sky (no return); bottom row: ground at z-depth h / tan(angle)
    assert!(f[..40 * 100].iter().all(|&z| z == 0));
    let y = cam.ys[79];
    let expect = 2.0 / y;
    let got = f[79 * 100 + 50] as f32 * 0.001;
    assert!((got - expect).abs() < 0.002, "{got} vs {expect}");
    // rows just below the horizon see ground farther than 10 m: no return
    assert_eq!(f[41 * 100 + 50], 0);
}

#[test]
fn invalid_configs_are_refused() {
    for c in [
        CameraConfig {
            width: 0,
            ..Default::default()
        },
        CameraConfig {
            hfov_deg: f32::NAN,
            ..Default::default()
        },
        CameraConfig {
            min_m: 20.0,
            ..Default::default()
        },
        CameraConfig {
            max_m: 100.0,
            ..Default::default()
        },
    ] {
        assert!(DepthCamera::new(c).is_err());
    }
}

#[test]
fn nan_pose_renders_no_return_without_panicking() {
    let w = World::generate(&WorldConfig::default(), 1).unwrap();
    let mut cam = DepthCamera::new(CameraConfig::default()).unwrap();
    let p = CameraPose {
        position: Vec3::new(f32::NAN, 0.0, -2.0),
        rotation: Mat3::IDENTITY,
    };
    assert!(cam.render(&w, &p).iter().all(|&z| z == 0));
}

/// The fast caster must agree with rapier's own `cast_ray` on many rays, from many
/// poses in both worlds (tilted, low, close to obstacles). rapier casts balls, cuboids
/// and the ground analytically: those rays must agree to 1 mm. It casts cylinders with
/// GJK, which is approximate (measured: up to ~1.5 cm off, and it can report a graze of
/// a thin trunk that the exact answer misses), so rays whose answer is a cylinder get a
/// looser bound, and every ray is also checked against the exact analytic answer (all
/// primitives, no culling): that catches any culling or projection bug.
#[test]
fn fast_caster_agrees_with_rapier_cast_ray() {
    use crate::sim::geom::Obstacle;
    use rapier3d::prelude::{QueryFilter, Ray};
    let same = |a: f32, b: f32, tol: f32| match (a.is_finite(), b.is_finite()) {
        (true, true) => (a - b).abs() <= tol,
        (false, false) => true,
        _ => false,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (mut rays, mut hits) = (0usize, 0usize);
    let (mut exact_rays, mut exact_off) = (0usize, 0usize);
    let (mut cyl_rays, mut cyl_off) = (0usize, 0usize);
    let mut culling_off = 0usize;
    for (kind, seed) in [
        (WorldKind::Stones, 1u64),
        (WorldKind::Trees, 2),
        (WorldKind::Stones, 3),
    ] {
        let world = World::generate(
            &WorldConfig {
                kind,
                density: 3.0,
                ..Default::default()
            },
            seed,
        )
        .unwrap();
        let phys = Physics::new(&world, 0.25, Vec3::new(0.0, 0.0, -300.0), Quat::IDENTITY);
        let filter = QueryFilter::default().exclude_collider(phys.vehicle_collider);
        let qp = phys.world.query_pipeline_with_filter(filter);
        let mut fast = DepthCamera::new(CameraConfig::d435(64, 48)).unwrap();
        let mut slow = DepthCamera::new(CameraConfig::d435(64, 48)).unwrap();
        for _ in 0..12 {
            let pos = Vec3::new(
                rng.gen_range(-95.0..95.0),
                rng.gen_range(-95.0..95.0),
                -rng.gen_range(0.4..6.0),
            );
            let att = Quat::from_rotation_z(rng.gen_range(-3.1..3.1))
                * Quat::from_rotation_y(rng.gen_range(-0.5..0.5))
                * Quat::from_rotation_x(rng.gen_range(-0.5..0.5));
            let pose = fast.config().pose_of(pos, att);
            fast.render(&world, &pose);
            slow.render_rapier(&phys, &pose);
            for v in 0..48 {
                for u in 0..64 {
                    let i = v * 64 + u;
                    rays += 1;
                    let d = pose.rotation * Vec3::new(fast.xs[u], fast.ys[v], 1.0);
                    let a = fast.depth_m()[i];
                    let hit = qp.cast_ray(&Ray::new(pose.position, d), 10.0, true);
                    let b = hit.map_or(f32::INFINITY, |h| h.1);
                    assert_eq!(
                        b.to_bits(),
                        slow.depth_m()[i].to_bits(),
                        "render_rapier is cast_ray"
                    );
                    // exact answer: every primitive and the ground, no culling, on the
                    // direction exactly as the caster forms it (column + row terms)
                    let r = pose.rotation;
                    let df = r.x_axis * fast.xs[u] + (r.y_axis * fast.ys[v] + r.z_axis);
                    let mut exact = world
                        .ground()
                        .ray(pose.position, df, 10.0)
                        .unwrap_or(f32::INFINITY);
                    let mut exact_cyl = false;
                    for (p, o) in world.prims().iter().zip(world.obstacles()) {
                        if let Some(t) = p.ray(pose.position, df, 10.0) {
                            if t < exact {
                                exact = t;
                                exact_cyl = matches!(o, Obstacle::Cylinder { .. });
                            }
                        }
                    }
                    if !same(a, exact, 1e-3) {
                        culling_off += 1;
                    }
                    hits += a.is_finite() as usize;
                    let rapier_cyl = hit.is_some_and(|(h, _)| {
                        phys.world.colliders[h].shape().as_cylinder().is_some()
                    });
                    if exact_cyl || rapier_cyl {
                        cyl_rays += 1;
                        cyl_off += !same(a, b, 0.02) as usize;
                    } else {
                        exact_rays += 1;
                        exact_off += !same(a, b, 1e-3) as usize;
                    }
                }
            }
        }
    }
    eprintln!(
        "rays {rays} hits {hits}: vs exact {culling_off} off; vs rapier: analytic shapes {exact_off}/{exact_rays} off, cylinders {cyl_off}/{cyl_rays} off"
    );
    assert!(
        hits > rays / 4,
        "the poses must see something: {hits}/{rays}"
    );
    assert!(
        cyl_rays > 500,
        "the trees world must exercise cylinders: {cyl_rays}"
    );
    // Only float rounding at silhouettes may differ.
    assert!(
        culling_off * 20_000 <= rays,
        "{culling_off} of {rays} rays differ from the exact answer"
    );
    assert!(
        exact_off * 10_000 <= exact_rays,
        "{exact_off} of {exact_rays} rays disagree with rapier"
    );
    assert!(
        cyl_off * 200 <= cyl_rays,
        "{cyl_off} of {cyl_rays} cylinder rays disagree with rapier"
    );
}

#[test]
fn noise_is_deterministic_and_plausible() {
    let world = World::generate(&WorldConfig::default(), 4).unwrap();
    let cfg = CameraConfig {
        noise: NoiseConfig {
            enabled: true,
            ..Default::default()
        },
        ..Default::default()
    };
    let mut a = DepthCamera::new(cfg.clone()).unwrap();
    let mut b = DepthCamera::new(cfg).unwrap();
    let mut clean = DepthCamera::new(CameraConfig::default()).unwrap();
    a.seed_noise(9);
    b.seed_noise(9);
    let pose = level(2.0, 0.0);
    let fa = a.render(&world, &pose).to_vec();
    let fb = b.render(&world, &pose).to_vec();
    let fc = clean.render(&world, &pose).to_vec();
    assert_eq!(fa, fb);
    let valid = fc.iter().filter(|&&z| z != 0).count();
    let zeroed = fc
        .iter()
        .zip(&fa)
        .filter(|(&c, &n)| c != 0 && n == 0)
        .count();
    assert!(zeroed > 0 && zeroed * 5 < valid, "{zeroed} of {valid}");
    let changed = fc
        .iter()
        .zip(&fa)
        .filter(|(&c, &n)| c != 0 && n != 0 && c != n)
        .count();
    assert!(
        changed * 2 > valid - zeroed,
        "noise moves most pixels: {changed}"
    );
}
