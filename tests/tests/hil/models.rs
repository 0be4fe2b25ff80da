//! Models made for the HIL tests from the shipped `models/test-actor.onnx` (same graph,
//! same exporter, same metadata; only initializers and the reference input change):
//!
//! - **seeker**: a goal-seeking controller written as the paper's network. The CNN is
//!   zeroed (it sees nothing); the head turns towards the goal in proportion to the angle
//!   feature, flies ~1.5 m/s forward when roughly aimed (slower when not), and climbs or
//!   descends towards the goal height. It flies to the goal only if the whole chain —
//!   features, action scaling, the body-frame setpoint, the vertical sign, the yaw sign —
//!   is right, which is what the nominal flights are about (the random-weight test model
//!   circles; it is not trained).
//! - **diver**: the seeker with a descent bias (the fence floor's test).
//! - **sprinter**: the seeker at full speed, blind (the braking test).
//! - **poisoned**: the seeker plus a channel that overflows f32 at run time whenever the
//!   camera sees anything (a 3e38 weight twice: finite weights, so the loader accepts
//!   them), which the head turns into NaN actions (`0 * inf`). Its DeepSHAP reference is
//!   the all-far image, so the reference pass at start-up stays finite; only live frames
//!   poison it.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use prost::Message;
use xnav_policy::onnx_pb::ModelProto;

const FC1: (usize, usize) = (64, 14);
const FC2: (usize, usize) = (32, 64);
const FC3: (usize, usize) = (3, 32);
/// Head input index of the first state feature (after the 8 CNN features).
const S: usize = 8;

fn load_test_actor() -> ModelProto {
    let p = xnav_hil::workspace_root().join("models/test-actor.onnx");
    let bytes = std::fs::read(&p).unwrap_or_else(|e| panic!("read {}: {e}", p.display()));
    ModelProto::decode(bytes.as_slice()).expect("decode test-actor.onnx")
}

fn set(m: &mut ModelProto, name: &str, data: &[f32]) {
    let g = m.graph.as_mut().expect("graph");
    let t = g
        .initializer
        .iter_mut()
        .find(|t| t.name == name)
        .unwrap_or_else(|| panic!("no initializer {name}"));
    let n: i64 = t.dims.iter().product();
    assert_eq!(n as usize, data.len(), "{name}: size");
    t.raw_data = data.iter().flat_map(|v| v.to_le_bytes()).collect();
    t.float_data.clear();
}

fn meta(m: &ModelProto) -> serde_json::Value {
    let p = m
        .metadata_props
        .iter()
        .find(|p| p.key == "xnav")
        .expect("xnav metadata");
    serde_json::from_str(&p.value).expect("metadata JSON")
}

fn set_meta(m: &mut ModelProto, v: &serde_json::Value) {
    let p = m
        .metadata_props
        .iter_mut()
        .find(|p| p.key == "xnav")
        .expect("xnav metadata");
    p.value = v.to_string();
}

/// Weights of the seeker head: `[fc1_w, fc1_b, fc2_w, fc2_b, fc3_w, fc3_b]`.
fn seeker_head() -> [Vec<f32>; 6] {
    let mut w1 = vec![0.0f32; FC1.0 * FC1.1];
    let mut b1 = vec![0.0f32; FC1.0];
    let at1 = |o: usize, i: usize| o * FC1.1 + i;
    // u0 = relu(xi/2pi), u1 = relu(-xi/2pi): the angle to the goal (positive = right).
    w1[at1(0, S + 2)] = 1.0;
    b1[0] = -0.5;
    w1[at1(1, S + 2)] = -1.0;
    b1[1] = 0.5;
    // u2 = relu(d_z/10), u3 = relu(-d_z/10): height above the goal.
    w1[at1(2, S + 1)] = 1.0;
    b1[2] = -0.5;
    w1[at1(3, S + 1)] = -1.0;
    b1[3] = 0.5;
    // u4 = 1.
    b1[4] = 1.0;
    let mut w2 = vec![0.0f32; FC2.0 * FC2.1];
    for k in 0..5 {
        w2[k * FC2.1 + k] = 1.0;
    }
    let b2 = vec![0.0f32; FC2.0];
    let mut w3 = vec![0.0f32; FC3.0 * FC3.1];
    let at3 = |o: usize, i: usize| o * FC3.1 + i;
    // v_xy = 4 (tanh(o0) + 1) / 2: o0 = -0.25 aimed (1.5 m/s), less when not aimed.
    w3[at3(0, 4)] = -0.25;
    w3[at3(0, 0)] = -6.0;
    w3[at3(0, 1)] = -6.0;
    // v_z (up) = tanh(-5 d_z/10).
    w3[at3(1, 2)] = -5.0;
    w3[at3(1, 3)] = 5.0;
    // yaw rate = 1.0472 tanh(8 xi/2pi): turn towards the goal.
    w3[at3(2, 0)] = 8.0;
    w3[at3(2, 1)] = -8.0;
    let b3 = vec![0.0f32; FC3.0];
    [w1, b1, w2, b2, w3, b3]
}

