//! `xnav replay LOG [--model M]`: re-run the policy on a flight log's recorded inputs and
//! check that it reproduces the recorded actions and explanations bit for bit.
//!
//! Every tick that carries its 80x100 `depth_input` (the recorder's `input_decimation`
//! grid; 1 = every tick) is re-explained from that input and the recorded `state`, and
//! compared with `f32::to_bits` equality: `action`, `reference_action`, `head_features`,
//! `head_shap`, `shap_cam`, and the sentence. The policy's own sentence is what is compared:
//! its own field (`policy_text`), or in older logs, which only have the sentence as shown,
//! the part after `"; policy: "` on ticks the safety supervisor overrode. Ticks without an input are counted and skipped.
//!
//! The model is the one the log names (`Meta.model_path`) unless `--model` says otherwise;
//! the inner-loop kernels are the ones the log's writer used when it says (`Meta.kernels`,
//! which `xnavd` and `sim-harness eval` write; older logs named them in `Meta.version`, e.g.
//! "(kernels Fused)"): fused multiply-add and separate multiply-add round differently, and
//! bit-for-bit means the same arithmetic.
//!
//! Output (stdout), one JSON object:
//! ```json
//! {"log": "...", "model": "...", "kernels": "fused", "model_meta_matches": true,
//!  "ticks": 600, "checked": 100, "skipped_no_input": 500,
//!  "agree": 100, "disagree": 0,
//!  "fields": {"action": 0, "reference_action": 0, "head_features": 0, "head_shap": 0,
//!             "shap_cam": 0, "text": 0},
//!  "max_abs_diff": {"action": 0.0, ...},
//!  "first_mismatch": null, "bit_exact": true,
//!  "log_truncated": false, "damaged_frames": 0}
//! ```
//! Exit 0 when every checked tick agrees (and at least one was checked); otherwise the
//! JSON is still printed, and the exit is 1 with the reason on stderr.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use serde::Serialize;
use xnav_policy::{DepthImage, Explanation, Kernels, Policy, StateVec, DEPTH_LEN, STATE_LEN};
use xnav_proto::record::{Record, TickRecord};
use xnav_proto::recorder::read_log;

/// Arguments of `xnav replay`.
#[derive(clap::Args)]
pub struct Args {
    /// The flight log: one `.xnlog` file or a directory of rotated files.
    log: PathBuf,
    /// The ONNX actor to re-run (default: the model the log names).
    #[arg(long)]
    model: Option<PathBuf>,
}

const FIELDS: [&str; 6] = [
    "action",
    "reference_action",
    "head_features",
    "head_shap",
    "shap_cam",
    "text",
];

#[derive(Serialize)]
struct Mismatch {
    tick: u64,
    field: &'static str,
    index: usize,
    recorded: serde_json::Value,
    replayed: serde_json::Value,
}

#[derive(Serialize)]
struct Report {
    log: String,
    model: String,
    kernels: String,
    model_meta_matches: bool,
    ticks: u64,
    checked: u64,
    skipped_no_input: u64,
    agree: u64,
    disagree: u64,
    fields: BTreeMap<&'static str, u64>,
    max_abs_diff: BTreeMap<&'static str, f64>,
    first_mismatch: Option<Mismatch>,
    bit_exact: bool,
    log_truncated: bool,
    damaged_frames: u64,
}

/// Compare two float slices bit for bit; returns (first differing index, max |diff|).
fn compare(rec: &[f32], got: &[f32]) -> (Option<usize>, f64) {
    let mut first = None;
    let mut max = 0f64;
    if rec.len() != got.len() {
        return (Some(rec.len().min(got.len())), f64::INFINITY);
    }
    for (i, (a, b)) in rec.iter().zip(got).enumerate() {
        if a.to_bits() != b.to_bits() {
            first.get_or_insert(i);
            let d = (*a as f64 - *b as f64).abs();
            max = max.max(if d.is_nan() { f64::INFINITY } else { d });
        }
    }
    (first, max)
}

