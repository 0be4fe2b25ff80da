//! Forward pass against tract's execution of the same file, and DeepSHAP's local
//! accuracy, on fixtures built in the test (no Python needed).

mod common;

use common::*;
use xnav_policy::{
    tract_ref::TractActor, Explanation, Kernels, PixelExplanation, Policy, CNN_FEATURES, DEPTH_LEN,
    MAX_ACTIONS as ACTIONS, STATE_LEN,
};

fn check_tract(path: &std::path::Path, kernels: Kernels, seed: u64) {
    let mut p = Policy::load(path).unwrap();
    p.set_kernels(kernels);
    let mut t = TractActor::load(path).unwrap();
    let mut r = rng(seed);
    let mut worst = 0.0f32;
    for i in 0..40 {
        // Realistic scenes, and uniform noise for the corners of the input space.
        let d = if i % 4 == 3 {
            let mut d = Box::new([0.0f32; DEPTH_LEN]);
            d.iter_mut()
                .for_each(|v| *v = rand::Rng::gen_range(&mut r, 0.0..1.0));
            d
        } else {
            scene(&mut r)
        };
        let s = random_state(&mut r);
        let ours = p.forward(&d, &s);
        let theirs = t.run(&d, &s).unwrap();
        for a in 0..ACTIONS {
            worst = worst.max((ours[a] - theirs[a]).abs());
        }
    }
    assert!(worst <= 1e-5, "{kernels:?}: max |ours - tract| = {worst:e}");
}

#[test]
fn forward_equals_tract_legacy_portable_kernels() {
    check_tract(&fixture(11).legacy, Kernels::Portable, 1);
}

#[test]
fn forward_equals_tract_dynamo_best_kernels() {
    check_tract(&fixture(12).dynamo, Kernels::best(), 2);
}

#[test]
fn forward_equals_tract_on_the_shipped_models() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    check_tract(&root.join("test-actor.onnx"), Kernels::best(), 3);
    check_tract(&root.join("test-actor-dynamo.onnx"), Kernels::Portable, 4);
}

#[test]
fn forward_equals_tract_with_a_depth_gain() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    check_tract(&root.join("test-actor-2a-gain.onnx"), Kernels::best(), 5);
    check_tract(
        &root.join("test-actor-2a-gain-dynamo.onnx"),
        Kernels::Portable,
        6,
    );
}

/// A near vertical bar (a trunk) 8 pixels wide in columns `x0..x0 + 8`, nothing else.
fn trunk_at(x0: usize) -> Box<[f32; DEPTH_LEN]> {
    let mut d = Box::new([0.0f32; DEPTH_LEN]);
    for y in 8..72 {
        for x in x0..x0 + 8 {
            d[y * 100 + x] = 0.8;
        }
    }
    d
}

/// Why the depth gain exists: the global average pool makes the CNN features blind to
/// where a thing is. A trunk moved sideways by a multiple of 8 pixels (the three pools'
/// stride), away from the borders, gives the same 8 features (the models without a gain,
/// the earlier trained fly-over actor among them); with the signed-halves gain (the
/// shipped models), the left and right trunk differ.
#[test]
fn without_a_gain_the_cnn_features_cannot_tell_left_from_right() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    // The head features of a trunk on the left (x 24) and on the right (x 64), and their
    // largest CNN magnitude.
    let left_right = |model: &str| {
        let mut p = Policy::load(&root.join(model)).unwrap();
        let mut e = Explanation::new();
        let mut at = |x0| {
            p.explain(&trunk_at(x0), &[0.5; STATE_LEN], &mut e);
            e.head_features
        };
        let (l, r) = (at(24), at(64));
        let scale = l[..CNN_FEATURES]
            .iter()
            .fold(1e-6f32, |m, v| m.max(v.abs()));
        (l, r, scale)
    };
    for model in [
        "test-actor.onnx",
        "test-actor-2a.onnx",
        "train/record/dagger-seed1/xnav-actor-flyover.onnx",
    ] {
        let (l, r, scale) = left_right(model);
        for k in 0..CNN_FEATURES {
            assert!(
                (l[k] - r[k]).abs() <= 1e-5 * scale,
                "{model}: feature {k} left {} right {}",
                l[k],
                r[k]
            );
        }
    }
    for model in [
        "test-actor-2a-gain.onnx",
        "fixtures/side-trees.onnx",
        "fixtures/side-stones.onnx",
        "xnav-trees.onnx",
        "xnav-actor.onnx",
    ] {
        let (l, r, scale) = left_right(model);
        let diff = (0..CNN_FEATURES).fold(0.0f32, |m, k| m.max((l[k] - r[k]).abs()));
        assert!(diff > 0.05 * scale, "{model}: left {l:?} right {r:?}");
    }
}

