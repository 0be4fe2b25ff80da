//! Run N explained ticks (or forwards, or pixel-level explanations) on a fixed input:
//! the workload `scripts/callgrind_tick.sh` counts instructions of.
//!
//! `cargo run --release -p xnav-policy --example ticks -- MODEL N [tick|forward|pixels]`

use std::path::PathBuf;

use xnav_policy::{Explanation, PixelExplanation, Policy, DEPTH_W};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        eprintln!("usage: ticks MODEL N [tick|forward|pixels]");
        std::process::exit(2);
    }
    let n: usize = args[2].parse().unwrap_or_else(|_| {
        eprintln!("ticks: N must be a number");
        std::process::exit(2)
    });
    let mode = args.get(3).map(String::as_str).unwrap_or("tick");
    let mut p = Policy::load(&PathBuf::from(&args[1])).unwrap_or_else(|e| {
        eprintln!("ticks: {e}");
        std::process::exit(1)
    });
    let mut d = Box::new([0.0f32; xnav_policy::DEPTH_LEN]);
    d.copy_from_slice(&p.meta().reference_depth);
    for y in 20..70 {
        for x in 55..75 {
            d[y * DEPTH_W + x] = d[y * DEPTH_W + x].max(0.7);
        }
    }
    let mut d2 = d.clone();
    d2[0] = 0.01;
    let ins = [d, d2];
    let s = [0.4, 0.55, 0.6, 0.5, 0.5, 0.5];
    let mut e = Explanation::new();
    let mut px = PixelExplanation::new();
    let mut check = 0.0f32;
    for i in 0..n {
        let d = &ins[i & 1];
        match mode {
            "forward" => check += p.forward(d, &s)[0],
            "pixels" => {
                p.explain_pixels(d, &s, &mut px);
                check += px.depth_shap[0][4000];
            }
            _ => {
                p.explain(d, &s, &mut e);
                check += e.action[0];
            }
        }
    }
    println!("{mode} x{n} on {:?} kernels: checksum {check}", p.kernels());
}
