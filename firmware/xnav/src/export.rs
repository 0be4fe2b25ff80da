//! `xnav export LOG --mcap FILE`: a flight log as an MCAP file for Foxglove (or any MCAP
//! reader), so a flight and its explanation can be scrubbed through next to other data.
//!
//! Every message is JSON with a JSON Schema; the images and log lines use Foxglove's
//! well-known schemas, so Foxglove draws them without configuration:
//!
//! | topic | schema | what |
//! | --- | --- | --- |
//! | `/xnav/depth` | `foxglove.RawImage` (`32FC1`, 100 x 80) | the network's depth input (near = 1), on ticks that stored it |
//! | `/xnav/shap_cam/<action>` | `foxglove.RawImage` (`32FC1`, 25 x 20) | SHAP-CAM of each action (e.g. `v_xy`) |
//! | `/xnav/explanation` | `xnav.Explanation` | per tick: action, reference action, head features, head SHAP, the sentence, safety, mode, command, pose |
//! | `/xnav/log` | `foxglove.Log` | the sentence whenever it changes, events (warnings for faults), episode outcomes |
//!
//! Log and publish times are the tick's time on the wall clock (`start_unix_us` of the
//! log's Meta record + the tick's `t_us`).

use std::collections::BTreeMap;
use std::io::{BufWriter, Seek, Write};
use std::path::PathBuf;

use anyhow::{Context, Result};
use serde_json::{json, Value};
use xnav_proto::record::{Record, TickRecord};
use xnav_proto::recorder::LogReader;

/// Arguments of `xnav export`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Flight log: one .xnlog file, or a directory of rotated log files.
    pub log: PathBuf,
    /// The MCAP file to write.
    #[arg(long)]
    pub mcap: PathBuf,
}

/// What was written, printed as JSON on stdout.
#[derive(Debug, serde::Serialize, PartialEq, Eq)]
pub struct ExportSummary {
    /// The MCAP file.
    pub mcap: PathBuf,
    /// Messages per topic.
    pub messages: BTreeMap<String, u64>,
    /// Ticks exported.
    pub ticks: u64,
    /// The log ended early (damaged or torn file).
    pub truncated: bool,
}

/// `foxglove.RawImage` as JSON Schema (the fields Foxglove reads).
const RAW_IMAGE_SCHEMA: &str = r#"{"title":"foxglove.RawImage","description":"A raw image","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"frame_id":{"type":"string"},"width":{"type":"integer","minimum":0},"height":{"type":"integer","minimum":0},"encoding":{"type":"string"},"step":{"type":"integer","minimum":0},"data":{"type":"string","contentEncoding":"base64"}}}"#;

/// `foxglove.Log` as JSON Schema.
const LOG_SCHEMA: &str = r#"{"title":"foxglove.Log","description":"A log message","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"level":{"type":"integer","description":"0 UNKNOWN, 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL"},"message":{"type":"string"},"name":{"type":"string"},"file":{"type":"string"},"line":{"type":"integer","minimum":0}}}"#;

/// `xnav.Explanation`: one tick's explanation.
const EXPLANATION_SCHEMA: &str = r#"{"title":"xnav.Explanation","description":"One control tick of xnav: the policy's action, its single-pass DeepSHAP explanation and what was sent","type":"object","properties":{"tick":{"type":"integer"},"episode":{"type":"integer"},"t_us":{"type":"integer"},"actions":{"type":"array","items":{"type":"string"}},"action":{"type":"array","items":{"type":"number"}},"reference_action":{"type":"array","items":{"type":"number"}},"head_features":{"type":"array","items":{"type":"number"},"description":"8 CNN features, then the 6 state features"},"head_shap":{"type":"array","items":{"type":"array","items":{"type":"number"}},"description":"[action][14 head inputs]"},"state":{"type":"array","items":{"type":"number"}},"text":{"type":"string"},"safety":{"type":"string"},"mode":{"type":"string"},"sent":{"type":"boolean"},"command":{"type":"array","items":{"type":"number"},"description":"v_xy m/s, v_z m/s down, yaw rate rad/s"},"pos_ned":{"type":"array","items":{"type":"number"}},"yaw":{"type":"number"},"goal_ned":{"type":"array","items":{"type":"number"}},"depth_min_m":{"type":"number"}}}"#;