fn rel_err(sum: f64, want: f64) -> f64 {
    (sum - want).abs() / want.abs().max(1e-12)
}

#[test]
fn head_and_pixel_attributions_sum_to_the_output_difference() {
    let f = fixture(21);
    for kernels in [Kernels::Portable, Kernels::best()] {
        let mut p = Policy::load(&f.legacy).unwrap();
        p.set_kernels(kernels);
        let mut e = Explanation::new();
        let mut px = PixelExplanation::new();
        let mut r = rng(5);
        let (mut worst_head, mut worst_pix) = (0.0f64, 0.0f64);
        for _ in 0..12 {
            let d = scene(&mut r);
            let s = random_state(&mut r);
            p.explain(&d, &s, &mut e);
            p.explain_pixels(&d, &s, &mut px);
            for a in 0..ACTIONS {
                let delta = e.action[a] as f64 - e.reference_action[a] as f64;
                if delta.abs() < 1e-4 {
                    continue; // relative error of a near-zero difference says nothing
                }
                let head: f64 = e.head_shap[a].iter().map(|v| *v as f64).sum();
                worst_head = worst_head.max(rel_err(head, delta));
                let pix: f64 = px.depth_shap[a].iter().map(|v| *v as f64).sum::<f64>()
                    + px.state_shap[a].iter().map(|v| *v as f64).sum::<f64>();
                worst_pix = worst_pix.max(rel_err(pix, delta));
                // Pixel-level state attributions are the head-level ones.
                for i in 0..STATE_LEN {
                    assert_eq!(px.state_shap[a][i], e.head_shap[a][CNN_FEATURES + i]);
                }
                // The depth attributions carry exactly what the CNN features carry.
                let cnn: f64 = e.head_shap[a][..CNN_FEATURES]
                    .iter()
                    .map(|v| *v as f64)
                    .sum();
                let dsum: f64 = px.depth_shap[a].iter().map(|v| *v as f64).sum();
                assert!(
                    (cnn - dsum).abs() <= 1e-5 * delta.abs().max(cnn.abs()),
                    "{cnn} vs {dsum}"
                );
            }
        }
        assert!(
            worst_head <= 1e-6,
            "{kernels:?}: head local accuracy {worst_head:e}"
        );
        // Pixel level runs in f32 through 3 conv layers: rounding, not method, limits it.
        assert!(
            worst_pix <= 1e-4,
            "{kernels:?}: pixel local accuracy {worst_pix:e}"
        );
    }
}

#[test]
fn the_reference_explains_to_zero_and_set_reference_moves_it() {
    let f = fixture(22);
    let mut p = Policy::load(&f.legacy).unwrap();
    let (rd, rs) = p.reference();
    let (rd, rs) = (Box::new(*rd), *rs);
    let mut e = Explanation::new();
    let mut px = PixelExplanation::new();
    p.explain(&rd, &rs, &mut e);
    assert_eq!(e.action, e.reference_action);
    assert!(e.head_shap.iter().flatten().all(|v| *v == 0.0));
    p.explain_pixels(&rd, &rs, &mut px);
    assert!(px.depth_shap.iter().flatten().all(|v| *v == 0.0));
    assert!(
        e.text.to_lowercase().contains("keep speed")
            && e.text.contains("hold altitude")
            && e.text.contains("hold heading"),
        "{}",
        e.text
    );
    // Another reference: the old reference input now has attributions.
    let mut r = rng(9);
    let d2 = scene(&mut r);
    let s2 = random_state(&mut r);
    p.set_reference(&d2, &s2);
    p.explain(&rd, &rs, &mut e);
    assert_ne!(e.action, e.reference_action);
    let y = p.forward(&d2, &s2);
    assert_eq!(y, e.reference_action);
}