fn write_seeker(m: &mut ModelProto) -> [Vec<f32>; 6] {
    for (name, n) in [
        ("cnn.block1.conv.weight", 8 * 9),
        ("cnn.block2.conv.weight", 8 * 8 * 9),
        ("cnn.block3.conv.weight", 8 * 8 * 9),
        ("cnn.block1.conv.bias", 8),
        ("cnn.block2.conv.bias", 8),
        ("cnn.block3.conv.bias", 8),
    ] {
        set(m, name, &vec![0.0; n]);
    }
    seeker_head()
}

fn set_head(m: &mut ModelProto, h: &[Vec<f32>; 6]) {
    for (name, v) in [
        "head.fc1.weight",
        "head.fc1.bias",
        "head.fc2.weight",
        "head.fc2.bias",
        "head.fc3.weight",
        "head.fc3.bias",
    ]
    .into_iter()
    .zip(h)
    {
        set(m, name, v);
    }
}

fn save(m: &ModelProto, name: &str) -> PathBuf {
    let dir = xnav_hil::runs_dir().join("models");
    std::fs::create_dir_all(&dir).expect("models dir");
    let p = dir.join(name);
    // Write then rename: parallel tests may ask at the same time.
    let tmp = dir.join(format!("{name}.{}.tmp", std::process::id()));
    std::fs::write(&tmp, m.encode_to_vec()).expect("write model");
    std::fs::rename(&tmp, &p).expect("rename model");
    p
}

/// The goal-seeking model (written once per test process).
pub fn seeker() -> &'static Path {
    static P: OnceLock<PathBuf> = OnceLock::new();
    P.get_or_init(|| {
        let mut m = load_test_actor();
        let h = write_seeker(&mut m);
        set_head(&mut m, &h);
        let mut md = meta(&m);
        md["provenance"] = serde_json::json!({
            "kind": "HIL test model: hand-set goal seeker (CNN zeroed), not trained",
            "made_by": "tests/tests/hil/models.rs from models/test-actor.onnx"
        });
        set_meta(&mut m, &md);
        save(&m, "seeker.onnx")
    })
}

/// The seeker with a descent bias (~0.76 m/s down, `tanh(-1)`, at the goal's height; it
/// levels off only 2 m below it): what a policy that wants to go down looks like to the
/// fence's floor.
pub fn diver() -> &'static Path {
    static P: OnceLock<PathBuf> = OnceLock::new();
    P.get_or_init(|| {
        let mut m = load_test_actor();
        let mut h = write_seeker(&mut m);
        // Output 1 (v_z up) = tanh(-1 + the seeker's height term).
        h[5][1] = -1.0;
        set_head(&mut m, &h);
        let mut md = meta(&m);
        md["provenance"] = serde_json::json!({
            "kind": "HIL test model: hand-set goal seeker that always descends, not trained",
            "made_by": "tests/tests/hil/models.rs from models/test-actor.onnx"
        });
        set_meta(&mut m, &md);
        save(&m, "diver.onnx")
    })
}

