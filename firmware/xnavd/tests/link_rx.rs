//! The receive side without sockets: pymavlink-made autopilot frames decode to the right
//! snapshot; corrupted, truncated and foreign input is survived and counted; signing
//! on/off/wrong key/replay.

mod link_common;

use link_common::*;
use xnav_proto::mav::frame::FrameParser;
use xnavd::link::{FrameVerdict, RxState};

fn hex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).expect("hex"))
        .collect()
}

fn vectors() -> serde_json::Value {
    serde_json::from_str(include_str!("vectors/pymavlink_vectors.json")).expect("vectors")
}

fn num(v: &serde_json::Value) -> f64 {
    v.as_f64().expect("number")
}

/// Check the snapshot against one incoming vector's fields.
fn check_decoded(rx: &RxState, msg: &str, fields: &serde_json::Value) {
    let s = rx.snapshot();
    match msg {
        "HEARTBEAT" => {
            let h = s.heartbeat.expect("heartbeat decoded");
            assert_eq!(
                u64::from(h.custom_mode),
                fields["custom_mode"].as_u64().expect("cm")
            );
            assert_eq!(
                u64::from(h.base_mode),
                fields["base_mode"].as_u64().expect("bm")
            );
            assert_eq!(
                u64::from(h.autopilot),
                fields["autopilot"].as_u64().expect("ap")
            );
            assert_eq!(
                u64::from(h.mav_type),
                fields["type"].as_u64().expect("type")
            );
            assert_eq!(
                u64::from(h.system_status),
                fields["system_status"].as_u64().expect("st")
            );
        }
        "ATTITUDE" => {
            assert_eq!(f64::from(s.telemetry.yaw), num(&fields["yaw"]));
            // Heading rate from body rates: (q sin(roll) + r cos(roll)) / cos(pitch).
            let (roll, pitch) = (num(&fields["roll"]), num(&fields["pitch"]));
            let (q, r) = (num(&fields["pitchspeed"]), num(&fields["yawspeed"]));
            let want = (q * roll.sin() + r * roll.cos()) / pitch.cos();
            assert!((f64::from(s.telemetry.yaw_rate) - want).abs() < 1e-5);
            assert!(s.attitude_us.is_some());
        }
        "LOCAL_POSITION_NED" => {
            let t = s.telemetry;
            let p = [num(&fields["x"]), num(&fields["y"]), num(&fields["z"])];
            let v = [num(&fields["vx"]), num(&fields["vy"]), num(&fields["vz"])];
            for i in 0..3 {
                assert_eq!(f64::from(t.pos_ned[i]), p[i]);
                assert_eq!(f64::from(t.vel_ned[i]), v[i]);
            }
            assert_eq!(
                u64::from(s.autopilot_time_boot_ms),
                fields["time_boot_ms"].as_u64().expect("t")
            );
        }
        "EXTENDED_SYS_STATE" => {
            let e = s.extended.expect("extended state");
            assert_eq!(
                u64::from(e.landed_state),
                fields["landed_state"].as_u64().expect("ls")
            );
        }
        "COMMAND_ACK" => {
            let a = s.ack.expect("ack");
            assert_eq!(
                u64::from(a.command),
                fields["command"].as_u64().expect("cmd")
            );
            assert_eq!(u64::from(a.result), fields["result"].as_u64().expect("res"));
        }
        "STATUSTEXT" => {
            let t = s.statustext.expect("statustext");
            assert_eq!(t.as_str(), fields["text"].as_str().expect("text"));
            assert_eq!(
                u64::from(t.severity),
                fields["severity"].as_u64().expect("sev")
            );
        }
        m => panic!("unexpected vector {m}"),
    }
}