fn json_f32(v: f32) -> serde_json::Value {
    if v.is_finite() {
        serde_json::json!(v)
    } else {
        serde_json::json!(v.to_string())
    }
}

/// The policy's own sentence of a recorded tick (its own field, or split from the joined
/// sentence of an older log).
fn policy_part(t: &TickRecord) -> &str {
    t.policy_sentence()
}

/// Kernels named in an older writer's version string, e.g. `0.1.0 (kernels Fused)` (logs
/// from before the `kernels` field).
fn kernels_from_version(v: &str) -> Option<Kernels> {
    let rest = &v[v.find("kernels ")? + "kernels ".len()..];
    let word: String = rest
        .chars()
        .take_while(|c| c.is_ascii_alphabetic())
        .collect();
    Kernels::from_name(&word)
}

/// Run `xnav replay`.
pub fn run(args: Args) -> Result<()> {
    let log = read_log(&args.log).with_context(|| format!("reading {}", args.log.display()))?;
    let meta = log.records.iter().find_map(|r| match r {
        Record::Meta(m) => Some(m),
        _ => None,
    });
    let model_path = match (&args.model, meta) {
        (Some(m), _) => m.clone(),
        (None, Some(m)) if !m.model_path.is_empty() => PathBuf::from(&m.model_path),
        _ => bail!(
            "{}: the log names no model; give one with --model",
            args.log.display()
        ),
    };
    let mut policy = Policy::load(&model_path)
        .map_err(|e| anyhow::anyhow!("model {}: {e}", model_path.display()))?;
    let logged = meta.and_then(|m| {
        m.kernels
            .as_deref()
            .and_then(Kernels::from_name)
            .or_else(|| kernels_from_version(&m.version))
    });
    if let Some(k) = logged {
        policy.set_kernels(k);
        if policy.kernels() != k {
            eprintln!(
                "xnav: warning: the log was written with {k:?} kernels, this CPU runs {:?}: results may differ in the last bits",
                policy.kernels()
            );
        }
    }
    let model_meta_matches =
        meta.is_none_or(|m| serde_json::to_value(policy.meta()).is_ok_and(|v| v == m.model_meta));

    let mut expl = Explanation::new();
    let mut depth: Box<DepthImage> = Box::new([0.0; DEPTH_LEN]);
    let mut fields: BTreeMap<&'static str, u64> = FIELDS.iter().map(|f| (*f, 0)).collect();
    let mut max_abs: BTreeMap<&'static str, f64> = FIELDS[..5].iter().map(|f| (*f, 0.0)).collect();
    let (mut ticks, mut checked, mut skipped, mut agree, mut disagree) =
        (0u64, 0u64, 0u64, 0u64, 0u64);
    let mut first: Option<Mismatch> = None;

    for rec in &log.records {
        let Record::Tick(t) = rec else { continue };
        ticks += 1;
        let Some(input) = t.depth_input.as_deref() else {
            skipped += 1;
            continue;
        };
        if input.len() != DEPTH_LEN {
            bail!(
                "tick {}: depth_input has {} values, expected {DEPTH_LEN}",
                t.tick,
                input.len()
            );
        }
        depth.copy_from_slice(input);
        let state: StateVec = t.state;
        debug_assert_eq!(state.len(), STATE_LEN);
        policy.explain(&depth, &state, &mut expl);
        checked += 1;

        let flat = |rows: &[Vec<f32>]| rows.iter().flatten().copied().collect::<Vec<f32>>();
        let n = expl.set.len();
        let got_shap: Vec<f32> = expl.head_shap[..n].iter().flatten().copied().collect();
        let got_cam: Vec<f32> = expl.shap_cam[..n].iter().flatten().copied().collect();
        let rec_shap = flat(&t.head_shap);
        let rec_cam = flat(&t.shap_cam);
        let pairs: [(&'static str, &[f32], &[f32]); 5] = [
            ("action", &t.action, &expl.action[..n]),
            (
                "reference_action",
                &t.reference_action,
                &expl.reference_action[..n],
            ),
            ("head_features", &t.head_features, &expl.head_features),
            ("head_shap", &rec_shap, &got_shap),
            ("shap_cam", &rec_cam, &got_cam),
        ];
        let mut ok = true;
        for (name, r, g) in pairs {
            let (idx, d) = compare(r, g);
            if let Some(i) = idx {
                ok = false;
                *fields.get_mut(name).unwrap_or(&mut 0) += 1;
                if let Some(m) = max_abs.get_mut(name) {
                    *m = m.max(d);
                }
                if first.is_none() {
                    first = Some(Mismatch {
                        tick: t.tick,
                        field: name,
                        index: i,
                        recorded: r.get(i).map_or(serde_json::Value::Null, |v| json_f32(*v)),
                        replayed: g.get(i).map_or(serde_json::Value::Null, |v| json_f32(*v)),
                    });
                }
            }
        }
        let rec_text = policy_part(t);
        if rec_text != expl.text.as_str() {
            ok = false;
            *fields.get_mut("text").unwrap_or(&mut 0) += 1;
            if first.is_none() {
                first = Some(Mismatch {
                    tick: t.tick,
                    field: "text",
                    index: 0,
                    recorded: serde_json::json!(rec_text),
                    replayed: serde_json::json!(expl.text.as_str()),
                });
            }
        }
        if ok {
            agree += 1;
        } else {
            disagree += 1;
        }
    }

    let report = Report {
        log: args.log.display().to_string(),
        model: model_path.display().to_string(),
        kernels: format!("{:?}", policy.kernels()).to_ascii_lowercase(),
        model_meta_matches,
        ticks,
        checked,
        skipped_no_input: skipped,
        agree,
        disagree,
        fields,
        max_abs_diff: max_abs,
        first_mismatch: first,
        bit_exact: checked > 0 && disagree == 0,
        log_truncated: log.truncated,
        damaged_frames: log.bad_frames + log.undecodable,
    };
    println!("{}", serde_json::to_string_pretty(&report)?);
    if checked == 0 {
        bail!(
            "{}: no tick carries depth_input ({} ticks); record with recorder.input_decimation = 1",
            args.log.display(),
            ticks
        );
    }
    if disagree > 0 {
        bail!("{disagree} of {checked} replayed ticks differ from the log");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernels_are_read_from_the_writer_version() {
        assert_eq!(
            kernels_from_version("0.1.0 (kernels Fused)"),
            Some(Kernels::Fused)
        );
        assert_eq!(
            kernels_from_version("0.1.0 (kernels Portable)"),
            Some(Kernels::Portable)
        );
        assert_eq!(kernels_from_version("0.1.0"), None);
    }

    #[test]
    fn the_policy_sentence_is_found_behind_the_override_clause() {
        let mut t = TickRecord {
            safety: "nominal".into(),
            text: "speed up".into(),
            ..Default::default()
        };
        assert_eq!(policy_part(&t), "speed up");
        t.safety = "depth_stale".into();
        t.text = "holding: depth frame stale (230 ms); policy: speed up".into();
        assert_eq!(policy_part(&t), "speed up");
    }

    fn test_model() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models/test-actor.onnx")
    }

    /// A log written the way xnavd writes it: ticks explained by the policy, one of them
    /// overridden by the supervisor, one without input.
    fn write_log(dir: &std::path::Path, tamper: bool) {
        write_log_with(dir, tamper, Kernels::best())
    }

    fn write_log_with(dir: &std::path::Path, tamper: bool, kernels: Kernels) {
        use xnav_proto::record::LogMeta;
        use xnav_proto::recorder::{Writer, WriterOptions};
        let mut policy = Policy::load(&test_model()).unwrap();
        policy.set_kernels(kernels);
        let mut w = Writer::create(dir, "t", WriterOptions::default()).unwrap();
        w.write(&Record::Meta(LogMeta {
            writer: "xnavd".into(),
            version: "0.1.0".into(),
            model_path: test_model().display().to_string(),
            model_meta: serde_json::to_value(policy.meta()).unwrap(),
            rate_hz: 60.0,
            input_decimation: 1,
            start_unix_us: 0,
            world: None,
            kernels: Some(policy.kernels().name().into()),
        }))
        .unwrap();
        let mut expl = Explanation::new();
        for k in 0..6u64 {
            let depth: Box<DepthImage> = Box::new(std::array::from_fn(|i| {
                ((i as u64 * 7 + k * 13) % 100) as f32 / 100.0
            }));
            let state: StateVec = std::array::from_fn(|i| ((i as u64 + k) % 10) as f32 / 10.0);
            policy.explain(&depth, &state, &mut expl);
            let mut t = TickRecord {
                tick: k,
                state,
                depth_input: (k != 3).then(|| depth.to_vec()),
                action: expl.actions().to_vec(),
                reference_action: expl.reference_action[..expl.set.len()].to_vec(),
                head_features: expl.head_features.to_vec(),
                head_shap: expl.head_shap.iter().map(|r| r.to_vec()).collect(),
                shap_cam: expl.shap_cam.iter().map(|r| r.to_vec()).collect(),
                text: expl.text.to_string(),
                safety: "nominal".into(),
                ..Default::default()
            };
            if k == 2 {
                t.safety = "depth_stale".into();
                t.text = format!(
                    "holding: depth frame stale (230 ms){}{}",
                    xnav_proto::record::POLICY_MARKER,
                    expl.text
                );
            }
            if tamper && k == 4 {
                t.head_shap[1][5] = f32::from_bits(t.head_shap[1][5].to_bits() ^ 1);
            }
            w.write(&Record::Tick(Box::new(t))).unwrap();
        }
        w.finish().unwrap();
    }

    #[test]
    fn a_log_replays_bit_for_bit_and_a_flipped_bit_is_found() {
        let dir = tempfile::tempdir().unwrap();
        write_log(dir.path(), false);
        run(Args {
            log: dir.path().to_path_buf(),
            model: None,
        })
        .expect("replays bit for bit");

        let dir = tempfile::tempdir().unwrap();
        write_log(dir.path(), true);
        let e = run(Args {
            log: dir.path().to_path_buf(),
            model: Some(test_model()),
        })
        .expect_err("one bit flipped");
        assert!(e.to_string().contains("1 of 5"), "{e}");
    }

    #[test]
    fn the_logged_kernels_are_the_ones_replayed() {
        // Written with the portable kernels on a CPU whose best are fused (where it has
        // them): replayed bit for bit only if the log's `kernels` field is honoured.
        let dir = tempfile::tempdir().unwrap();
        write_log_with(dir.path(), false, Kernels::Portable);
        run(Args {
            log: dir.path().to_path_buf(),
            model: None,
        })
        .expect("replays bit for bit with the logged kernels");
        assert_eq!(Kernels::from_name("Fused"), Some(Kernels::Fused));
        assert_eq!(
            Kernels::from_name(Kernels::Portable.name()),
            Some(Kernels::Portable)
        );
        assert_eq!(Kernels::from_name("avx512"), None);
    }

    #[test]
    fn comparison_is_bitwise() {
        assert_eq!(compare(&[1.0, 2.0], &[1.0, 2.0]).0, None);
        assert_eq!(compare(&[0.0], &[-0.0]).0, Some(0));
        assert_eq!(compare(&[f32::NAN], &[f32::NAN]).0, None);
        let (i, d) = compare(&[1.0, 2.0], &[1.0, 2.5]);
        assert_eq!((i, d), (Some(1), 0.5));
    }
}
