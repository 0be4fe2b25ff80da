//! `sim-harness bench`: one JSON line of measured speeds on this machine, one thread.

use std::time::Instant;

use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::{Quat, Vec3};
use serde::Serialize;

use crate::env::{Env, EpisodeConfig};
use crate::sim::camera::{CameraConfig, DepthCamera};
use crate::sim::physics::Physics;
use crate::sim::vehicle::{Command, Frame};
use crate::sim::world::{World, WorldConfig};
use crate::sim::{Sim, SimConfig};

/// Flags of `sim-harness bench`.
#[derive(Clone, Debug, clap::Args)]
pub struct BenchArgs {
    /// Seconds spent on each measurement.
    #[arg(long, default_value_t = 1.0)]
    pub seconds: f64,
    /// World seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// The bench line.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BenchResult {
    /// Physics steps per second (vehicle dynamics + rapier step + contacts + crash rules, 10 ms steps).
    pub physics_steps_per_s: f64,
    /// Depth frames per second at 100 x 80 (W x H, the training size), fast caster.
    pub depth_fps_80x100: f64,
    /// Depth frames per second at 212 x 120, fast caster.
    pub depth_fps_212x120: f64,
    /// Depth frames per second at 424 x 240, fast caster.
    pub depth_fps_424x240: f64,
    /// Depth frames per second at 848 x 480 (the D435's full size), fast caster.
    pub depth_fps_848x480: f64,
    /// Rays per second of the fast caster (100 x 80 frames).
    pub rays_per_s: f64,
    /// Rays per second of rapier's own `cast_ray` on the same frames, for comparison.
    pub rapier_rays_per_s: f64,
    /// Lockstep environment steps per second at 10 Hz (10 physics steps, a 100 x 80 frame,
    /// preprocessing and features; no policy).
    pub env_steps_per_s: f64,
    /// Obstacles in the world used.
    pub obstacles: usize,
}

fn timed(seconds: f64, mut f: impl FnMut()) -> f64 {
    // Warm up once, then count calls until the time is up.
    f();
    let t0 = Instant::now();
    let mut n = 0u64;
    while t0.elapsed().as_secs_f64() < seconds || n < 3 {
        f();
        n += 1;
    }
    n as f64 / t0.elapsed().as_secs_f64()
}

/// Camera poses a flight would have: random places in the area at flight height,
/// random heading, a little pitch and roll.
fn poses(cfg: &CameraConfig, n: usize, seed: u64) -> Vec<crate::sim::camera::CameraPose> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let p = Vec3::new(rng.gen_range(-90.0..90.0), rng.gen_range(-90.0..90.0), -2.0);
            let q = Quat::from_rotation_z(rng.gen_range(-3.1..3.1))
                * Quat::from_rotation_y(rng.gen_range(-0.15..0.15))
                * Quat::from_rotation_x(rng.gen_range(-0.1..0.1));
            cfg.pose_of(p, q)
        })
        .collect()
}

fn fps(world: &World, cfg: CameraConfig, seconds: f64, seed: u64) -> Result<f64> {
    let ps = poses(&cfg, 256, seed);
    let mut cam = DepthCamera::new(cfg).map_err(anyhow::Error::msg)?;
    let mut k = 0;
    Ok(timed(seconds, || {
        cam.render(world, &ps[k % ps.len()]);
        k += 1;
    }))
}

/// Measure and return the numbers (the command prints them as one JSON line).
pub fn measure(args: &BenchArgs) -> Result<BenchResult> {
    if !(args.seconds.is_finite() && args.seconds > 0.0 && args.seconds <= 600.0) {
        anyhow::bail!("--seconds must be 0..600, got {}", args.seconds);
    }
    let s = args.seconds;
    let world = World::generate(&WorldConfig::default(), args.seed).map_err(anyhow::Error::msg)?;

    // Physics: circle near the start (radius 2 m, inside the 6 m clear zone: no crash).
    let mut sim =
        Sim::new(SimConfig::default(), world.clone(), false).map_err(anyhow::Error::msg)?;
    sim.set_command(Command::Velocity {
        frame: Frame::BodyNed,
        vel: [1.0, 0.0, 0.0],
        yaw_rate: 0.5,
    })
    .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let physics_steps_per_s = timed(s, || sim.step_us(10_000));
    if sim.crash().is_some() {
        anyhow::bail!("bench flight crashed: {:?}", sim.crash());
    }

    let depth_fps_80x100 = fps(&world, CameraConfig::d435(100, 80), s, args.seed)?;
    let depth_fps_212x120 = fps(&world, CameraConfig::d435(212, 120), s, args.seed)?;
    let depth_fps_424x240 = fps(&world, CameraConfig::d435(424, 240), s, args.seed)?;
    let depth_fps_848x480 = fps(&world, CameraConfig::d435(848, 480), s, args.seed)?;

    // rapier's cast_ray on the same 100 x 80 frames.
    let phys = Physics::new(&world, 0.25, Vec3::new(0.0, 0.0, -500.0), Quat::IDENTITY);
    let cfg = CameraConfig::d435(100, 80);
    let ps = poses(&cfg, 64, args.seed);
    let mut cam = DepthCamera::new(cfg).map_err(anyhow::Error::msg)?;
    let mut k = 0;
    let rapier_fps = timed(s.min(2.0), || {
        cam.render_rapier(&phys, &ps[k % ps.len()]);
        k += 1;
    });

    let mut env = Env::new(EpisodeConfig::default()).map_err(anyhow::Error::msg)?;
    let mut seed = args.seed;
    env.reset(seed).map_err(anyhow::Error::msg)?;
    let env_steps_per_s = timed(s, || {
        // Gentle turn in place-ish: stays alive long; reset when an episode ends.
        match env.step([-0.6, 0.0, 0.3]) {
            Ok(t) if !(t.terminated || t.truncated) => {}
            _ => {
                seed += 1;
                let _ = env.reset(seed);
            }
        }
    });

    Ok(BenchResult {
        physics_steps_per_s,
        depth_fps_80x100,
        depth_fps_212x120,
        depth_fps_424x240,
        depth_fps_848x480,
        rays_per_s: depth_fps_80x100 * 8000.0,
        rapier_rays_per_s: rapier_fps * 8000.0,
        env_steps_per_s,
        obstacles: world.obstacles().len(),
    })
}

/// Run the bench command: one JSON line on stdout.
pub fn run(args: &BenchArgs) -> Result<BenchResult> {
    let r = measure(args)?;
    println!("{}", serde_json::to_string(&r)?);
    Ok(r)
}
