//! Same seed, same everything: two lockstep runs give bit-identical trajectories,
//! frames and observations (compared with `to_bits()`), and a different seed does not.

use sim_harness::env::{Env, EpisodeConfig};
use sim_harness::sim::camera::{CameraConfig, DepthCamera};
use sim_harness::sim::vehicle::{Command, Frame};
use sim_harness::sim::world::{World, WorldConfig, WorldKind};
use sim_harness::sim::{Sim, SimConfig};

/// Everything a run produced, as raw bits.
fn sim_run(seed: u64, kind: WorldKind) -> Vec<u32> {
    let world = World::generate(
        &WorldConfig {
            kind,
            density: 2.0,
            ..Default::default()
        },
        seed,
    )
    .unwrap();
    let cam_cfg = CameraConfig {
        noise: sim_harness::sim::camera::NoiseConfig {
            enabled: true,
            ..Default::default()
        },
        ..CameraConfig::d435(64, 48)
    };
    let mut cam = DepthCamera::new(cam_cfg.clone()).unwrap();
    cam.seed_noise(seed);
    let mut sim = Sim::new(SimConfig::default(), world, false).unwrap();
    let mut out = Vec::new();
    for k in 0..300u32 {
        // A command that depends on what the vehicle sees: any divergence feeds back.
        let pose = sim.camera_pose(&cam_cfg);
        let frame = cam.render(sim.world(), &pose);
        let near =
            frame.iter().filter(|&&z| z != 0 && z < 4000).count() as f32 / frame.len() as f32;
        let turn = if near > 0.05 {
            0.8
        } else {
            0.2 * ((k as f32) * 0.1).sin()
        };
        sim.set_command(Command::Velocity {
            frame: Frame::BodyNed,
            vel: [3.0 * (1.0 - near), 0.0, 0.1 * ((k as f32) * 0.05).cos()],
            yaw_rate: turn,
        })
        .unwrap();
        sim.advance(100_000);
        let s = sim.state();
        out.extend(s.pos.to_array().map(f32::to_bits));
        out.extend(s.vel.to_array().map(f32::to_bits));
        out.extend(s.attitude.to_array().map(f32::to_bits));
        out.push(s.yaw_rate.to_bits());
        out.push(sim.nearest_m().to_bits());
        out.extend(frame.iter().map(|&z| z as u32));
        if sim.crash().is_some() {
            out.push(u32::MAX);
            break;
        }
    }
    out
}

#[test]
fn lockstep_sim_is_bit_identical_per_seed() {
    for kind in [WorldKind::Stones, WorldKind::Trees] {
        let a = sim_run(7, kind);
        let b = sim_run(7, kind);
        assert!(a.len() > 1000);
        assert_eq!(a, b, "{kind:?}: same seed must give the same bits");
        let c = sim_run(8, kind);
        assert_ne!(a, c, "{kind:?}: another seed must give another run");
    }
}

fn env_run(seed: u64) -> Vec<u32> {
    let mut env = Env::new(EpisodeConfig::default()).unwrap();
    let mut obs = env.reset(seed).unwrap();
    let mut out = Vec::new();
    for _ in 0..400 {
        // A feedback "policy" of the observation: turn towards the goal, slow near obstacles.
        let near = obs.depth.iter().copied().fold(0.0f32, f32::max);
        let xi = obs.state[2] - 0.5;
        let action = [
            0.6 - near,
            (0.5 - obs.state[1]) * 2.0,
            (xi * 8.0).clamp(-1.0, 1.0),
        ];
        let t = env.step(action).unwrap();
        out.extend(t.obs.depth.iter().map(|v| v.to_bits()));
        out.extend(t.obs.state.iter().map(|v| v.to_bits()));
        out.push(t.reward.to_bits());
        out.push(t.terminated as u32);
        out.push(t.truncated as u32);
        obs = t.obs;
        if t.terminated || t.truncated {
            break;
        }
    }
    for p in env.trajectory() {
        out.extend(p.pos.map(f32::to_bits));
        out.push(p.yaw.to_bits());
    }
    let m = env.metrics();
    out.extend([
        m.path_m.to_bits(),
        m.min_obstacle_m.to_bits(),
        m.smoothness.to_bits(),
        m.total_reward.to_bits(),
    ]);
    out
}

#[test]
fn lockstep_env_is_bit_identical_per_seed() {
    let a = env_run(3);
    let b = env_run(3);
    assert_eq!(a, b);
    assert_ne!(a, env_run(4));
}