#[test]
fn pymavlink_autopilot_frames_decode_v1_v2_and_signed() {
    let doc = vectors();
    let mut plain = RxState::new((1, 1), None);
    let mut signed = RxState::new((1, 1), Some(test_key()));
    let mut n = 0;
    for v in doc["incoming"].as_array().expect("incoming") {
        let bytes = hex(v["hex"].as_str().expect("hex"));
        let msg = v["msg"].as_str().expect("msg");
        let is_signed = v["signed"].as_bool().unwrap_or(false);
        assert_eq!(
            plain.feed(&bytes, 1000),
            1,
            "{msg} v{} accepted",
            v["version"]
        );
        check_decoded(&plain, msg, &v["fields"]);
        if is_signed {
            assert_eq!(signed.feed(&bytes, 1000), 1, "signed {msg} verifies");
            check_decoded(&signed, msg, &v["fields"]);
        } else {
            assert_eq!(signed.feed(&bytes, 1000), 0);
            assert_eq!(signed.last_verdict(), Some(FrameVerdict::Unsigned));
        }
        n += 1;
    }
    assert_eq!(n, 18);
    let c = signed.snapshot().counters;
    assert_eq!(c.rx_accepted, 4);
    assert_eq!(c.drop_unsigned, 14);
}

#[test]
fn telemetry_stamp_is_the_older_part() {
    let mut rx = RxState::new((1, 1), None);
    rx.feed(&frame(&position([1.0, 2.0, -3.0], [0.0; 3]), 1, 1, 0), 100);
    assert_eq!(rx.snapshot().telemetry_us, None, "needs both parts");
    rx.feed(&frame(&attitude(0.5, 0.1), 1, 1, 1), 250);
    assert_eq!(rx.snapshot().telemetry_us, Some(100));
    rx.feed(&frame(&position([1.0, 2.0, -3.0], [0.0; 3]), 1, 1, 2), 400);
    assert_eq!(rx.snapshot().telemetry_us, Some(250));
    assert_eq!(rx.snapshot().last_rx_us, Some(400));
}

#[test]
fn only_the_configured_autopilot_is_listened_to() {
    let mut rx = RxState::new((1, 1), None);
    // Another vehicle, a camera component on our vehicle, a GCS.
    for (sys, comp) in [(2, 1), (1, 100), (255, 190)] {
        assert_eq!(rx.feed(&frame(&hb_px4(6, 0, true), sys, comp, 0), 0), 0);
        assert_eq!(rx.last_verdict(), Some(FrameVerdict::Foreign));
    }
    assert!(rx.snapshot().heartbeat.is_none());
    assert_eq!(rx.snapshot().counters.drop_foreign, 3);
    assert_eq!(rx.feed(&frame(&hb_px4(6, 0, true), 1, 1, 0), 0), 1);
}

#[test]
fn non_finite_telemetry_is_refused() {
    let mut rx = RxState::new((1, 1), None);
    rx.feed(
        &frame(&position([f32::NAN, 0.0, 0.0], [0.0; 3]), 1, 1, 0),
        0,
    );
    assert_eq!(rx.last_verdict(), Some(FrameVerdict::Parse));
    assert!(rx.snapshot().position_us.is_none());
    rx.feed(&frame(&attitude(f32::INFINITY, 0.0), 1, 1, 1), 0);
    assert!(rx.snapshot().attitude_us.is_none());
    assert_eq!(rx.snapshot().counters.drop_parse, 2);
}

/// Found by the `mavlink_rx` fuzz target (fuzz/): an ATTITUDE whose fields are all finite
/// but whose body rates are near `f32::MAX` made the heading rate -inf, and the snapshot
/// handed the loop a non-finite yaw rate. Such a frame is refused like a non-finite one.
#[test]
fn attitude_whose_heading_rate_overflows_is_refused() {
    use mavlink::dialects::common::{MavMessage, ATTITUDE_DATA};
    let mut rx = RxState::new((1, 1), None);
    assert_eq!(rx.feed(&frame(&attitude(0.3, 0.2), 1, 1, 0), 0), 1);
    let huge = MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: 1000,
        roll: 0.7,
        pitch: 0.0,
        yaw: 0.4,
        rollspeed: 0.0,
        pitchspeed: -f32::MAX,
        yawspeed: -f32::MAX,
    });
    assert_eq!(rx.feed(&frame(&huge, 1, 1, 1), 10), 0);
    assert_eq!(rx.last_verdict(), Some(FrameVerdict::Parse));
    let t = rx.snapshot().telemetry;
    assert!(t.yaw_rate.is_finite(), "{t:?}");
    assert_eq!(t.yaw, 0.3, "the refused frame changed nothing");
}

