//! Encoder parity with pymavlink (committed vectors), re-stamping, and zero allocation.

mod link_common;

use link_common::*;
use mavlink::dialects::common::{MavCmd, MavMessage, MavSeverity, MavState};
use xnav_proto::mav::{Encoder, OutFrame, SigningKey, TYPE_MASK_VELOCITY_YAW_RATE};

#[global_allocator]
static A: xnav_testkit::CountingAlloc = xnav_testkit::CountingAlloc;

/// Allocation calls of this thread so far.
fn allocs() -> u64 {
    xnav_testkit::thread_allocs().count
}

fn vectors() -> serde_json::Value {
    let text = include_str!("vectors/pymavlink_vectors.json");
    serde_json::from_str(text).expect("vectors parse")
}

fn hex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex"))
        .collect()
}

fn f(v: &serde_json::Value) -> f32 {
    v.as_f64().expect("number") as f32
}

/// Encode one vector's message with our encoder.
fn encode_vector(enc: &mut Encoder, v: &serde_json::Value, out: &mut OutFrame) {
    let a = &v["args"];
    match v["kind"].as_str().expect("kind") {
        "heartbeat" => enc.heartbeat(MavState::MAV_STATE_ACTIVE, out),
        "setpoint_body" => enc.setpoint_body(
            f(&a["vx_fwd"]),
            f(&a["vy_right"]),
            f(&a["vz_down"]),
            f(&a["yaw_rate"]),
            a["time_boot_ms"].as_u64().expect("ms") as u32,
            out,
        ),
        "command_long" => {
            assert_eq!(a["command"], 176);
            let p: Vec<f32> = a["params"]
                .as_array()
                .expect("params")
                .iter()
                .map(f)
                .collect();
            enc.command_long(
                MavCmd::MAV_CMD_DO_SET_MODE,
                p.try_into().expect("7 params"),
                a["confirmation"].as_u64().expect("c") as u8,
                out,
            )
        }
        "statustext" => {
            assert_eq!(a["severity"], 6);
            enc.statustext(
                MavSeverity::MAV_SEVERITY_INFO,
                a["text"].as_str().expect("text").as_bytes(),
                a["id"].as_u64().expect("id") as u16,
                a["chunk_seq"].as_u64().expect("seq") as u8,
                out,
            )
        }
        "named_value_float" => enc.named_value_float(
            a["name"].as_str().expect("name"),
            f(&a["value"]),
            a["time_boot_ms"].as_u64().expect("ms") as u32,
            out,
        ),
        "debug_float_array" => {
            let vals: Vec<f32> = a["values"]
                .as_array()
                .expect("values")
                .iter()
                .map(f)
                .collect();
            enc.debug_float_array(
                a["name"].as_str().expect("name"),
                a["array_id"].as_u64().expect("id") as u16,
                &vals,
                a["time_usec"].as_u64().expect("t"),
                out,
            )
        }
        k => panic!("unknown vector kind {k}"),
    }
}

#[test]
fn encoded_bytes_match_pymavlink_unsigned_and_signed() {
    let doc = vectors();
    let key = hex(doc["key_hex"].as_str().expect("key"));
    let key: [u8; 32] = key.try_into().expect("32 bytes");
    assert_eq!(key, test_key());
    let link_id = doc["link_id"].as_u64().expect("link id") as u8;
    let mut checked = 0;
    for v in doc["outgoing"].as_array().expect("outgoing") {
        let signing = if v["signed"].as_bool().expect("signed") {
            Some(SigningKey::with_counter(
                key,
                link_id,
                v["timestamp"].as_u64().expect("ts"),
            ))
        } else {
            None
        };
        let mut enc = Encoder::new(1, 191, (1, 1), signing);
        enc.set_sequence(v["seq"].as_u64().expect("seq") as u8);
        let mut out = OutFrame::new();
        encode_vector(&mut enc, v, &mut out);
        let want = hex(v["hex"].as_str().expect("hex"));
        assert_eq!(
            out.as_bytes(),
            &want[..],
            "{} (signed: {}) differs from pymavlink",
            v["kind"],
            v["signed"]
        );
        checked += 1;
    }
    assert_eq!(checked, 18);
}

#[test]
fn setpoint_fields_as_the_mavlink_crate_reads_them() {
    let mut enc = Encoder::new(1, 191, (1, 1), None);
    let mut out = OutFrame::new();
    enc.setpoint_body(2.0, 0.0, -0.5, -0.25, 42, &mut out);
    let msgs = read_all(out.as_bytes());
    assert_eq!(msgs.len(), 1);
    let (h, m) = &msgs[0];
    assert_eq!((h.system_id, h.component_id), (1, 191));
    let MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) = m else {
        panic!("wrong message {m:?}")
    };
    assert_eq!(d.type_mask.bits(), TYPE_MASK_VELOCITY_YAW_RATE);
    assert_eq!(d.type_mask.bits(), 1479);
    assert_eq!(d.coordinate_frame as u8, 8);
    assert_eq!((d.target_system, d.target_component), (1, 1));
    assert_eq!((d.vx, d.vy, d.vz, d.yaw_rate), (2.0, 0.0, -0.5, -0.25));
    assert_eq!(d.time_boot_ms, 42);
}

