//! Explanations to the GCS: STATUSTEXT on change (rate-limited, chunked), SHAP values as
//! NAMED_VALUE_FLOAT or DEBUG_FLOAT_ARRAY at the configured rate, no allocation.

use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, MavlinkReader};
use xnav_logic::gcs::{Gcs, GcsConfig, ShapOutput, NAMED_VALUE_NAMES};
use xnav_policy::ActionSet;
use xnav_proto::mav::{Encoder, OutFrame};

/// Every MAVLink 2 message in `bytes`, read by the `mavlink` crate's own reader.
fn read_all(bytes: &[u8]) -> Vec<(MavHeader, MavMessage)> {
    let mut r = MavlinkReader::new(bytes);
    let mut out = Vec::new();
    while let Ok(m) = r.read_message::<MavMessage>(mavlink::MavlinkVersion::V2) {
        out.push(m);
    }
    out
}

#[global_allocator]
static A: xnav_testkit::CountingAlloc = xnav_testkit::CountingAlloc;

const TICK: u64 = 16_667;

fn shap() -> [[f32; 14]; 3] {
    let mut s = [[0f32; 14]; 3];
    for (a, row) in s.iter_mut().enumerate() {
        for (k, v) in row.iter_mut().enumerate() {
            *v = (a * 100 + k) as f32 * 0.001;
        }
    }
    s
}

/// Run `ticks` ticks with `text(i)`; return every frame sent, decoded, with its tick.
fn run(cfg: &GcsConfig, ticks: u64, text: impl Fn(u64) -> String) -> Vec<(u64, MavMessage)> {
    let mut g = Gcs::new(cfg);
    let mut enc = Encoder::new(1, 191, (1, 1), None);
    let sh = shap();
    let mut out = Vec::new();
    for i in 0..ticks {
        let t = text(i);
        let mut bytes = Vec::new();
        g.tick(
            i * TICK,
            &t,
            ActionSet::Full,
            &sh,
            &mut enc,
            |f: &OutFrame| {
                bytes.extend_from_slice(f.as_bytes());
                true
            },
        );
        out.extend(read_all(&bytes).into_iter().map(|(_, m)| (i, m)));
    }
    out
}

fn texts(frames: &[(u64, MavMessage)]) -> Vec<(u64, String, u16, u8)> {
    frames
        .iter()
        .filter_map(|(i, m)| match m {
            MavMessage::STATUSTEXT(d) => Some((
                *i,
                d.text.to_str().expect("utf8").to_string(),
                d.id,
                d.chunk_seq,
            )),
            _ => None,
        })
        .collect()
}

#[test]
fn statustext_only_on_change_and_rate_limited() {
    let cfg = GcsConfig {
        shap: ShapOutput::Off,
        ..GcsConfig::default()
    };
    // The sentence changes at tick 0, 10 (too soon), 20 (too soon), then stays.
    let frames = run(&cfg, 300, |i| {
        match i {
            0..10 => "keep speed",
            10..20 => "slow down",
            _ => "turn left",
        }
        .to_string()
    });
    let t = texts(&frames);
    assert_eq!(t.len(), 2, "{t:?}");
    assert_eq!((t[0].0, t[0].1.as_str()), (0, "keep speed"));
    // The newest sentence goes out when the 1 s interval is over; "slow down" is skipped.
    assert_eq!(t[1].1, "turn left");
    assert_eq!(t[1].0, 60, "at 1 s");
    assert!(
        t.iter().all(|x| x.2 == 0),
        "short texts are single chunks (id 0)"
    );
}

#[test]
fn a_sentence_that_flickers_back_is_not_resent() {
    let cfg = GcsConfig {
        shap: ShapOutput::Off,
        ..GcsConfig::default()
    };
    // "keep speed" is sent; "slow down" appears for 10 ticks inside the 1 s interval and
    // goes away again: the GCS already shows "keep speed", so nothing more is sent.
    let frames = run(&cfg, 300, |i| {
        if (10..20).contains(&i) {
            "slow down"
        } else {
            "keep speed"
        }
        .to_string()
    });
    let t = texts(&frames);
    assert_eq!(t.len(), 1, "{t:?}");
}

