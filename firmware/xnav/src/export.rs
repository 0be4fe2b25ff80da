//! `xnav export LOG --mcap FILE`: a flight log as an MCAP file for Foxglove (or any MCAP
//! reader), so a flight and its explanation can be scrubbed through in 3-D next to the
//! autopilot's own log.
//!
//! Every message is JSON; the images, transforms, scene and log lines use Foxglove's
//! published schemas (`assets/foxglove/`, copied from foxglove-sdk), so Foxglove draws them
//! without configuration. Chunks are LZ4-compressed.
//!
//! | topic | schema | what |
//! | --- | --- | --- |
//! | `/tf` | `foxglove.FrameTransform` | `world` -> `vehicle` (position and heading) and `vehicle` -> `camera` (the optical frame) each tick |
//! | `/xnav/scene` | `foxglove.SceneUpdate` | in `world`: the goal (a sphere of the success radius) and the path flown so far; in `camera`: the nearest obstacle points the depth input saw (nearer than the model's ground-only reference image) |
//! | `/xnav/depth` | `foxglove.RawImage` (`32FC1`, 100 x 80) | the network's depth input (near = 1), on ticks that stored it |
//! | `/xnav/shap_cam/<action>` | `foxglove.RawImage` (`32FC1`, 25 x 20) | SHAP-CAM of each action (e.g. `v_xy`) |
//! | `/xnav/shap_cam_overlay/<action>` | `foxglove.RawImage` (`rgb8`, 100 x 80) | SHAP-CAM over the depth input (red: toward a larger action, blue: smaller), on ticks that stored it |
//! | `/xnav/explanation` | `xnav.Explanation` | per tick: action, reference action, head features, head SHAP, the sentence, safety, mode, command, pose, the autopilot's `time_boot_ms` |
//! | `/xnav/log` | `foxglove.Log` | the sentence whenever it changes, events (warnings for faults), episode outcomes |
//!
//! Frames: `world` is east-north-up with its origin at the log's local NED origin (so
//! Foxglove's default view is top-down, north up); `vehicle` is forward-left-up, turned
//! by the logged heading (the log holds no roll or pitch); `camera` is the optical frame
//! (x right, y down, z forward) at the vehicle's origin.
//!
//! Two clocks: each message's log time is the companion's wall clock (`start_unix_us` of
//! the log's Meta record + the record's `t_us`); its publish time is the autopilot's boot
//! clock, `time_boot_ms` of the telemetry the tick used, in nanoseconds, which is what PX4
//! ULog and ArduPilot DataFlash logs are stamped with. Events between ticks get it through
//! the last tick's offset between the two; before the first telemetry, and for harness
//! logs (no autopilot), the publish time is the log time.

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
    /// Ticks that carried the autopilot's `time_boot_ms` (their publish time is on its clock).
    pub autopilot_time_ticks: u64,
    /// The log ended early (damaged or torn file).
    pub truncated: bool,
}

/// Foxglove's published schemas (foxglove-sdk `schemas/jsonschema/`, see the README there).
const RAW_IMAGE_SCHEMA: &str = include_str!("../assets/foxglove/RawImage.json");
const LOG_SCHEMA: &str = include_str!("../assets/foxglove/Log.json");
const FRAME_TRANSFORM_SCHEMA: &str = include_str!("../assets/foxglove/FrameTransform.json");
const SCENE_UPDATE_SCHEMA: &str = include_str!("../assets/foxglove/SceneUpdate.json");