/// A stream of good frames with damage between and inside them.
#[test]
fn corrupted_truncated_and_garbage_input_is_survived() {
    let mut rng = Rng(0x5eed_1234_abcd_0001);
    let mut stream = Vec::new();
    let mut intact = 0u64;
    let mut damaged = 0u64;
    for i in 0..2000u32 {
        let msg = match i % 4 {
            0 => hb_px4(6, 0, true),
            1 => attitude(i as f32 * 0.001, 0.1),
            2 => position([i as f32, 0.0, -5.0], [1.0, 0.0, 0.0]),
            _ => hb_apm(4, true),
        };
        let mut f = if i % 7 == 0 {
            frame_v1(&msg, 1, 1, i as u8)
        } else {
            frame(&msg, 1, 1, i as u8)
        };
        match rng.below(10) {
            // flip one bit somewhere in the frame
            0 => {
                let at = rng.below(f.len() as u64) as usize;
                f[at] ^= 1 << rng.below(8);
                damaged += 1;
            }
            // cut it short
            1 => {
                let keep = rng.below(f.len() as u64) as usize;
                f.truncate(keep);
                damaged += 1;
            }
            _ => intact += 1,
        }
        stream.extend_from_slice(&f);
        // garbage between frames, start markers included
        if rng.below(3) == 0 {
            for _ in 0..rng.below(40) {
                let b = match rng.below(8) {
                    0 => 0xFD,
                    1 => 0xFE,
                    _ => rng.next() as u8,
                };
                stream.push(b);
            }
        }
    }
    // Feed in random chunk sizes, as a serial port would deliver it.
    let mut rx = RxState::new((1, 1), None);
    let mut pos = 0;
    let mut accepted = 0u64;
    while pos < stream.len() {
        let n = (1 + rng.below(300) as usize).min(stream.len() - pos);
        accepted += rx.feed(&stream[pos..pos + n], 0) as u64;
        pos += n;
    }
    let c = rx.snapshot().counters;
    // Every intact frame is recovered, the last ones too (nothing waits behind a truncated
    // frame), and no damaged one gets through (16-bit CRC: ~1/65536 per candidate).
    assert_eq!(accepted, intact, "damaged {damaged}");
    assert!(rx.pending_bytes() < 300);
    assert!(c.drop_bad_crc > 0 && c.skipped_bytes > 0);
    assert_eq!(c.rx_bytes, stream.len() as u64);
    eprintln!("intact {intact} damaged {damaged} accepted {accepted} counters {c:?}");
}

#[test]
fn pure_noise_never_panics_and_yields_nothing_plausible() {
    let mut rng = Rng(42);
    let mut p = FrameParser::new();
    let mut frames = 0;
    for _ in 0..200 {
        let chunk: Vec<u8> = (0..1 + rng.below(2000)).map(|_| rng.next() as u8).collect();
        p.push(&chunk, |_| frames += 1);
    }
    // 16-bit CRC: random data rarely passes; never a flood.
    assert!(frames < 5, "{frames} frames out of noise");
    // Pathological inputs: only markers, max-length headers, empty pushes.
    p.push(&[0xFD; 5000], |_| frames += 1);
    p.push(&[0xFE; 5000], |_| frames += 1);
    p.push(&[0xFD, 0xFF, 0x01, 0, 0, 0, 0, 0, 0, 0], |_| frames += 1);
    p.push(&[], |_| frames += 1);
    assert!(p.pending() < 300);
}

#[test]
fn a_frame_hidden_in_a_truncated_one_is_found() {
    let good = frame(&hb_px4(6, 0, true), 1, 1, 9);
    let mut bad = frame(&attitude(1.0, 0.0), 1, 1, 8);
    bad.truncate(bad.len() - 5);
    let mut stream = bad.clone();
    stream.extend_from_slice(&good);
    let mut rx = RxState::new((1, 1), None);
    assert_eq!(rx.feed(&stream, 0), 1);
    assert!(rx.snapshot().heartbeat.is_some());
}