#[test]
fn non_finite_setpoints_are_never_encoded() {
    let mut enc = Encoder::new(1, 191, (1, 1), None);
    let mut out = OutFrame::new();
    enc.setpoint_body(
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NAN,
        0,
        &mut out,
    );
    let msgs = read_all(out.as_bytes());
    let MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) = &msgs[0].1 else {
        panic!()
    };
    assert_eq!((d.vx, d.vy, d.vz, d.yaw_rate), (0.0, 0.0, 0.0, 0.0));
}

#[test]
fn finalize_restamps_sequence_crc_and_signature() {
    // A loop-side encoder without signing...
    let mut loop_enc = Encoder::new(1, 191, (1, 1), None);
    loop_enc.set_sequence(200);
    // ...and the writer's encoder, which signs.
    let mut writer = Encoder::new(1, 191, (1, 1), Some(SigningKey::new(test_key(), 3)));
    writer.set_sequence(5);
    let crate_signer = signer(test_key(), 9);
    let mut stream = Vec::new();
    for i in 0..4 {
        let mut f = OutFrame::new();
        loop_enc.setpoint_body(i as f32, 0.0, 0.0, 0.0, i, &mut f);
        assert!(!f.is_signed());
        assert!(writer.finalize(&mut f));
        assert!(f.is_signed());
        assert_eq!(f.sequence(), Some(5 + i as u8));
        stream.extend_from_slice(f.as_bytes());
    }
    // The crate verifies our signatures and timestamps (strictly increasing).
    let got = read_all_signed(&stream, &crate_signer);
    assert_eq!(got.len(), 4, "all four re-signed frames verify");
    for (i, (h, m)) in got.iter().enumerate() {
        assert_eq!(h.sequence, 5 + i as u8);
        let MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) = m else {
            panic!()
        };
        assert_eq!(d.vx, i as f32);
    }
    // Re-finalizing without a key strips the signature again.
    let mut plain = Encoder::new(1, 191, (1, 1), None);
    let mut f = OutFrame::new();
    writer.setpoint_body(1.0, 0.0, 0.0, 0.0, 0, &mut f);
    assert!(f.is_signed());
    assert!(plain.finalize(&mut f));
    assert!(!f.is_signed());
    assert_eq!(read_all(f.as_bytes()).len(), 1);
    // Garbage is refused, untouched.
    let mut g = OutFrame::new();
    assert!(g.set_bytes(&[0xFD, 3, 0, 0, 0]));
    assert!(!plain.finalize(&mut g));
    assert_eq!(g.as_bytes(), &[0xFD, 3, 0, 0, 0]);
}

#[test]
fn a_wrong_key_does_not_verify() {
    let mut enc = Encoder::new(1, 191, (1, 1), Some(SigningKey::new([9; 32], 0)));
    let mut f = OutFrame::new();
    enc.heartbeat(MavState::MAV_STATE_ACTIVE, &mut f);
    assert!(read_all_signed(f.as_bytes(), &signer(test_key(), 0)).is_empty());
    assert_eq!(read_all_signed(f.as_bytes(), &signer([9; 32], 0)).len(), 1);
}

#[test]
fn encoding_allocates_nothing() {
    let mut enc = Encoder::new(1, 191, (1, 1), Some(SigningKey::new(test_key(), 1)));
    let mut writer = Encoder::new(1, 191, (1, 1), Some(SigningKey::new(test_key(), 2)));
    let mut f = OutFrame::new();
    let shap = [0.5f32; 42];
    // Warm up (first use of the clock etc.).
    enc.setpoint_body(1.0, 0.0, 0.0, 0.0, 0, &mut f);
    let before = allocs();
    for i in 0..10_000u32 {
        enc.setpoint_body(1.0, 0.5, -0.2, 0.1, i, &mut f);
        writer.finalize(&mut f);
        enc.command_long(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            0,
            &mut f,
        );
        enc.heartbeat(MavState::MAV_STATE_ACTIVE, &mut f);
        enc.statustext(
            MavSeverity::MAV_SEVERITY_INFO,
            b"turn right, mainly because of xi",
            0,
            0,
            &mut f,
        );
        enc.named_value_float("sy_xi", 0.25, i, &mut f);
        enc.debug_float_array("xnav_shap", 1, &shap, u64::from(i), &mut f);
    }
    assert_eq!(allocs() - before, 0, "encoding must not allocate");
}

#[test]
fn encode_timing_is_reported() {
    // Not a benchmark harness: a sanity bound and a number for the report. The best of
    // 20 batches, so a loaded CI machine's preemptions do not masquerade as encode time.
    for (name, signing) in [
        ("unsigned", None),
        ("signed", Some(SigningKey::new(test_key(), 1))),
    ] {
        let mut enc = Encoder::new(1, 191, (1, 1), signing);
        let mut f = OutFrame::new();
        let n = 5_000u32;
        let mut best = f64::MAX;
        for _ in 0..20 {
            let t = std::time::Instant::now();
            for i in 0..n {
                enc.setpoint_body(1.0, 0.5, -0.2, 0.1, i, &mut f);
                std::hint::black_box(&f);
            }
            best = best.min(t.elapsed().as_nanos() as f64 / f64::from(n));
        }
        eprintln!("setpoint_body {name}: {best:.0} ns/frame (best of 20 x {n})");
        assert!(best < 100_000.0, "{name} encode takes {best} ns");
    }
}