/// Foxglove log levels.
const INFO: u8 = 2;
const WARNING: u8 = 3;

/// Standard base64 (RFC 4648, with padding): Foxglove's JSON encoding of `bytes` fields.
pub fn base64(bytes: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for c in bytes.chunks(3) {
        let n = (u32::from(c[0]) << 16)
            | (u32::from(*c.get(1).unwrap_or(&0)) << 8)
            | u32::from(*c.get(2).unwrap_or(&0));
        out.push(A[(n >> 18) as usize & 63] as char);
        out.push(A[(n >> 12) as usize & 63] as char);
        out.push(if c.len() > 1 {
            A[(n >> 6) as usize & 63] as char
        } else {
            '='
        });
        out.push(if c.len() > 2 {
            A[n as usize & 63] as char
        } else {
            '='
        });
    }
    out
}

fn stamp(unix_ns: u64) -> Value {
    json!({"sec": unix_ns / 1_000_000_000, "nsec": unix_ns % 1_000_000_000})
}

/// A `32FC1` image (row-major, little-endian f32).
fn raw_image(unix_ns: u64, frame_id: &str, width: usize, height: usize, px: &[f32]) -> Value {
    let bytes: Vec<u8> = px.iter().flat_map(|v| v.to_le_bytes()).collect();
    json!({
        "timestamp": stamp(unix_ns),
        "frame_id": frame_id,
        "width": width,
        "height": height,
        "encoding": "32FC1",
        "step": width * 4,
        "data": base64(&bytes),
    })
}

fn log_line(unix_ns: u64, level: u8, name: &str, message: &str) -> Value {
    json!({
        "timestamp": stamp(unix_ns),
        "level": level,
        "message": message,
        "name": name,
        "file": "",
        "line": 0,
    })
}

/// Events that are faults: logged as warnings (as xnavd logs them).
fn is_fault(name: &str, detail: &str) -> bool {
    matches!(
        name,
        "camera_stalled"
            | "frame_rejected"
            | "overrun"
            | "link_lost"
            | "autopilot_lost"
            | "pilot_override"
            | "failsafe_land"
            | "failsafe_rtl"
            | "records_dropped"
    ) || (name == "safety" && !detail.contains("-> nominal"))
}

struct Out<W: Write + Seek> {
    w: mcap::Writer<W>,
    channels: BTreeMap<String, u16>,
    seq: BTreeMap<u16, u32>,
    counts: BTreeMap<String, u64>,
    raw_image: u16,
    log: u16,
    explanation: u16,
}

impl<W: Write + Seek> Out<W> {
    fn new(w: W) -> Result<Self> {
        let mut w = mcap::Writer::new(w).context("cannot start the MCAP file")?;
        let raw_image = w.add_schema(
            "foxglove.RawImage",
            "jsonschema",
            RAW_IMAGE_SCHEMA.as_bytes(),
        )?;
        let log = w.add_schema("foxglove.Log", "jsonschema", LOG_SCHEMA.as_bytes())?;
        let explanation = w.add_schema(
            "xnav.Explanation",
            "jsonschema",
            EXPLANATION_SCHEMA.as_bytes(),
        )?;
        Ok(Self {
            w,
            channels: BTreeMap::new(),
            seq: BTreeMap::new(),
            counts: BTreeMap::new(),
            raw_image,
            log,
            explanation,
        })
    }

    fn write(&mut self, topic: &str, schema: u16, unix_ns: u64, msg: &Value) -> Result<()> {
        let id = match self.channels.get(topic) {
            Some(&id) => id,
            None => {
                let id = self
                    .w
                    .add_channel(schema, topic, "json", &BTreeMap::new())?;
                self.channels.insert(topic.to_string(), id);
                id
            }
        };
        let seq = self.seq.entry(id).or_insert(0);
        *seq += 1;
        let data = serde_json::to_vec(msg)?;
        self.w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: id,
                sequence: *seq,
                log_time: unix_ns,
                publish_time: unix_ns,
            },
            &data,
        )?;
        *self.counts.entry(topic.to_string()).or_insert(0) += 1;
        Ok(())
    }
}