#[test]
fn a_truncated_frame_does_not_hold_back_the_next_one() {
    // A frame whose length byte was hit claims 255 bytes: the good frame right behind it
    // is delivered at once, not after 255 more bytes have arrived.
    let mut bad = frame(&attitude(1.0, 0.0), 1, 1, 8);
    bad[1] = 255;
    let good = frame(&hb_px4(6, 0, true), 1, 1, 9);
    let mut rx = RxState::new((1, 1), None);
    assert_eq!(rx.feed(&bad, 0), 0);
    assert_eq!(
        rx.feed(&good, 0),
        1,
        "delivered with the bytes that complete it"
    );
    assert_eq!(rx.pending_bytes(), 0);
}

#[test]
fn unknown_message_ids_are_skipped_and_counted() {
    let good = frame(&hb_px4(6, 0, true), 1, 1, 0);
    let mut unknown = good.clone();
    unknown[7] = 0x37; // message id 0xDEAD37: not in the dialect
    unknown[8] = 0xAD;
    unknown[9] = 0xDE;
    let mut stream = unknown;
    stream.extend_from_slice(&good);
    let mut rx = RxState::new((1, 1), None);
    assert_eq!(rx.feed(&stream, 0), 1);
    assert_eq!(rx.snapshot().counters.drop_unknown_msg, 1);
}

/// Regression (flown against ArduCopter SITL): messages of another dialect with frame
/// markers in their payload are rescanned byte by byte (a real frame could hide there),
/// and every marker inside counted as a bad CRC, ~2 600 a flight on a clean link. They are
/// skipped bytes now; a bad CRC is a damaged frame.
#[test]
fn markers_inside_an_unknown_message_are_not_bad_crcs() {
    let good = frame(&hb_px4(6, 0, true), 1, 1, 0);
    // A v2 frame of message id 0x00AB12 (not in the dialect), 20 payload bytes full of
    // v1 and v2 start markers, a CRC we cannot check.
    let mut unknown = vec![0xFD, 20, 0, 0, 3, 1, 1, 0x12, 0xAB, 0x00];
    for i in 0..20 {
        unknown.push(if i % 2 == 0 { 0xFD } else { 0xFE });
    }
    unknown.extend_from_slice(&[0xFD, 0xFE]);
    let mut stream = Vec::new();
    for _ in 0..10 {
        stream.extend_from_slice(&unknown);
        stream.extend_from_slice(&good);
    }
    let mut rx = RxState::new((1, 1), None);
    assert_eq!(rx.feed(&stream, 0), 10, "every heartbeat delivered");
    let c = rx.snapshot().counters;
    assert_eq!(c.drop_unknown_msg, 10);
    assert_eq!(
        c.drop_bad_crc, 0,
        "markers inside a skipped frame are no frames"
    );
}

#[test]
fn signing_on_requires_valid_fresh_signatures() {
    let key = test_key();
    let fc = signer(key, 1);
    let mut rx = RxState::new((1, 1), Some(key));

    // correctly signed: accepted
    let good = frame_signed(&hb_px4(6, 0, true), 1, 1, 0, &fc);
    assert_eq!(rx.feed(&good, 0), 1);
    // the same frame again: replay
    assert_eq!(rx.feed(&good, 0), 0);
    assert_eq!(rx.last_verdict(), Some(FrameVerdict::Replayed));
    // unsigned: dropped
    assert_eq!(rx.feed(&frame(&attitude(0.1, 0.0), 1, 1, 1), 0), 0);
    assert_eq!(rx.last_verdict(), Some(FrameVerdict::Unsigned));
    // signed with another key: dropped
    let wrong = signer([0xAA; 32], 1);
    assert_eq!(
        rx.feed(&frame_signed(&attitude(0.2, 0.0), 1, 1, 2, &wrong), 0),
        0
    );
    assert_eq!(rx.last_verdict(), Some(FrameVerdict::BadSignature));
    // a flipped signature byte (the CRC does not cover it, so only the signature check can)
    let mut tampered = frame_signed(&attitude(0.3, 0.0), 1, 1, 3, &fc);
    let n = tampered.len();
    tampered[n - 1] ^= 0x01;
    assert_eq!(rx.feed(&tampered, 0), 0);
    assert_eq!(rx.last_verdict(), Some(FrameVerdict::BadSignature));
    // and the stream continues to work
    assert_eq!(
        rx.feed(&frame_signed(&attitude(0.4, 0.0), 1, 1, 4, &fc), 0),
        1
    );
    let c = rx.snapshot().counters;
    assert_eq!(
        (
            c.rx_accepted,
            c.drop_replayed,
            c.drop_unsigned,
            c.drop_bad_signature
        ),
        (2, 1, 1, 2)
    );
    assert_eq!(rx.snapshot().telemetry.yaw, 0.4);
}