/// The seeker at full speed and blind (CNN zeroed): it turns towards the goal on the spot,
/// then flies at ~3.9 m/s (`v_xy` 0..4) straight at it, whatever is in the way; only the
/// supervisor's clearance guard can stop it (the braking test).
pub fn sprinter() -> &'static Path {
    static P: OnceLock<PathBuf> = OnceLock::new();
    P.get_or_init(|| {
        let mut m = load_test_actor();
        let mut h = write_seeker(&mut m);
        // v_xy = 4 (tanh(o0) + 1) / 2, o0 = 3 - 40 |xi| / 2pi: 3.98 m/s aimed, ~1.4 m/s at
        // 30 deg off, nothing beyond ~50 deg.
        let at3 = |o: usize, i: usize| o * FC3.1 + i;
        h[4][at3(0, 4)] = 3.0;
        h[4][at3(0, 0)] = -40.0;
        h[4][at3(0, 1)] = -40.0;
        set_head(&mut m, &h);
        let mut md = meta(&m);
        md["provenance"] = serde_json::json!({
            "kind": "HIL test model: hand-set blind goal seeker at full speed, not trained",
            "made_by": "tests/tests/hil/models.rs from models/test-actor.onnx"
        });
        set_meta(&mut m, &md);
        save(&m, "sprinter.onnx")
    })
}

/// The model that turns every live frame into NaN actions.
pub fn poisoned() -> &'static Path {
    static P: OnceLock<PathBuf> = OnceLock::new();
    P.get_or_init(|| {
        let mut m = load_test_actor();
        let mut h = write_seeker(&mut m);
        // conv1 channel 0: 3e38 x the centre pixel (finite: a pixel is at most 1).
        let mut c1 = vec![0.0f32; 8 * 9];
        c1[4] = 3.0e38;
        set(&mut m, "cnn.block1.conv.weight", &c1);
        // conv2 channel 0 <- channel 0: 3e38 x 3e38 = inf wherever the camera sees anything.
        let mut c2 = vec![0.0f32; 8 * 8 * 9];
        c2[4] = 3.0e38;
        set(&mut m, "cnn.block2.conv.weight", &c2);
        // conv3 channel 0 <- channel 0, all taps 1: inf stays inf (no 0 x inf in this path).
        let mut c3 = vec![0.0f32; 8 * 8 * 9];
        c3[..9].fill(1.0);
        set(&mut m, "cnn.block3.conv.weight", &c3);
        // Head: unit 5 carries CNN feature 0 (inf) through both hidden layers; the output
        // layer's zero weight on it makes every action 0 x inf = NaN.
        h[0][5 * FC1.1] = 1.0;
        h[2][5 * FC2.1 + 5] = 1.0;
        set_head(&mut m, &h);
        let mut md = meta(&m);
        md["reference_depth"] = serde_json::Value::Array(vec![serde_json::json!(0.0); 8000]);
        md["provenance"] = serde_json::json!({
            "kind": "HIL test model: poisoned (NaN actions on any live frame), do not fly",
            "made_by": "tests/tests/hil/models.rs from models/test-actor.onnx"
        });
        set_meta(&mut m, &md);
        save(&m, "poisoned.onnx")
    })
}

/// A corrupt model file: the first half of the test model's bytes.
pub fn truncated() -> &'static Path {
    static P: OnceLock<PathBuf> = OnceLock::new();
    P.get_or_init(|| {
        let src = xnav_hil::workspace_root().join("models/test-actor.onnx");
        let bytes = std::fs::read(src).expect("read test model");
        let dir = xnav_hil::runs_dir().join("models");
        std::fs::create_dir_all(&dir).expect("models dir");
        let p = dir.join("truncated.onnx");
        std::fs::write(&p, &bytes[..bytes.len() / 2]).expect("write");
        p
    })
}

/// The shipped random-weight test model.
pub fn test_actor() -> PathBuf {
    xnav_hil::workspace_root().join("models/test-actor.onnx")
}

/// The shipped trained model (`models/xnav-actor.onnx`, in the repository): missing is a
/// failure, not a reason to fly nothing.
pub fn trained() -> PathBuf {
    let p = xnav_hil::workspace_root().join("models/xnav-actor.onnx");
    assert!(
        p.is_file(),
        "{} is missing: the trained model is part of the repository",
        p.display()
    );
    p
}