fn action_names(model_meta: &Value, n: usize) -> Vec<String> {
    let names: Vec<String> = model_meta
        .get("actions")
        .and_then(Value::as_array)
        .map(|a| {
            a.iter()
                .filter_map(|x| x.get("name").and_then(Value::as_str).map(str::to_string))
                .collect()
        })
        .unwrap_or_default();
    if names.len() == n {
        names
    } else {
        match n {
            2 => vec!["v_xy".into(), "yaw_rate".into()],
            3 => vec!["v_xy".into(), "v_z".into(), "yaw_rate".into()],
            _ => (0..n).map(|i| format!("action{i}")).collect(),
        }
    }
}

fn explanation(t: &TickRecord, actions: &[String]) -> Value {
    json!({
        "tick": t.tick,
        "episode": t.episode,
        "t_us": t.t_us,
        "actions": actions,
        "action": t.action,
        "reference_action": t.reference_action,
        "head_features": t.head_features,
        "head_shap": t.head_shap,
        "state": t.state,
        "text": t.text,
        "safety": t.safety,
        "mode": t.mode,
        "sent": t.sent,
        "command": t.command,
        "pos_ned": t.pos_ned,
        "yaw": t.yaw,
        "goal_ned": t.goal_ned,
        "depth_min_m": t.depth_min_m,
    })
}

/// Write the MCAP file for the log at `args.log`.
pub fn export(args: &Args) -> Result<ExportSummary> {
    let mut reader = LogReader::open(&args.log)
        .with_context(|| format!("cannot read flight log {}", args.log.display()))?;
    let file = std::fs::File::create(&args.mcap)
        .with_context(|| format!("cannot create {}", args.mcap.display()))?;
    let mut out = Out::new(BufWriter::new(file))?;
    let mut start_unix_us = 0u64;
    let mut model_meta = Value::Null;
    let mut actions: Vec<String> = Vec::new();
    let mut last_text: Option<(u32, String)> = None;
    let mut last_ns = 0u64;
    let mut ticks = 0u64;
    for r in reader.by_ref() {
        let r = r.with_context(|| format!("reading {}", args.log.display()))?;
        match r {
            Record::Meta(m) => {
                start_unix_us = m.start_unix_us;
                model_meta = m.model_meta;
                actions.clear();
            }
            Record::Tick(t) => {
                let ns = (start_unix_us + t.t_us) * 1000;
                last_ns = ns;
                ticks += 1;
                if actions.len() != t.action.len() {
                    actions = action_names(&model_meta, t.action.len());
                }
                if let Some(d) = &t.depth_input {
                    if d.len() == xnav_policy::DEPTH_LEN {
                        let img = raw_image(
                            ns,
                            "xnav_depth",
                            xnav_policy::DEPTH_W,
                            xnav_policy::DEPTH_H,
                            d,
                        );
                        out.write("/xnav/depth", out.raw_image, ns, &img)?;
                    }
                }
                for (a, cam) in t.shap_cam.iter().enumerate() {
                    if cam.len() == xnav_policy::CAM_LEN {
                        let name = actions
                            .get(a)
                            .cloned()
                            .unwrap_or_else(|| format!("action{a}"));
                        let img = raw_image(
                            ns,
                            "xnav_shap_cam",
                            xnav_policy::CAM_W,
                            xnav_policy::CAM_H,
                            cam,
                        );
                        out.write(&format!("/xnav/shap_cam/{name}"), out.raw_image, ns, &img)?;
                    }
                }
                out.write(
                    "/xnav/explanation",
                    out.explanation,
                    ns,
                    &explanation(&t, &actions),
                )?;
                let changed = last_text
                    .as_ref()
                    .is_none_or(|(ep, s)| *ep != t.episode || *s != t.text);
                if changed && !t.text.is_empty() {
                    let line = log_line(ns, INFO, "explanation", &t.text);
                    out.write("/xnav/log", out.log, ns, &line)?;
                    last_text = Some((t.episode, t.text.clone()));
                }
            }
            Record::Event(e) => {
                let ns = (start_unix_us + e.t_us) * 1000;
                let level = if is_fault(&e.name, &e.detail) {
                    WARNING
                } else {
                    INFO
                };
                let line = log_line(ns, level, &e.name, &format!("{}: {}", e.name, e.detail));
                out.write("/xnav/log", out.log, ns, &line)?;
            }
            Record::Episode(e) => {
                let msg = format!(
                    "episode {} (seed {}): {} after {:.1} s, path {:.1} m",
                    e.episode, e.seed, e.outcome, e.time_s, e.path_m
                );
                let line = log_line(last_ns, INFO, "episode", &msg);
                out.write("/xnav/log", out.log, last_ns, &line)?;
            }
        }
    }
    let truncated = reader.stats().truncated;
    out.w.finish().context("cannot finish the MCAP file")?;
    Ok(ExportSummary {
        mcap: args.mcap.clone(),
        messages: out.counts,
        ticks,
        truncated,
    })
}