/// `xnav.Explanation`: one tick's explanation.
const EXPLANATION_SCHEMA: &str = r#"{"title":"xnav.Explanation","description":"One control tick of xnav: the policy's action, its single-pass DeepSHAP explanation and what was sent","type":"object","properties":{"tick":{"type":"integer"},"episode":{"type":"integer"},"t_us":{"type":"integer"},"autopilot_time_boot_ms":{"type":["integer","null"],"description":"the autopilot's time_boot_ms of the telemetry this tick used (null without an autopilot)"},"actions":{"type":"array","items":{"type":"string"}},"action":{"type":"array","items":{"type":"number"}},"reference_action":{"type":"array","items":{"type":"number"}},"head_features":{"type":"array","items":{"type":"number"},"description":"8 CNN features, then the 6 state features"},"head_shap":{"type":"array","items":{"type":"array","items":{"type":"number"}},"description":"[action][14 head inputs]"},"state":{"type":"array","items":{"type":"number"}},"text":{"type":"string"},"safety":{"type":"string"},"mode":{"type":"string"},"sent":{"type":"boolean"},"command":{"type":"array","items":{"type":"number"},"description":"v_xy m/s, v_z m/s down, yaw rate rad/s"},"pos_ned":{"type":"array","items":{"type":"number"}},"yaw":{"type":"number"},"goal_ned":{"type":"array","items":{"type":"number"}},"depth_min_m":{"type":"number"}}}"#;

/// Frame ids of the transforms.
pub const WORLD: &str = "world";
/// The vehicle's body frame (forward-left-up).
pub const VEHICLE: &str = "vehicle";
/// The depth camera's optical frame.
pub const CAMERA: &str = "camera";

/// The network image's field of view (deg): the D435's depth stream, which the harness's
/// camera copies; used to place the nearest obstacle points in the camera frame.
const HFOV_DEG: f32 = 87.0;
const VFOV_DEG: f32 = 58.0;
/// Nearest obstacle points placed per tick with a stored depth input.
const NEAR_POINTS: usize = 40;
/// At most this many points of the flown path in one scene message (older ones thinned).
const PATH_POINTS: usize = 600;
/// A scene message every this many ticks (and on every tick with a depth input).
const SCENE_EVERY: u64 = 6;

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
    rgb_or_float(unix_ns, frame_id, width, height, "32FC1", 4, &bytes)
}

fn rgb_or_float(
    unix_ns: u64,
    frame_id: &str,
    width: usize,
    height: usize,
    encoding: &str,
    bytes_per_px: usize,
    bytes: &[u8],
) -> Value {
    json!({
        "timestamp": stamp(unix_ns),
        "frame_id": frame_id,
        "width": width,
        "height": height,
        "encoding": encoding,
        "step": width * bytes_per_px,
        "data": base64(bytes),
    })
}

/// SHAP-CAM of one action over the depth input, as `rgb8` at the input's size: the depth
/// in grey (near = bright), each SHAP-CAM cell (4 x 4 input pixels) blended toward red
/// where it pushes the action up and blue where it pushes it down, in proportion to its
/// size against the map's largest.
pub fn cam_overlay(depth: &[f32], cam: &[f32]) -> Vec<u8> {
    use xnav_policy::{CAM_H, CAM_W, DEPTH_H, DEPTH_W};
    let scale = cam
        .iter()
        .filter(|v| v.is_finite())
        .fold(0.0f32, |m, v| m.max(v.abs()));
    let mut out = Vec::with_capacity(DEPTH_W * DEPTH_H * 3);
    for y in 0..DEPTH_H {
        for x in 0..DEPTH_W {
            let g = depth[y * DEPTH_W + x].clamp(0.0, 1.0) * 255.0;
            let c = cam[(y * CAM_H / DEPTH_H) * CAM_W + x * CAM_W / DEPTH_W];
            let a = if scale > 0.0 && c.is_finite() {
                0.75 * c.abs() / scale
            } else {
                0.0
            };
            let tint: [f32; 3] = if c >= 0.0 {
                [220.0, 30.0, 30.0]
            } else {
                [30.0, 80.0, 220.0]
            };
            for t in tint {
                out.push((g * (1.0 - a) + t * a).round() as u8);
            }
        }
    }
    out
}

/// A rotation about the z axis as a quaternion.
fn yaw_quat(angle: f32) -> Value {
    let h = 0.5 * f64::from(angle);
    json!({"x": 0.0, "y": 0.0, "z": h.sin(), "w": h.cos()})
}