#[test]
fn a_new_signing_stream_far_in_the_past_is_refused() {
    // A stream whose first timestamp is over a minute behind our clock is a replay of an
    // old capture (MAVLink signing spec).
    let key = test_key();
    let mut enc = xnav_proto::mav::Encoder::new(
        1,
        1,
        (1, 191),
        Some(xnav_proto::mav::SigningKey::with_counter(key, 4, 1_000)),
    );
    let mut f = xnav_proto::mav::OutFrame::new();
    enc.heartbeat(
        mavlink::dialects::common::MavState::MAV_STATE_ACTIVE,
        &mut f,
    );
    let mut rx = RxState::new((1, 1), Some(key));
    assert_eq!(rx.feed(f.as_bytes(), 0), 0);
    assert_eq!(rx.last_verdict(), Some(FrameVerdict::Replayed));
}

#[test]
fn signing_off_accepts_signed_and_unsigned() {
    let fc = signer(test_key(), 1);
    let mut rx = RxState::new((1, 1), None);
    assert_eq!(
        rx.feed(&frame_signed(&hb_px4(6, 0, true), 1, 1, 0, &fc), 0),
        1
    );
    assert_eq!(rx.feed(&frame(&hb_px4(6, 0, true), 1, 1, 1), 0), 1);
}

#[test]
fn parse_throughput_is_reported() {
    let mut one = Vec::new();
    for i in 0..100u32 {
        // Full-length payloads (nonzero last fields, so no MAVLink 2 truncation): 40 bytes.
        one.extend_from_slice(&frame(&attitude(i as f32, 0.1), 1, 1, i as u8));
        one.extend_from_slice(&frame(
            &position([i as f32, 1.0, -5.0], [1.0, 0.5, -0.1]),
            1,
            1,
            i as u8,
        ));
    }
    let mut rx = RxState::new((1, 1), None);
    // Best of 20 batches (a loaded machine preempts; that is not parse time).
    let mut best = f64::MAX;
    for _ in 0..20 {
        let t = std::time::Instant::now();
        let mut n = 0;
        for _ in 0..20 {
            for chunk in one.chunks(512) {
                n += rx.feed(chunk, 0);
            }
        }
        assert_eq!(n, 200 * 20);
        best = best.min(t.elapsed().as_secs_f64() / n as f64);
    }
    let fps = 1.0 / best;
    eprintln!(
        "parsed (scan + CRC + filter + decode): {fps:.0} frames/s, {:.0} ns/frame, {:.1} MB/s",
        best * 1e9,
        one.len() as f64 / 200.0 * fps / 1e6
    );
    // 921600 baud is ~2600 such frames/s: the parser must be far faster.
    assert!(fps > 20_000.0, "{fps} frames/s");
}