#[test]
fn text_names_the_band_and_the_driver() {
    let f = fixture(23);
    let mut p = Policy::load(&f.legacy).unwrap();
    let mut e = Explanation::new();
    let mut r = rng(10);
    let mut seen_driver = false;
    for _ in 0..20 {
        let d = scene(&mut r);
        let s = random_state(&mut r);
        p.explain(&d, &s, &mut e);
        let t = e.text.as_str();
        assert!(t.ends_with('.') && t.len() <= xnav_policy::TEXT_CAP, "{t}");
        let clauses: Vec<&str> = t.trim_end_matches('.').split("; ").collect();
        assert_eq!(clauses.len(), 3, "{t}");
        for (a, c) in clauses.iter().enumerate() {
            let band = xnav_policy::text::band(
                e.action[a],
                e.reference_action[a],
                p.meta().actions[a].text_delta,
            );
            let word = xnav_policy::text::band_words(e.set.kinds()[a])[band];
            assert!(
                c.to_lowercase().starts_with(word),
                "clause {a} {c:?} vs {word:?}"
            );
            if band != 1 {
                // The named main driver is the feature pushing hardest in that direction.
                let sign = if band == 2 { 1.0 } else { -1.0 };
                let (k, v) = e.head_shap[a]
                    .iter()
                    .enumerate()
                    .map(|(k, v)| (k, v * sign))
                    .fold((0, f32::MIN), |b, x| if x.1 > b.1 { x } else { b });
                if v > 0.0 {
                    assert!(c.contains(", mainly because of "), "{c}");
                    seen_driver = true;
                    if k >= CNN_FEATURES {
                        let words = xnav_policy::text::STATE_WORDS[k - CNN_FEATURES];
                        let first = c.split(", mainly because of ").nth(1).unwrap();
                        assert!(
                            first.starts_with(words),
                            "{c:?} should start with {words:?}"
                        );
                    } else {
                        assert!(c.contains("of the image"), "{c}");
                    }
                }
            }
        }
    }
    assert!(seen_driver);
}

/// The maps the report draws (Fig. 7) are the ones the network pools: max-pool 2x2 (ceil)
/// then the average of each map gives the CNN features the head sees.
#[test]
fn last_conv_maps_pool_to_the_head_features() {
    use xnav_policy::{CAM_H, CAM_LEN, CAM_W};
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    let mut p = Policy::load(&root.join("test-actor.onnx")).unwrap();
    let mut maps = [[0.0f32; CAM_LEN]; CNN_FEATURES];
    assert!(
        p.last_conv_maps(&mut maps).is_none(),
        "no maps before a run"
    );
    let mut r = rng(7);
    let d = scene(&mut r);
    let s = random_state(&mut r);
    let mut e = Explanation::new();
    p.explain(&d, &s, &mut e);
    p.last_conv_maps(&mut maps).unwrap();
    let (ph, pw) = (CAM_H.div_ceil(2), CAM_W.div_ceil(2));
    for (k, map) in maps.iter().enumerate() {
        assert!(map.iter().all(|v| *v >= 0.0), "map {k} is after ReLU");
        let mut sum = 0.0f64;
        for py in 0..ph {
            for px in 0..pw {
                let mut m = 0.0f32;
                for y in 2 * py..(2 * py + 2).min(CAM_H) {
                    for x in 2 * px..(2 * px + 2).min(CAM_W) {
                        m = m.max(map[y * CAM_W + x]);
                    }
                }
                sum += m as f64;
            }
        }
        let mean = sum / (ph * pw) as f64;
        let want = e.head_features[k] as f64;
        assert!(
            (mean - want).abs() <= 1e-5 * want.abs().max(1.0),
            "feature {k}: pooled map {mean} vs head feature {want}"
        );
    }
    assert!(maps.iter().flatten().any(|v| *v > 0.0), "maps all zero");
}