#[test]
fn long_sentences_are_chunked_with_id_and_chunk_seq() {
    let cfg = GcsConfig {
        shap: ShapOutput::Off,
        ..GcsConfig::default()
    };
    let long = "turn right, mainly because of the angle to the goal; keep speed; climb, because of the obstacle ahead";
    assert!(long.len() > 100 && long.len() < 150);
    let frames = run(&cfg, 2, |_| long.to_string());
    let t = texts(&frames);
    assert_eq!(t.len(), 3);
    let id = t[0].2;
    assert_ne!(id, 0);
    let joined: String = t.iter().map(|x| x.1.clone()).collect();
    assert_eq!(joined, long);
    for (k, x) in t.iter().enumerate() {
        assert_eq!((x.2, x.3), (id, k as u8));
    }
    // An exact multiple of 50 bytes gets an empty terminating chunk.
    let hundred = "x".repeat(100);
    let t = texts(&run(&cfg, 1, |_| hundred.clone()));
    assert_eq!(t.len(), 3);
    assert_eq!(t[2].1, "");
}

#[test]
fn shap_named_values_at_the_configured_rate_spread_over_ticks() {
    let cfg = GcsConfig {
        statustext: false,
        shap_hz: 2.0,
        ..GcsConfig::default()
    };
    let frames = run(&cfg, 600, |_| String::new()); // 10 s
    let named: Vec<_> = frames
        .iter()
        .filter_map(|(i, m)| match m {
            MavMessage::NAMED_VALUE_FLOAT(d) => {
                Some((*i, d.name.to_str().expect("name").to_string(), d.value))
            }
            _ => None,
        })
        .collect();
    assert_eq!(named.len(), 20 * 21, "2 Hz x 10 s x 21 values");
    // never more than max_frames_per_tick in one tick
    let mut per_tick = std::collections::HashMap::new();
    for (i, _, _) in &named {
        *per_tick.entry(*i).or_insert(0) += 1;
    }
    assert!(per_tick.values().all(|&n| n <= 4));
    // values: state features verbatim, cnn = sum of the 8 CNN attributions
    let s = shap();
    let first: std::collections::HashMap<_, _> = named[..21]
        .iter()
        .map(|(_, n, v)| (n.clone(), *v))
        .collect();
    assert_eq!(first["sy_xi"], s[2][10]);
    assert_eq!(first["sv_dxy"], s[0][8]);
    assert_eq!(first["sz_yr"], s[1][13]);
    let cnn: f32 = s[1][..8].iter().sum();
    assert_eq!(first["sz_cnn"], cnn);
    for row in NAMED_VALUE_NAMES {
        for n in row {
            assert!(n.len() <= 10);
        }
    }
}

#[test]
fn shap_debug_float_array_carries_all_42() {
    let cfg = GcsConfig {
        statustext: false,
        shap: ShapOutput::DebugFloatArray,
        shap_hz: 5.0,
        ..GcsConfig::default()
    };
    let frames = run(&cfg, 120, |_| String::new()); // 2 s
    let arrays: Vec<_> = frames
        .iter()
        .filter_map(|(_, m)| match m {
            MavMessage::DEBUG_FLOAT_ARRAY(d) => Some(d.clone()),
            _ => None,
        })
        .collect();
    assert_eq!(arrays.len(), 10);
    let s = shap();
    let d = &arrays[0];
    assert_eq!(d.name.to_str().expect("name"), "xnav_shap");
    assert_eq!(d.array_id, 1);
    for (a, row) in s.iter().enumerate() {
        for (k, v) in row.iter().enumerate() {
            assert_eq!(d.data[a * 14 + k], *v);
        }
    }
}