/// `xnav export`.
pub fn run(args: Args) -> Result<()> {
    let s = export(&args)?;
    println!("{}", serde_json::to_string(&s)?);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use xnav_policy::{CAM_LEN, DEPTH_LEN};
    use xnav_proto::record::{EpisodeRecord, EventRecord, LogMeta};
    use xnav_proto::recorder::{Writer, WriterOptions};

    fn tick(k: u64, with_depth: bool, text: &str) -> Record {
        Record::Tick(Box::new(TickRecord {
            tick: k,
            t_us: 1_000_000 + k * 16_667,
            episode: 0,
            frame_id: k as u32,
            frame_age_ms: 1.0,
            telemetry_age_ms: 2.0,
            autopilot_time_boot_ms: None,
            pos_ned: [k as f32, 0.0, -5.0],
            vel_ned: [1.0, 0.0, 0.0],
            yaw: 0.1,
            goal_ned: [70.0, 0.0, -5.0],
            state: [0.5; 6],
            depth_min_m: 3.0,
            depth_mean: 0.2,
            depth_input: with_depth.then(|| {
                (0..DEPTH_LEN)
                    .map(|i| (i % 100) as f32 / 100.0 + k as f32 * 1e-3)
                    .collect()
            }),
            action: vec![0.1, -0.2, 0.3],
            reference_action: vec![0.0, 0.0, 0.0],
            head_features: vec![0.25; 14],
            head_shap: vec![vec![0.01 * k as f32; 14]; 3],
            shap_cam: (0..3).map(|a| vec![a as f32 - 1.0; CAM_LEN]).collect(),
            text: text.into(),
            command: [1.0, 0.0, 0.1],
            sent: true,
            safety: "nominal".into(),
            mode: "navigate".into(),
            tick_us: 500,
            overrun: false,
            exact_head_shapley: None,
            exact_of_tick: None,
            policy_text: None,
            override_text: None,
        }))
    }

    fn decode_f32(b64: &str) -> Vec<f32> {
        // Inverse of `base64`, for the test only.
        const A: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
        let mut bits = 0u32;
        let mut n = 0;
        let mut out = Vec::new();
        for c in b64.bytes().filter(|&c| c != b'=') {
            bits = (bits << 6) | A.iter().position(|&x| x == c).unwrap() as u32;
            n += 6;
            if n >= 8 {
                n -= 8;
                out.push((bits >> n) as u8);
            }
        }
        out.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    }

    #[test]
    fn base64_matches_rfc4648_vectors() {
        for (i, o) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(i.as_bytes()), o);
        }
    }

    #[test]
    fn export_reads_back_with_the_mcap_crate() {
        let dir = tempfile::tempdir().unwrap();
        let logdir = dir.path().join("log");
        let mut w = Writer::create(&logdir, "t", WriterOptions::default()).unwrap();
        w.write(&Record::Meta(LogMeta {
            writer: "test".into(),
            version: "0".into(),
            model_path: "m.onnx".into(),
            model_meta: json!({"actions": [{"name": "v_xy"}, {"name": "v_z"}, {"name": "yaw_rate"}]}),
            rate_hz: 60.0,
            input_decimation: 2,
            start_unix_us: 1_700_000_000_000_000,
            world: None,
            kernels: None,
        }))
        .unwrap();
        for k in 0..10 {
            let text = if k < 6 {
                "keep speed, hold altitude, hold heading"
            } else {
                "slow down"
            };
            w.write(&tick(k, k % 2 == 0, text)).unwrap();
            if k == 4 {
                w.write(&Record::Event(EventRecord {
                    t_us: 1_000_000 + k * 16_667,
                    name: "camera_stalled".into(),
                    detail: "no frame for 1000 ms".into(),
                }))
                .unwrap();
            }
        }
        w.write(&Record::Episode(EpisodeRecord {
            episode: 0,
            seed: 7,
            outcome: "success".into(),
            time_s: 0.2,
            path_m: 9.0,
            min_obstacle_m: 3.0,
            smoothness: 0.0,
        }))
        .unwrap();
        w.finish().unwrap();

        let mcap_path = dir.path().join("out.mcap");
        let s = export(&Args {
            log: logdir,
            mcap: mcap_path.clone(),
        })
        .unwrap();
        assert_eq!(s.ticks, 10);
        assert_eq!(s.messages["/xnav/depth"], 5);
        assert_eq!(s.messages["/xnav/explanation"], 10);
        assert_eq!(s.messages["/xnav/shap_cam/v_z"], 10);
        // Two distinct sentences, one event, one episode.
        assert_eq!(s.messages["/xnav/log"], 4);

        let bytes = std::fs::read(&mcap_path).unwrap();
        let mut by_topic: BTreeMap<String, Vec<(u64, Value, String)>> = BTreeMap::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            assert_eq!(m.channel.message_encoding, "json");
            let schema = m
                .channel
                .schema
                .as_ref()
                .expect("every channel has a schema");
            assert_eq!(schema.encoding, "jsonschema");
            let v: Value = serde_json::from_slice(&m.data).unwrap();
            by_topic.entry(m.channel.topic.clone()).or_default().push((
                m.log_time,
                v,
                schema.name.clone(),
            ));
        }
        let depth = &by_topic["/xnav/depth"];
        assert_eq!(depth.len(), 5);
        let (t, img, schema) = &depth[1];
        assert_eq!(schema, "foxglove.RawImage");
        assert_eq!(*t, (1_700_000_000_000_000 + 1_000_000 + 2 * 16_667) * 1000);
        assert_eq!(
            (img["width"].as_u64(), img["height"].as_u64()),
            (Some(100), Some(80))
        );
        assert_eq!(
            (img["encoding"].as_str(), img["step"].as_u64()),
            (Some("32FC1"), Some(400))
        );
        assert_eq!(img["timestamp"]["sec"].as_u64(), Some(1_700_000_001));
        let px = decode_f32(img["data"].as_str().unwrap());
        let Record::Tick(want) = tick(2, true, "") else {
            unreachable!()
        };
        assert_eq!(
            px,
            want.depth_input.unwrap(),
            "depth pixels survive bit for bit"
        );
        let cam = &by_topic["/xnav/shap_cam/yaw_rate"][0];
        assert_eq!(
            (cam.1["width"].as_u64(), cam.1["height"].as_u64()),
            (Some(25), Some(20))
        );
        assert_eq!(
            decode_f32(cam.1["data"].as_str().unwrap()),
            vec![1.0; CAM_LEN]
        );
        let ex = &by_topic["/xnav/explanation"][3];
        assert_eq!(ex.2, "xnav.Explanation");
        assert_eq!(ex.1["tick"].as_u64(), Some(3));
        assert_eq!(ex.1["actions"][2].as_str(), Some("yaw_rate"));
        assert_eq!(
            ex.1["head_shap"][1][0].as_f64().map(|v| v as f32),
            Some(0.03)
        );
        let logs = &by_topic["/xnav/log"];
        assert!(logs.iter().all(|l| l.2 == "foxglove.Log"));
        let levels: Vec<(u64, &str)> = logs
            .iter()
            .map(|l| {
                (
                    l.1["level"].as_u64().unwrap(),
                    l.1["name"].as_str().unwrap(),
                )
            })
            .collect();
        assert_eq!(
            levels,
            [
                (2, "explanation"),
                (3, "camera_stalled"),
                (2, "explanation"),
                (2, "episode")
            ]
        );
        assert!(logs[3].1["message"].as_str().unwrap().contains("success"));
        // Bad input: one clear error naming the file.
        let e = export(&Args {
            log: dir.path().join("nope.xnlog"),
            mcap: dir.path().join("x.mcap"),
        })
        .unwrap_err();
        assert!(format!("{e:#}").contains("nope.xnlog"), "{e:#}");
    }
}