#[test]
fn a_downward_distance_sensor_is_the_rangefinder_and_others_are_not() {
    use mavlink::dialects::common::{MavMessage, MavSensorOrientation, DISTANCE_SENSOR_DATA};
    let reading = |orientation, current_distance| {
        MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
            time_boot_ms: 1000,
            min_distance: 10,
            max_distance: 1200,
            current_distance,
            orientation,
            ..Default::default()
        })
    };
    let mut rx = RxState::new((1, 1), None);
    let forward = reading(MavSensorOrientation::MAV_SENSOR_ROTATION_NONE, 150);
    assert_eq!(rx.feed(&frame(&forward, 1, 1, 0), 5), 1);
    assert!(
        rx.snapshot().rangefinder.is_none(),
        "a forward sensor is no height"
    );
    let down = reading(MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270, 150);
    assert_eq!(rx.feed(&frame(&down, 1, 1, 1), 7), 1);
    let r = rx.snapshot().rangefinder.expect("downward rangefinder");
    assert_eq!(
        (r.distance_m, r.min_m, r.max_m, r.stamp_us),
        (1.5, 0.1, 12.0, 7)
    );
    assert_eq!(r.height_m(7 + 200_000, 200_000), Some(1.5));
    assert_eq!(r.height_m(7 + 200_001, 200_000), None, "stale");
    let far = reading(MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270, 1200);
    rx.feed(&frame(&far, 1, 1, 2), 9);
    let r = rx.snapshot().rangefinder.expect("rangefinder");
    assert_eq!(r.height_m(9, 200_000), None, "out of range says nothing");
}

/// 16 KB of ArduCopter SITL 4.7-dev's SERIAL0 (TCP) stream, cut at frame boundaries: 377
/// frames, 171 of common-dialect messages and 206 of ArduPilot's own (AHRS2 67, SIMSTATE
/// 66, ESC_TELEMETRY_1_TO_4 66, MEMINFO 7), whose payloads hold marker bytes.
const ARDUCOPTER_STREAM: &[u8] = include_bytes!("vectors/arducopter-serial0.bin");

#[test]
fn an_ardupilot_stream_has_no_bad_crc_and_its_own_messages_count_as_unknown() {
    for chunk in [1, 7, 512, 4096, ARDUCOPTER_STREAM.len()] {
        let mut p = FrameParser::new();
        let mut got = 0u64;
        for c in ARDUCOPTER_STREAM.chunks(chunk) {
            p.push(c, |_| got += 1);
        }
        let c = p.counters();
        assert_eq!(
            (got, c.frames, c.bad_crc),
            (171, 171, 0),
            "chunks of {chunk} bytes: {c:?}"
        );
        // Most unknown frames are counted once; a false marker inside one can wait for
        // bytes until the next good frame, and unknown frames in between are then passed
        // over uncounted (never a good one).
        assert!(
            (50..=206).contains(&c.unknown_msg),
            "chunks of {chunk}: {c:?}"
        );
    }
}

#[test]
fn a_frame_starting_inside_an_unknown_one_is_still_found() {
    // An unknown message's frame cut short by a real heartbeat: the heartbeat is found,
    // the unknown frame counted once, no bad CRC.
    let good = frame(&hb_px4(6, 0, true), 1, 1, 0);
    let mut unknown = good.clone();
    unknown[1] = 40; // claims 40 payload bytes
    unknown[7] = 178; // AHRS2: ArduPilot's dialect
    unknown.truncate(14);
    let mut stream = unknown;
    stream.extend_from_slice(&good);
    stream.extend_from_slice(&[0u8; 64]);
    let mut p = FrameParser::new();
    let mut got = 0;
    p.push(&stream, |_| got += 1);
    assert_eq!(got, 1);
    assert_eq!((p.counters().unknown_msg, p.counters().bad_crc), (1, 0));
}

#[test]
fn rc_channels_reach_the_snapshot() {
    use mavlink::dialects::common::{MavMessage, RC_CHANNELS_DATA};
    let rc = MavMessage::RC_CHANNELS(RC_CHANNELS_DATA {
        time_boot_ms: 5,
        chan1_raw: 1500,
        chan8_raw: 1900,
        chancount: 16,
        rssi: 255,
        ..RC_CHANNELS_DATA::default()
    });
    let mut rx = RxState::new((1, 1), None);
    assert_eq!(rx.feed(&frame(&rc, 1, 1, 0), 7), 1);
    let got = rx.snapshot().rc.expect("RC_CHANNELS decoded");
    assert_eq!(got.channel_us(8), Some(1900));
    assert_eq!(got.channel_us(1), Some(1500));
    assert_eq!(got.channel_us(17), None, "beyond chancount");
    assert_eq!(got.stamp_us, 7);
}