/// The hand-wired stones fixture's lower image band: it slows down and climbs for a rock
/// rising from the ground below its flight height, and not for the empty ground it flies
/// over. Its explanation baseline is that ground seen from the held height; the same image
/// with a near rock face across the lower rows asks for less speed and some climb, with no
/// turn to either side (the band carries no side), and the CNN features carry the change.
#[test]
fn the_stones_model_slows_and_climbs_for_a_low_rock_and_not_for_the_ground() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    let mut p = Policy::load(&root.join("fixtures/side-stones.onnx")).unwrap();
    let (ground, state) = {
        let (d, s) = p.reference();
        (Box::new(*d), *s)
    };
    let mut e = Explanation::new();
    p.explain(&ground, &state, &mut e);
    let still = e.action;
    assert!(
        (0..3).all(|a| (still[a] - e.reference_action[a]).abs() < 1e-6),
        "the ground alone is the baseline"
    );
    // A rock face about 2 m ahead (nearness 0.8) across rows 62..80, under the horizon.
    let mut rock = ground.clone();
    for y in 62..80 {
        for x in 0..100 {
            rock[y * 100 + x] = rock[y * 100 + x].max(0.8);
        }
    }
    p.explain(&rock, &state, &mut e);
    let [fwd, v_z, yaw, ..] = e.action;
    assert!(fwd < still[0] - 0.2, "slows: forward {} -> {fwd}", still[0]);
    assert!(v_z > still[1] + 0.03, "climbs: v_z {} -> {v_z}", still[1]);
    assert!(yaw.abs() < 0.1, "no side: yaw {yaw}");
    let (mut cnn, mut all) = (0.0f32, 0.0f32);
    for row in &e.head_shap[..3] {
        cnn += row[..CNN_FEATURES].iter().map(|v| v.abs()).sum::<f32>();
        all += row.iter().map(|v| v.abs()).sum::<f32>();
    }
    assert!(cnn >= 0.9 * all, "head SHAP: CNN {cnn} of {all}");
}

/// Fidelity of the explanation on a network whose features mean something known by
/// construction (the hand-wired trees fixture: `cnn0`-`cnn3` see near content in the right
/// image half, `cnn4`-`cnn7` in the left; `models/fixtures/`). A trunk in the right half
/// must turn it left, the yaw's head attribution must sit on the right-half features, and
/// the yaw's SHAP-CAM on the trunk's columns.
#[test]
fn a_trunk_on_the_right_is_explained_by_the_right_half_features_and_its_own_pixels() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    let mut p = Policy::load(&root.join("fixtures/side-trees.onnx")).unwrap();
    let (ground, state) = {
        let (d, s) = p.reference();
        (Box::new(*d), *s)
    };
    // A trunk 3-4 m ahead (nearness 0.65) in columns 64..72, over the ground.
    let mut d = ground.clone();
    for y in 4..76 {
        for x in 64..72 {
            d[y * 100 + x] = d[y * 100 + x].max(0.65);
        }
    }
    let mut e = Explanation::new();
    p.explain(&d, &state, &mut e);
    let yaw = 1; // 2-action model: [v_xy, yaw_rate]
    assert!(
        e.action[yaw] < e.reference_action[yaw] - 0.05,
        "turns left: {:?}",
        e.action
    );
    let right: f32 = e.head_shap[yaw][..4].iter().map(|v| v.abs()).sum();
    let left: f32 = e.head_shap[yaw][4..CNN_FEATURES]
        .iter()
        .map(|v| v.abs())
        .sum();
    assert!(
        right > 4.0 * left,
        "yaw attribution: right-half features {right}, left-half {left}"
    );
    let cam = &e.shap_cam[yaw];
    let (mut on, mut all) = (0.0f32, 0.0f32);
    let mut best = (0.0f32, 0usize);
    for (i, v) in cam.iter().enumerate() {
        let col = i % 25;
        all += v.abs();
        if (15..19).contains(&col) {
            on += v.abs();
        }
        if v.abs() > best.0 {
            best = (v.abs(), col);
        }
    }
    assert!(
        (15..19).contains(&best.1),
        "SHAP-CAM peak in column {} of 25",
        best.1
    );
    assert!(
        on > 0.6 * all,
        "SHAP-CAM on the trunk's columns: {on} of {all}"
    );
}