#[test]
fn a_refusing_sink_is_counted() {
    let mut g = Gcs::new(&GcsConfig::default());
    let mut enc = Encoder::new(1, 191, (1, 1), None);
    g.tick(
        0,
        "hold altitude",
        ActionSet::Full,
        &shap(),
        &mut enc,
        |_| false,
    );
    assert!(g.frames_refused() > 0);
    assert_eq!(g.frames_sent(), 0);
}

#[test]
fn gcs_ticks_allocate_nothing() {
    for shap_out in [ShapOutput::NamedValueFloat, ShapOutput::DebugFloatArray] {
        let cfg = GcsConfig {
            shap: shap_out,
            statustext_min_interval_s: 0.1,
            shap_hz: 20.0,
            ..GcsConfig::default()
        };
        let mut g = Gcs::new(&cfg);
        let mut enc = Encoder::new(1, 191, (1, 1), None);
        let sh = shap();
        let sentences = [
            "keep speed",
            "turn right, mainly because of the angle to the goal; keep speed; climb, because of the obstacle",
        ];
        let mut n = 0usize;
        g.tick(0, sentences[0], ActionSet::Full, &sh, &mut enc, |_| true);
        let before = xnav_testkit::thread_allocs().count;
        for i in 1..20_000u64 {
            n += g.tick(
                i * TICK,
                sentences[(i / 7 % 2) as usize],
                ActionSet::Full,
                &sh,
                &mut enc,
                |f| {
                    std::hint::black_box(f);
                    true
                },
            );
        }
        assert_eq!(xnav_testkit::thread_allocs().count - before, 0);
        assert!(n > 1000);
    }
}

#[test]
fn a_height_hold_model_sends_no_vertical_values() {
    let cfg = GcsConfig {
        shap: ShapOutput::NamedValueFloat,
        shap_hz: 1.0,
        max_frames_per_tick: 20,
        ..GcsConfig::default()
    };
    let mut g = Gcs::new(&cfg);
    let mut enc = Encoder::new(1, 191, (1, 1), None);
    let mut names = Vec::new();
    let mut arrays = Vec::new();
    let sh = shap();
    for i in 0..4u64 {
        let mut bytes = Vec::new();
        g.tick(
            i * TICK,
            "",
            ActionSet::HeightHold,
            &sh,
            &mut enc,
            |f: &OutFrame| {
                bytes.extend_from_slice(f.as_bytes());
                true
            },
        );
        for (_, m) in read_all(&bytes) {
            if let MavMessage::NAMED_VALUE_FLOAT(n) = m {
                let s: String = n
                    .name
                    .iter()
                    .take_while(|c| **c != 0)
                    .map(|c| *c as char)
                    .collect();
                names.push((s, n.value));
            }
        }
    }
    assert_eq!(names.len(), 14, "{names:?}");
    assert!(names
        .iter()
        .all(|(n, _)| n.starts_with("sv_") || n.starts_with("sy_")));
    // The yaw row carries the model's second output (row 1 of the SHAP array).
    let yr = names.iter().find(|(n, _)| n == "sy_dxy").unwrap().1;
    assert!((yr - sh[1][8]).abs() < 1e-7);
    let cfg = GcsConfig {
        shap: ShapOutput::DebugFloatArray,
        ..cfg
    };
    let mut g = Gcs::new(&cfg);
    let mut bytes = Vec::new();
    g.tick(
        0,
        "",
        ActionSet::HeightHold,
        &sh,
        &mut enc,
        |f: &OutFrame| {
            bytes.extend_from_slice(f.as_bytes());
            true
        },
    );
    for (_, m) in read_all(&bytes) {
        if let MavMessage::DEBUG_FLOAT_ARRAY(d) = m {
            arrays.push(d.data);
        }
    }
    assert_eq!(arrays.len(), 1);
    assert_eq!(arrays[0][14 + 8], sh[1][8]);
    assert_eq!(arrays[0][28], 0.0, "no third row");
}
