//! `xnav bench`: time explained ticks (forward + head DeepSHAP + SHAP-CAM + text), the
//! plain forward, pixel-level DeepSHAP, exact head Shapley (2^14 coalitions) and, built
//! with the `tract` feature, tract's forward of the same model, in one run, one thread, on
//! a fixed input; prints one JSON line of medians (ns).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
#[cfg(feature = "tract")]
use xnav_policy::tract_ref::TractActor;
use xnav_policy::{
    DepthImage, Explanation, PixelExplanation, Policy, StateVec, DEPTH_H, DEPTH_LEN, DEPTH_W,
    HEAD_INPUTS, MAX_ACTIONS,
};

/// Arguments of `xnav bench`.
#[derive(clap::Args)]
pub struct Args {
    /// The ONNX actor (a plain export without metadata is timed with the paper's scaling
    /// assumed).
    #[arg(long)]
    model: PathBuf,
    /// Timed runs of each measurement (after warm-up).
    #[arg(long, default_value_t = 2000)]
    ticks: usize,
}

/// The fixed input: the model's reference scene with a near box slightly right of centre,
/// and a state 30 m from the goal, goal a little to the right, flying at half speed.
/// A second copy differs in one pixel so that alternating them defeats the engine's
/// same-input shortcut (every timed tick runs the whole forward pass).
fn inputs(policy: &Policy) -> ([Box<DepthImage>; 2], StateVec) {
    let mut d = Box::new([0.0f32; DEPTH_LEN]);
    d.copy_from_slice(&policy.meta().reference_depth);
    for y in 20..70 {
        for x in 55..75 {
            let p = &mut d[y * DEPTH_W + x];
            *p = p.max(0.7 - 0.002 * (y as f32 - 45.0).abs());
        }
    }
    let mut d2 = d.clone();
    d2[DEPTH_H / 2 * DEPTH_W + 10] = (d2[DEPTH_H / 2 * DEPTH_W + 10] + 0.01).min(1.0);
    ([d, d2], [30.0 / 70.0, 0.55, 0.6, 0.5, 0.5, 0.5])
}

fn stats(mut ns: Vec<u64>) -> (u64, u64) {
    ns.sort_unstable();
    let med = ns[ns.len() / 2];
    let p99 = ns[((ns.len() as f64 * 0.99).ceil() as usize).clamp(1, ns.len()) - 1];
    (med, p99)
}

/// `xnav bench`.
pub fn run(args: Args) -> Result<()> {
    if args.ticks == 0 {
        bail!("--ticks must be at least 1");
    }
    let n = args.ticks;
    let warm = n.clamp(20, 200);
    let (mut policy, note) = Policy::load_allow_plain(&args.model)?;
    if let Some(note) = &note {
        eprintln!("xnav: {note}");
    }
    #[cfg(feature = "tract")]
    let mut tract = TractActor::load(&args.model)?;
    let (d, s) = inputs(&policy);
    let mut e = Explanation::new();
    let mut px = PixelExplanation::new();

    let time = |f: &mut dyn FnMut(usize)| -> Vec<u64> {
        for i in 0..warm {
            f(i);
        }
        (0..n)
            .map(|i| {
                let t = Instant::now();
                f(i);
                t.elapsed().as_nanos() as u64
            })
            .collect()
    };
    let tick = time(&mut |i| policy.explain(&d[i & 1], &s, &mut e));
    let fwd = time(&mut |i| {
        std::hint::black_box(policy.forward(&d[i & 1], &s));
    });
    let pix = time(&mut |i| policy.explain_pixels(&d[i & 1], &s, &mut px));
    let mut exact = policy.exact_head_shapley();
    let href = policy.reference_head_features();
    let mut hx = [[0.0f32; HEAD_INPUTS]; 2];
    for (h, depth) in hx.iter_mut().zip(&d) {
        policy.explain(depth, &s, &mut e);
        *h = e.head_features;
    }
    let mut phi = [[0.0f32; HEAD_INPUTS]; MAX_ACTIONS];
    // 2^14 head passes each: fewer runs keep the bench short.
    let exact_runs = (n / 20).clamp(5, 200);
    let exact_ns: Vec<u64> = (0..exact_runs + 3)
        .map(|i| {
            let t = Instant::now();
            exact.explain(&hx[i & 1], &href, &mut phi);
            std::hint::black_box(&phi);
            t.elapsed().as_nanos() as u64
        })
        .skip(3)
        .collect();
    let (tick_med, tick_p99) = stats(tick);
    let line = serde_json::json!({
        "ticks": n,
        "tick_ns_median": tick_med,
        "tick_ns_p99": tick_p99,
        "forward_ns_median": stats(fwd).0,
        "pixel_shap_ns_median": stats(pix).0,
        "exact_head_ns_median": stats(exact_ns).0,
        "exact_head_runs": exact_runs,
        "actions": policy.action_set().len(),
    });
    #[cfg(feature = "tract")]
    let line = {
        let mut line = line;
        let mut tract_err = None;
        let tr = time(&mut |i| {
            if let Err(err) = tract.run(&d[i & 1], &s) {
                tract_err.get_or_insert(err);
            }
        });
        if let Some(err) = tract_err {
            bail!("tract failed: {err}");
        }
        line["tract_forward_ns_median"] = stats(tr).0.into();
        line
    };
    println!("{line}");
    Ok(())
}
