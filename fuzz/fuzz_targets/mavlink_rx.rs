//! xnavd's MAVLink receive path: frame scanning (v1, v2, truncated, corrupted), the
//! autopilot filter, the signature and replay checks, the decoding of every message the
//! daemon uses into the vehicle snapshot, and the state features the loop computes from
//! that snapshot.
//!
//! Input: one mode byte, then the bytes from the wire.
//! - bit 0: signing on, with the test key (0x01..0x20) of the seeds;
//! - bit 1: repair CRCs and signatures before feeding (mutations then reach the decoder);
//! - bits 2-3: how the bytes arrive: 0 all at once (serial, one read), 1 a byte at a time,
//!   2 in 7-byte reads, 3 as `[u16 LE length][bytes]` datagrams (UDP: the parser is reset
//!   after each, as the link task does).
#![no_main]

use libfuzzer_sys::fuzz_target;
use xnav_fuzz::{datagrams, repair_frames, TEST_KEY};
use xnav_policy::{state_features, ActionSet, ModelMeta};
use xnavd::link::RxState;

fuzz_target!(|data: &[u8]| {
    let Some((&mode, body)) = data.split_first() else {
        return;
    };
    let key = (mode & 1 != 0).then_some(TEST_KEY);
    let repair = mode & 2 != 0;
    let mut rx = RxState::new((1, 1), key);
    let mut now = 1_000_000u64;
    let mut feed = |rx: &mut RxState, chunk: &[u8]| {
        let mut owned = chunk.to_vec();
        if repair {
            repair_frames(&mut owned, key.as_ref());
        }
        now += 10_000;
        rx.feed(&owned, now)
    };
    match (mode >> 2) & 3 {
        0 => {
            feed(&mut rx, body);
        }
        1 => body.chunks(1).for_each(|c| {
            feed(&mut rx, c);
        }),
        2 => body.chunks(7).for_each(|c| {
            feed(&mut rx, c);
        }),
        _ => {
            for d in datagrams(body) {
                feed(&mut rx, d);
                rx.reset_stream();
            }
        }
    }

    let s = rx.snapshot();
    let c = s.counters;
    // Every CRC-checked frame gets exactly one verdict.
    assert_eq!(
        c.rx_frames,
        c.rx_accepted
            + c.drop_foreign
            + c.drop_unsigned
            + c.drop_bad_signature
            + c.drop_replayed
            + c.drop_parse,
        "{c:?}"
    );
    assert!(c.rx_bytes == body.len() as u64 || (mode >> 2) & 3 == 3);
    // What the loop reads must be usable numbers: non-finite telemetry is refused.
    let t = s.telemetry;
    assert!(
        t.pos_ned.iter().chain(&t.vel_ned).all(|v| v.is_finite())
            && t.yaw.is_finite()
            && t.yaw_rate.is_finite(),
        "non-finite telemetry in the snapshot: {t:?}"
    );
    if let Some(st) = s.statustext {
        assert!(st.len as usize <= st.text.len());
        let _ = st.as_str();
    }
    if let Some(r) = s.rangefinder {
        if let Some(h) = r.height_m(now, u64::MAX) {
            assert!(h.is_finite() && h >= 0.0);
        }
    }
    let scale = ModelMeta::assumed_for_plain(ActionSet::Full).state_scale;
    let f = state_features(&t, [0.0, 0.0, -5.0], &scale);
    assert!(
        f.iter().all(|v| (0.0..=1.0).contains(v)),
        "state features outside 0..1 from finite telemetry {t:?}: {f:?}"
    );
});