fn transform(unix_ns: u64, parent: &str, child: &str, t: [f64; 3], q: Value) -> Value {
    json!({
        "timestamp": stamp(unix_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": {"x": t[0], "y": t[1], "z": t[2]},
        "rotation": q,
    })
}

/// NED (north, east, down) to the `world` frame's east-north-up.
fn enu(ned: [f32; 3]) -> [f64; 3] {
    [f64::from(ned[1]), f64::from(ned[0]), -f64::from(ned[2])]
}

/// `world` -> `vehicle` at the tick's position and heading (NED yaw, clockwise from north,
/// is a turn of pi/2 - yaw counter-clockwise from east), and `vehicle` -> `camera`: the
/// optical frame's z forward = the body's x, its x right = -y, its y down = -z.
fn transforms(unix_ns: u64, t: &TickRecord) -> Option<[Value; 2]> {
    if !t.pos_ned.iter().all(|v| v.is_finite()) || !t.yaw.is_finite() {
        return None;
    }
    let body = transform(
        unix_ns,
        WORLD,
        VEHICLE,
        enu(t.pos_ned),
        yaw_quat(std::f32::consts::FRAC_PI_2 - t.yaw),
    );
    let optical = json!({"x": -0.5, "y": 0.5, "z": -0.5, "w": 0.5});
    let cam = transform(unix_ns, VEHICLE, CAMERA, [0.0; 3], optical);
    Some([body, cam])
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Value {
    json!({"r": r, "g": g, "b": b, "a": a})
}

fn pose(p: [f64; 3]) -> Value {
    json!({"position": {"x": p[0], "y": p[1], "z": p[2]}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}})
}

/// A `foxglove.SceneEntity` with only `spheres`, `cubes` or `lines` filled.
fn entity(unix_ns: u64, frame: &str, id: &str, fill: (&str, Vec<Value>)) -> Value {
    let mut e = json!({
        "timestamp": stamp(unix_ns),
        "frame_id": frame,
        "id": id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": false,
        "metadata": [],
        "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [],
        "triangles": [], "texts": [], "models": [],
    });
    e[fill.0] = Value::Array(fill.1);
    e
}

/// How much nearer than the model's reference image (the bare ground at flight height) a
/// pixel must be to count as an obstacle: 0.05 of d_max (0.5 m at 10 m).
const ABOVE_GROUND: f32 = 0.05;

/// The nearest obstacle points of a depth input (near = 1 - d / d_max), in the optical
/// frame (m): pixels nearer than the `ground` image (the model's reference: the bare ground
/// at flight height) by [`ABOVE_GROUND`], up to [`NEAR_POINTS`], nearest first, at most one
/// per 5 x 5 pixel block so that they spread over what is near rather than pile up.
pub fn near_points(depth: &[f32], ground: Option<&[f32]>, depth_max_m: f32) -> Vec<[f64; 3]> {
    use xnav_policy::{DEPTH_H, DEPTH_W};
    const B: usize = 5;
    let mut best: Vec<(f32, usize)> = Vec::new();
    for by in (0..DEPTH_H).step_by(B) {
        for bx in (0..DEPTH_W).step_by(B) {
            let mut m: Option<(f32, usize)> = None;
            for y in by..(by + B).min(DEPTH_H) {
                for x in bx..(bx + B).min(DEPTH_W) {
                    let i = y * DEPTH_W + x;
                    let v = depth[i];
                    // 0 = no return or beyond d_max: nothing there; the ground is no obstacle.
                    let g = ground.and_then(|g| g.get(i)).copied().unwrap_or(0.0);
                    let obstacle = v.is_finite() && v > 0.0 && v > g + ABOVE_GROUND;
                    if obstacle && m.is_none_or(|(b, _)| v > b) {
                        m = Some((v, i));
                    }
                }
            }
            best.extend(m);
        }
    }
    best.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (tx, ty) = (
        (0.5 * HFOV_DEG.to_radians()).tan(),
        (0.5 * VFOV_DEG.to_radians()).tan(),
    );
    best.iter()
        .take(NEAR_POINTS)
        .map(|&(v, i)| {
            let z = f64::from((1.0 - v.min(1.0)) * depth_max_m);
            let (u, w) = ((i % DEPTH_W) as f32 + 0.5, (i / DEPTH_W) as f32 + 0.5);
            let x = (u / DEPTH_W as f32 * 2.0 - 1.0) * tx;
            let y = (w / DEPTH_H as f32 * 2.0 - 1.0) * ty;
            [f64::from(x) * z, f64::from(y) * z, z]
        })
        .collect()
}

/// The scene of one tick: goal, the path so far (thinned to [`PATH_POINTS`]) and, when
/// given, the nearest points seen.
fn scene(
    unix_ns: u64,
    goal: Option<[f64; 3]>,
    path: &[[f64; 3]],
    seen: Option<&[[f64; 3]]>,
) -> Value {
    let mut entities = Vec::new();
    if let Some(g) = goal {
        // The success radius: 2 m.
        let sphere = json!({"pose": pose(g), "size": {"x": 4.0, "y": 4.0, "z": 4.0}, "color": color(0.85, 0.1, 0.1, 0.45)});
        entities.push(entity(unix_ns, WORLD, "goal", ("spheres", vec![sphere])));
    }
    if path.len() >= 2 {
        let step = path.len().div_ceil(PATH_POINTS).max(1);
        let mut pts: Vec<Value> = path
            .iter()
            .step_by(step)
            .map(|p| json!({"x": p[0], "y": p[1], "z": p[2]}))
            .collect();
        if (path.len() - 1) % step != 0 {
            let p = path[path.len() - 1];
            pts.push(json!({"x": p[0], "y": p[1], "z": p[2]}));
        }
        let line = json!({
            "type": 0, "pose": pose([0.0; 3]), "thickness": 0.15, "scale_invariant": false,
            "points": pts, "color": color(0.1, 0.25, 0.9, 1.0), "colors": [], "indices": [],
        });
        entities.push(entity(unix_ns, WORLD, "path", ("lines", vec![line])));
    }
    if let Some(seen) = seen {
        let cubes = seen
            .iter()
            .map(|p| json!({"pose": pose(*p), "size": {"x": 0.2, "y": 0.2, "z": 0.2}, "color": color(1.0, 0.55, 0.0, 0.9)}))
            .collect();
        entities.push(entity(unix_ns, CAMERA, "nearest_seen", ("cubes", cubes)));
    }
    json!({"deletions": [], "entities": entities})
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
    transform: u16,
    scene: u16,
}

/// When a message was logged (companion wall clock) and published (autopilot boot clock,
/// or the log time without one), ns.
#[derive(Clone, Copy)]
struct Stamp {
    log_ns: u64,
    publish_ns: u64,
}

impl<W: Write + Seek> Out<W> {
    fn new(w: W) -> Result<Self> {
        let mut w = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Lz4))
            .create(w)
            .context("cannot start the MCAP file")?;
        let mut schema = |name: &str, text: &str| w.add_schema(name, "jsonschema", text.as_bytes());
        let raw_image = schema("foxglove.RawImage", RAW_IMAGE_SCHEMA)?;
        let log = schema("foxglove.Log", LOG_SCHEMA)?;
        let explanation = schema("xnav.Explanation", EXPLANATION_SCHEMA)?;
        let transform = schema("foxglove.FrameTransform", FRAME_TRANSFORM_SCHEMA)?;
        let scene = schema("foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA)?;
        Ok(Self {
            w,
            channels: BTreeMap::new(),
            seq: BTreeMap::new(),
            counts: BTreeMap::new(),
            raw_image,
            log,
            explanation,
            transform,
            scene,
        })
    }

    fn write(&mut self, topic: &str, schema: u16, at: Stamp, msg: &Value) -> Result<()> {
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
                log_time: at.log_ns,
                publish_time: at.publish_ns,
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
        "autopilot_time_boot_ms": t.autopilot_time_boot_ms,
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
    let mut depth_max_m = 10.0f32;
    let mut ground: Option<Vec<f32>> = None;
    let mut actions: Vec<String> = Vec::new();
    let mut last_text: Option<(u32, String)> = None;
    let mut last = Stamp {
        log_ns: 0,
        publish_ns: 0,
    };
    // Autopilot boot time minus log time (ns), from the last tick that had it.
    let mut boot_offset_ns: Option<i128> = None;
    let mut path: Vec<[f64; 3]> = Vec::new();
    let mut path_episode = None;
    let (mut ticks, mut autopilot_ticks) = (0u64, 0u64);
    let at = |log_ns: u64, offset: Option<i128>| Stamp {
        log_ns,
        publish_ns: offset.map_or(log_ns, |o| (log_ns as i128 + o).max(0) as u64),
    };
    for r in reader.by_ref() {
        let r = r.with_context(|| format!("reading {}", args.log.display()))?;
        match r {
            Record::Meta(m) => {
                start_unix_us = m.start_unix_us;
                depth_max_m = m
                    .model_meta
                    .get("depth_max_m")
                    .and_then(Value::as_f64)
                    .map_or(10.0, |v| v as f32);
                ground = m
                    .model_meta
                    .get("reference_depth")
                    .and_then(Value::as_array)
                    .map(|a| {
                        a.iter()
                            .filter_map(|v| v.as_f64().map(|v| v as f32))
                            .collect()
                    })
                    .filter(|g: &Vec<f32>| g.len() == xnav_policy::DEPTH_LEN);
                model_meta = m.model_meta;
                actions.clear();
                // A new file of the daemon (or a restart): its clocks start again.
                boot_offset_ns = None;
            }
            Record::Tick(t) => {
                let log_ns = (start_unix_us + t.t_us) * 1000;
                if let Some(ms) = t.autopilot_time_boot_ms {
                    boot_offset_ns = Some(i128::from(ms) * 1_000_000 - log_ns as i128);
                    autopilot_ticks += 1;
                }
                let now = at(log_ns, boot_offset_ns);
                last = now;
                ticks += 1;
                if actions.len() != t.action.len() {
                    actions = action_names(&model_meta, t.action.len());
                }
                if let Some(tf) = transforms(log_ns, &t) {
                    for m in &tf {
                        out.write("/tf", out.transform, now, m)?;
                    }
                }
                if path_episode != Some(t.episode) {
                    path.clear();
                    path_episode = Some(t.episode);
                }
                if t.pos_ned.iter().all(|v| v.is_finite()) {
                    path.push(enu(t.pos_ned));
                }
                let depth = t
                    .depth_input
                    .as_deref()
                    .filter(|d| d.len() == xnav_policy::DEPTH_LEN);
                if let Some(d) = depth {
                    let img = raw_image(
                        log_ns,
                        CAMERA,
                        xnav_policy::DEPTH_W,
                        xnav_policy::DEPTH_H,
                        d,
                    );
                    out.write("/xnav/depth", out.raw_image, now, &img)?;
                }
                for (a, cam) in t.shap_cam.iter().enumerate() {
                    if cam.len() != xnav_policy::CAM_LEN {
                        continue;
                    }
                    let name = actions
                        .get(a)
                        .cloned()
                        .unwrap_or_else(|| format!("action{a}"));
                    let img =
                        raw_image(log_ns, CAMERA, xnav_policy::CAM_W, xnav_policy::CAM_H, cam);
                    out.write(&format!("/xnav/shap_cam/{name}"), out.raw_image, now, &img)?;
                    if let Some(d) = depth {
                        let img = rgb_or_float(
                            log_ns,
                            CAMERA,
                            xnav_policy::DEPTH_W,
                            xnav_policy::DEPTH_H,
                            "rgb8",
                            3,
                            &cam_overlay(d, cam),
                        );
                        let topic = format!("/xnav/shap_cam_overlay/{name}");
                        out.write(&topic, out.raw_image, now, &img)?;
                    }
                }
                if depth.is_some() || t.tick % SCENE_EVERY == 0 {
                    let goal = t
                        .goal_ned
                        .iter()
                        .all(|v| v.is_finite())
                        .then(|| enu(t.goal_ned));
                    let seen = depth.map(|d| near_points(d, ground.as_deref(), depth_max_m));
                    let msg = scene(log_ns, goal, &path, seen.as_deref());
                    out.write("/xnav/scene", out.scene, now, &msg)?;
                }
                out.write(
                    "/xnav/explanation",
                    out.explanation,
                    now,
                    &explanation(&t, &actions),
                )?;
                let changed = last_text
                    .as_ref()
                    .is_none_or(|(ep, s)| *ep != t.episode || *s != t.text);
                if changed && !t.text.is_empty() {
                    let line = log_line(log_ns, INFO, "explanation", &t.text);
                    out.write("/xnav/log", out.log, now, &line)?;
                    last_text = Some((t.episode, t.text.clone()));
                }
            }
            Record::Event(e) => {
                let log_ns = (start_unix_us + e.t_us) * 1000;
                let level = if is_fault(&e.name, &e.detail) {
                    WARNING
                } else {
                    INFO
                };
                let line = log_line(log_ns, level, &e.name, &format!("{}: {}", e.name, e.detail));
                out.write("/xnav/log", out.log, at(log_ns, boot_offset_ns), &line)?;
            }
            Record::Episode(e) => {
                let msg = format!(
                    "episode {} (seed {}): {} after {:.1} s, path {:.1} m",
                    e.episode, e.seed, e.outcome, e.time_s, e.path_m
                );
                let line = log_line(last.log_ns, INFO, "episode", &msg);
                out.write("/xnav/log", out.log, last, &line)?;
            }
        }
    }
    let truncated = reader.stats().truncated;
    out.w.finish().context("cannot finish the MCAP file")?;
    Ok(ExportSummary {
        mcap: args.mcap.clone(),
        messages: out.counts,
        ticks,
        autopilot_time_ticks: autopilot_ticks,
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
            // The autopilot booted 5 s before the log's clock started; none on tick 0.
            autopilot_time_boot_ms: (k > 0).then(|| 6_000 + (k * 16_667 / 1000) as u32),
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
        assert_eq!(s.autopilot_time_ticks, 9);
        assert_eq!(s.messages["/xnav/depth"], 5);
        assert_eq!(s.messages["/xnav/explanation"], 10);
        assert_eq!(s.messages["/xnav/shap_cam/v_z"], 10);
        assert_eq!(s.messages["/xnav/shap_cam_overlay/v_z"], 5);
        // world -> vehicle and vehicle -> camera on every tick.
        assert_eq!(s.messages["/tf"], 20);
        // Ticks with a depth input (0, 2, 4, 6, 8), and tick 6 is also on the scene grid.
        assert_eq!(s.messages["/xnav/scene"], 5);
        // Two distinct sentences, one event, one episode.
        assert_eq!(s.messages["/xnav/log"], 4);

        let bytes = std::fs::read(&mcap_path).unwrap();
        let summary = mcap::Summary::read(&bytes)
            .unwrap()
            .expect("a summary section");
        assert!(!summary.chunk_indexes.is_empty());
        assert!(
            summary.chunk_indexes.iter().all(|c| c.compression == "lz4"),
            "LZ4 chunks"
        );
        let mut by_topic: BTreeMap<String, Vec<(u64, Value, String)>> = BTreeMap::new();
        let mut publish: BTreeMap<String, Vec<u64>> = BTreeMap::new();
        for m in mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            assert_eq!(m.channel.message_encoding, "json");
            let schema = m
                .channel
                .schema
                .as_ref()
                .expect("every channel has a schema");
            assert_eq!(schema.encoding, "jsonschema");
            // The schemas are Foxglove's published files, byte for byte.
            let published = match schema.name.as_str() {
                "foxglove.RawImage" => Some(RAW_IMAGE_SCHEMA),
                "foxglove.Log" => Some(LOG_SCHEMA),
                "foxglove.FrameTransform" => Some(FRAME_TRANSFORM_SCHEMA),
                "foxglove.SceneUpdate" => Some(SCENE_UPDATE_SCHEMA),
                _ => None,
            };
            if let Some(p) = published {
                assert_eq!(&schema.data[..], p.as_bytes(), "{}", schema.name);
            }
            let v: Value = serde_json::from_slice(&m.data).unwrap();
            publish
                .entry(m.channel.topic.clone())
                .or_default()
                .push(m.publish_time);
            by_topic.entry(m.channel.topic.clone()).or_default().push((
                m.log_time,
                v,
                schema.name.clone(),
            ));
        }
        // Publish time: the autopilot's clock (ms -> ns) from tick 1 on; tick 0 had none.
        let ex_pub = &publish["/xnav/explanation"];
        assert_eq!(ex_pub[0], by_topic["/xnav/explanation"][0].0);
        for (k, &p) in ex_pub.iter().enumerate().skip(1) {
            assert_eq!(
                p,
                (6_000 + (k as u64 * 16_667 / 1000)) * 1_000_000,
                "tick {k}"
            );
        }
        assert_eq!(
            by_topic["/xnav/explanation"][4].1["autopilot_time_boot_ms"],
            json!(6_066)
        );
        assert!(by_topic["/xnav/explanation"][0].1["autopilot_time_boot_ms"].is_null());
        // The event at tick 4's time gets tick 4's autopilot time.
        let ev = by_topic["/xnav/log"]
            .iter()
            .position(|l| l.1["name"] == "camera_stalled")
            .unwrap();
        assert_eq!(publish["/xnav/log"][ev], 6_066 * 1_000_000);

        // Transforms: the vehicle at (north k, east 0, down -5) -> ENU (0, k, 5), heading
        // 0.1 rad east of north; the camera's optical axis along the body's forward axis.
        let tf = &by_topic["/tf"];
        assert!(tf.iter().all(|m| m.2 == "foxglove.FrameTransform"));
        let body = &tf[6].1;
        assert_eq!(
            (
                body["parent_frame_id"].as_str(),
                body["child_frame_id"].as_str()
            ),
            (Some(WORLD), Some(VEHICLE))
        );
        assert_eq!(
            [
                &body["translation"]["x"],
                &body["translation"]["y"],
                &body["translation"]["z"]
            ],
            [&json!(0.0), &json!(3.0), &json!(5.0)]
        );
        let q = &body["rotation"];
        let yaw_enu = 2.0 * q["z"].as_f64().unwrap().atan2(q["w"].as_f64().unwrap());
        assert!((yaw_enu - (std::f64::consts::FRAC_PI_2 - 0.1)).abs() < 1e-6);
        assert_eq!(tf[7].1["child_frame_id"], CAMERA);

        // The scene: goal and path in `world`, the nearest points in `camera`.
        let sc = &by_topic["/xnav/scene"];
        assert!(sc.iter().all(|m| m.2 == "foxglove.SceneUpdate"));
        let ents = sc[4].1["entities"].as_array().unwrap();
        let ids: Vec<&str> = ents.iter().map(|e| e["id"].as_str().unwrap()).collect();
        assert_eq!(ids, ["goal", "path", "nearest_seen"]);
        assert_eq!(ents[0]["spheres"][0]["pose"]["position"]["y"], json!(70.0));
        assert_eq!(ents[1]["lines"][0]["points"].as_array().unwrap().len(), 9);
        assert_eq!(ents[2]["frame_id"], CAMERA);
        let pts = ents[2]["cubes"].as_array().unwrap();
        assert!(!pts.is_empty() && pts.len() <= NEAR_POINTS);

        // The overlay: rgb8 at the depth input's size.
        let ov = &by_topic["/xnav/shap_cam_overlay/v_xy"][0].1;
        assert_eq!(
            (
                ov["encoding"].as_str(),
                ov["width"].as_u64(),
                ov["step"].as_u64()
            ),
            (Some("rgb8"), Some(100), Some(300))
        );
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

#[cfg(test)]
mod geometry_tests {
    use super::*;
    use xnav_policy::{CAM_LEN, DEPTH_LEN, DEPTH_W};

    #[test]
    fn near_points_are_the_nearest_pixels_placed_by_the_camera_model() {
        // Far everywhere but one near pixel in the right of the image, row 40.
        let mut d = vec![0.0f32; DEPTH_LEN];
        d[40 * DEPTH_W + 90] = 0.8; // 2 m at d_max 10 m
        d[10 * DEPTH_W + 5] = 0.5; // 5 m, up-left
        let p = near_points(&d, None, 10.0);
        assert_eq!(p.len(), 2);
        let [x, y, z] = p[0];
        assert!((z - 2.0).abs() < 1e-5, "{p:?}");
        assert!(
            x > 0.0 && y.abs() < 0.05 * z,
            "right of the axis, at mid height: {p:?}"
        );
        let [x1, y1, z1] = p[1];
        assert!((z1 - 5.0).abs() < 1e-5 && x1 < 0.0 && y1 < 0.0, "{p:?}");
        // The edge of the image is at half the field of view.
        let mut e = vec![0.0f32; DEPTH_LEN];
        e[40 * DEPTH_W + 99] = 0.5;
        let [x, _, z] = near_points(&e, None, 10.0)[0];
        // Against a ground image: only what stands out from it.
        let mut ground = vec![0.0f32; DEPTH_LEN];
        ground[40 * DEPTH_W + 90] = 0.78; // that pixel is the ground, 0.2 m farther
        assert_eq!(
            near_points(&d, Some(&ground), 10.0).len(),
            1,
            "the ground pixel dropped"
        );
        let half = (0.5 * HFOV_DEG.to_radians() as f64).tan();
        assert!(
            (x / z - half * 99.5 / 50.0 + half).abs() < 1e-3,
            "{}",
            x / z
        );
    }

    #[test]
    fn overlay_tints_by_sign_and_keeps_depth_where_the_map_is_zero() {
        let depth = vec![0.5f32; DEPTH_LEN];
        let mut cam = vec![0.0f32; CAM_LEN];
        cam[0] = 1.0; // top-left cell: toward a larger action
        cam[CAM_LEN - 1] = -1.0; // bottom-right: smaller
        let img = cam_overlay(&depth, &cam);
        assert_eq!(img.len(), DEPTH_LEN * 3);
        let px = |x: usize, y: usize| &img[(y * DEPTH_W + x) * 3..(y * DEPTH_W + x) * 3 + 3];
        assert!(
            px(0, 0)[0] > 150 && px(0, 0)[2] < 100,
            "red: {:?}",
            px(0, 0)
        );
        assert!(
            px(99, 79)[2] > 150 && px(99, 79)[0] < 100,
            "blue: {:?}",
            px(99, 79)
        );
        assert_eq!(px(50, 40), [128, 128, 128], "grey depth elsewhere");
    }

    #[test]
    fn optical_frame_looks_along_the_body_forward_axis() {
        let t = TickRecord {
            yaw: 0.3,
            ..TickRecord::default()
        };
        let [_, cam] = transforms(0, &t).expect("finite pose");
        let q = &cam["rotation"];
        let f = |k: &str| q[k].as_f64().unwrap();
        let (qx, qy, qz, qw) = (f("x"), f("y"), f("z"), f("w"));
        let rot = |v: [f64; 3]| {
            // v' = q v q*, expanded.
            let (x, y, z) = (v[0], v[1], v[2]);
            let tx = 2.0 * (qy * z - qz * y);
            let ty = 2.0 * (qz * x - qx * z);
            let tz = 2.0 * (qx * y - qy * x);
            [
                x + qw * tx + (qy * tz - qz * ty),
                y + qw * ty + (qz * tx - qx * tz),
                z + qw * tz + (qx * ty - qy * tx),
            ]
        };
        let close = |a: [f64; 3], b: [f64; 3]| a.iter().zip(b).all(|(p, q)| (p - q).abs() < 1e-12);
        assert!(close(rot([0.0, 0.0, 1.0]), [1.0, 0.0, 0.0]), "forward");
        assert!(
            close(rot([1.0, 0.0, 0.0]), [0.0, -1.0, 0.0]),
            "image right = body right"
        );
        assert!(
            close(rot([0.0, 1.0, 0.0]), [0.0, 0.0, -1.0]),
            "image down = body down"
        );
    }
}
