//! How much of a depth frame has no return in normal flight: the measurement behind the
//! daemon's default `depth.max_no_return_fraction[_centre]`.
//!
//! Flies the shipped policies in the harness's worlds (stones with `models/xnav-actor.onnx`,
//! which starts at 2 m and climbs to 3-4.5 m; trees at its 5 m hold height with
//! `models/xnav-trees.onnx`; the empty ground with each), lockstep at 10 Hz, the camera at the HIL stream's
//! 212 x 120 with the D435-like noise of `models/eval/camera-noise.json`, and prints for
//! every world the distribution of the no-return fraction over all frames flown, whole
//! frame and its central third (the same count the daemon's blank-frame rule makes), and
//! the whole-frame one by height band.
//!
//! ```text
//! cargo run --release -p sim-harness --example no_return_fraction [EPISODES]
//! ```

use std::path::Path;

use sim_harness::env::{Env, EpisodeConfig};
use sim_harness::sim::camera::NoiseConfig;
use sim_harness::sim::world::WorldKind;
use xnav_policy::preprocess::{centre_third, no_return_counts};
use xnav_policy::{Explanation, Policy};

/// Upper edges of the height bands (m above the ground) the whole-frame fraction is
/// also given for.
const BANDS: [f32; 4] = [1.5, 3.0, 4.5, 6.0];

fn pct(v: &mut [f32], p: f64) -> f32 {
    v.sort_by(f32::total_cmp);
    let i = ((v.len() - 1) as f64 * p).round() as usize;
    v[i]
}

fn main() -> anyhow::Result<()> {
    let episodes: u64 = std::env::args()
        .nth(1)
        .map(|a| a.parse())
        .transpose()?
        .unwrap_or(10);
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let stones = root.join("models/xnav-actor.onnx");
    let trees = root.join("models/xnav-trees.onnx");
    let runs: [(&str, WorldKind, f32, &Path, Option<f32>); 4] = [
        ("stones", WorldKind::Stones, 1.0, &stones, None),
        ("trees", WorldKind::Trees, 1.5, &trees, None),
        ("empty", WorldKind::Empty, 0.0, &stones, Some(2.0)),
        ("empty", WorldKind::Empty, 0.0, &trees, Some(5.0)),
    ];
    println!("world    start   frames  whole: p50   p99   max    centre: p50   p99   max  =1.0");
    for (name, kind, density, model, height) in runs {
        let mut policy = Policy::load(model)?;
        let mut cfg = EpisodeConfig::default().with_model_meta(policy.meta());
        cfg.world.kind = kind;
        cfg.world.density = density;
        if let Some(h) = height {
            cfg.world.flight_height_m = h;
        }
        cfg.camera.width = 212;
        cfg.camera.height = 120;
        cfg.camera.noise = NoiseConfig {
            enabled: true,
            ..NoiseConfig::default()
        };
        cfg.validate().map_err(anyhow::Error::msg)?;
        let h = cfg.world.flight_height_m;
        let mut env = Env::new(cfg).map_err(anyhow::Error::msg)?;
        let mut expl = Explanation::new();
        let (mut whole, mut centre) = (Vec::new(), Vec::new());
        let mut by_band: Vec<Vec<f32>> = vec![Vec::new(); BANDS.len() + 1];
        let (w, hh) = (212usize, 120usize);
        let (cols, rows) = centre_third(w, hh);
        let centre_px = (cols.len() * rows.len()) as f32;
        for seed in 0..episodes {
            let mut obs = env.reset(1000 + seed).map_err(anyhow::Error::msg)?;
            loop {
                let f = env.frame();
                let (all, mid) = no_return_counts(w, f).expect("whole rows");
                let z = env.sim().map_or(f32::NAN, |s| -s.state().pos.z);
                let band = BANDS.iter().position(|&top| z < top).unwrap_or(BANDS.len());
                whole.push(all as f32 / f.len() as f32);
                centre.push(mid as f32 / centre_px);
                by_band[band].push(all as f32 / f.len() as f32);
                policy.explain(&obs.depth, &obs.state, &mut expl);
                let tr = env.step(expl.action).map_err(anyhow::Error::msg)?;
                obs = tr.obs;
                if tr.terminated || tr.truncated {
                    break;
                }
            }
        }
        let n = whole.len();
        let full = centre.iter().filter(|&&c| c >= 1.0).count() as f32 / n as f32;
        println!(
            "{name:8} {h:4.1} m  {n:6}        {:.3} {:.3} {:.3}          {:.3} {:.3} {:.3}  {:.0} %",
            pct(&mut whole, 0.5),
            pct(&mut whole, 0.99),
            pct(&mut whole, 1.0),
            pct(&mut centre, 0.5),
            pct(&mut centre, 0.99),
            pct(&mut centre, 1.0),
            full * 100.0
        );
        for (i, b) in by_band.iter_mut().enumerate() {
            if b.is_empty() {
                continue;
            }
            let lo = if i == 0 { 0.0 } else { BANDS[i - 1] };
            let hi = BANDS.get(i).copied().unwrap_or(f32::INFINITY);
            println!(
                "    height {lo:.1}..{hi:.1} m: {:6} frames, whole p50 {:.3} p99 {:.3} max {:.3}",
                b.len(),
                pct(b, 0.5),
                pct(b, 0.99),
                pct(b, 1.0)
            );
        }
    }
    Ok(())
}
