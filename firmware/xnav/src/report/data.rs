//! Reading a flight log for the report: the records sorted into ticks, episodes and
//! events, every tick checked for the shapes the figures rely on, and the choice of the
//! episode and tick to draw.

use std::path::Path;

use anyhow::{bail, Context, Result};
use xnav_policy::{ModelMeta, CAM_LEN, CNN_FEATURES, DEPTH_LEN, HEAD_INPUTS, STATE_LEN};
use xnav_proto::record::{EpisodeRecord, EventRecord, LogMeta, Record, TickRecord};
use xnav_proto::recorder::{self, Damage};

/// Physical meaning of one action, from the model metadata (or the paper's defaults).
#[derive(Clone, Debug)]
pub struct ActionInfo {
    /// `v_xy`, `v_z`, `yaw_rate`.
    pub name: String,
    /// Unit of the physical value.
    pub unit: String,
    /// Physical value at tanh -1.
    pub low: f32,
    /// Physical value at tanh +1.
    pub high: f32,
}

impl ActionInfo {
    /// Tanh units to physical units.
    pub fn physical(&self, t: f32) -> f32 {
        self.low + (t + 1.0) * 0.5 * (self.high - self.low)
    }

    /// Axis label, e.g. `v_xy cmd (m/s)`.
    pub fn label(&self) -> String {
        format!("{} cmd ({})", self.name, self.unit)
    }
}

/// Names and ranges of a model's outputs, for axes and labels.
fn action_infos(meta: &ModelMeta) -> Vec<ActionInfo> {
    meta.actions
        .iter()
        .map(|spec| ActionInfo {
            name: spec.name.clone(),
            unit: spec.unit.clone(),
            low: spec.low,
            high: spec.high,
        })
        .collect()
}

/// The paper's action ranges, used when the log carries no usable model metadata.
fn default_actions(set: xnav_policy::ActionSet) -> Vec<ActionInfo> {
    action_infos(&ModelMeta::assumed_for_plain(set))
}

/// The paper's reference state (network units).
pub const DEFAULT_REFERENCE_STATE: [f32; STATE_LEN] = [1.0, 0.5, 0.5, 0.0, 0.5, 0.5];

/// A log read and sorted for drawing.
pub struct LogData {
    /// The first Meta record, if any.
    pub meta: Option<LogMeta>,
    /// The model metadata inside it, if it parses.
    pub model_meta: Option<ModelMeta>,
    /// Action ranges and names (model metadata, else the paper's), one per output: 3, or
    /// 2 for a height-hold model.
    pub actions: Vec<ActionInfo>,
    /// Reference state (model metadata, else the paper's).
    pub reference_state: [f32; STATE_LEN],
    /// Every tick with the expected shapes, in log order.
    pub ticks: Vec<TickRecord>,
    /// Episode outcomes.
    pub episodes: Vec<EpisodeRecord>,
    /// The world of each episode: that of the Meta record in force at its first tick.
    pub worlds: Vec<(u32, serde_json::Value)>,
    /// Events.
    pub events: Vec<EventRecord>,
    /// Files read.
    pub files: Vec<std::path::PathBuf>,
    /// The log ended early somewhere (torn tail, damaged frame).
    pub truncated: bool,
    /// Frames with bad length or CRC.
    pub bad_frames: u64,
    /// Intact frames that did not decode.
    pub undecodable: u64,
    /// Where the damage is.
    pub damage: Vec<Damage>,
    /// Ticks left out because a field had the wrong shape (with the first reason).
    pub malformed_ticks: u64,
    /// Why the first malformed tick was left out.
    pub malformed_reason: Option<String>,
}

/// Why a tick cannot be drawn, or None when all its shapes are right.
fn check_tick(t: &TickRecord) -> Option<String> {
    if t.head_features.len() != HEAD_INPUTS {
        return Some(format!(
            "tick {}: head_features has {} values, expected {HEAD_INPUTS}",
            t.tick,
            t.head_features.len()
        ));
    }
    let n = t.action.len();
    if !(2..=3).contains(&n) || t.reference_action.len() != n {
        return Some(format!(
            "tick {}: {} actions and {} reference actions, expected 2 or 3 of each",
            t.tick,
            n,
            t.reference_action.len()
        ));
    }
    if t.head_shap.len() != n || t.head_shap.iter().any(|r| r.len() != HEAD_INPUTS) {
        return Some(format!(
            "tick {}: head_shap is not {n} x {HEAD_INPUTS}",
            t.tick
        ));
    }
    if t.shap_cam.len() != n || t.shap_cam.iter().any(|r| r.len() != CAM_LEN) {
        return Some(format!("tick {}: shap_cam is not {n} x {CAM_LEN}", t.tick));
    }
    if let Some(e) = &t.exact_head_shapley {
        if e.len() != n || e.iter().any(|r| r.len() != HEAD_INPUTS) {
            return Some(format!(
                "tick {}: exact_head_shapley is not {n} x {HEAD_INPUTS}",
                t.tick
            ));
        }
    }
    if let Some(d) = &t.depth_input {
        if d.len() != DEPTH_LEN {
            return Some(format!(
                "tick {}: depth_input has {} values, expected {DEPTH_LEN}",
                t.tick,
                d.len()
            ));
        }
    }
    None
}

/// [`recorder::read_log`] with a tick counter.
fn read_counting(
    path: &Path,
    ticks_read: &mut dyn FnMut(u64),
) -> Result<recorder::LogRead, recorder::LogError> {
    let mut reader = recorder::LogReader::open(path)?;
    let mut records = Vec::new();
    let mut ticks = 0u64;
    for r in reader.by_ref() {
        let r = r?;
        if matches!(r, Record::Tick(_)) {
            ticks += 1;
            ticks_read(ticks);
        }
        records.push(r);
    }
    let s = reader.into_stats();
    Ok(recorder::LogRead {
        records,
        truncated: s.truncated,
        bad_frames: s.bad_frames,
        undecodable: s.undecodable,
        files: s.files,
        damage: s.damage,
    })
}

impl LogData {
    /// Read the log at `path` (a file or a directory of rotated files), calling
    /// `ticks_read` with the running count of tick records as they are read (a long log
    /// takes a while; the caller shows progress).
    pub fn load_with(path: &Path, ticks_read: &mut dyn FnMut(u64)) -> Result<LogData> {
        let log = read_counting(path, ticks_read)
            .with_context(|| format!("cannot read flight log {}", path.display()))?;
        let mut d = LogData {
            meta: None,
            model_meta: None,
            actions: default_actions(xnav_policy::ActionSet::Full),
            reference_state: DEFAULT_REFERENCE_STATE,
            ticks: Vec::new(),
            episodes: Vec::new(),
            worlds: Vec::new(),
            events: Vec::new(),
            files: log.files,
            truncated: log.truncated,
            bad_frames: log.bad_frames,
            undecodable: log.undecodable,
            damage: log.damage,
            malformed_ticks: 0,
            malformed_reason: None,
        };
        let mut world: Option<serde_json::Value> = None;
        for r in log.records {
            match r {
                Record::Meta(m) => {
                    world = m.world.clone();
                    if d.meta.is_none() {
                        d.meta = Some(m);
                    }
                }
                Record::Tick(t) => match check_tick(&t) {
                    None => {
                        if let Some(w) = &world {
                            if !d.worlds.iter().any(|(e, _)| *e == t.episode) {
                                d.worlds.push((t.episode, w.clone()));
                            }
                        }
                        d.ticks.push(*t)
                    }
                    Some(why) => {
                        d.malformed_ticks += 1;
                        d.malformed_reason.get_or_insert(why);
                    }
                },
                Record::Event(e) => d.events.push(e),
                Record::Episode(e) => d.episodes.push(e),
            }
        }
        if let Some(m) = &d.meta {
            if let Ok(mm) = serde_json::from_value::<ModelMeta>(m.model_meta.clone()) {
                if mm.validate().is_ok() {
                    d.actions = action_infos(&mm);
                    if mm.reference_state.len() == STATE_LEN {
                        d.reference_state.copy_from_slice(&mm.reference_state);
                    }
                    d.model_meta = Some(mm);
                }
            }
        }
        if d.model_meta.is_none() && d.ticks.first().is_some_and(|t| t.action.len() == 2) {
            // No usable metadata and a 2-action log: the paper's real-flight ranges.
            d.actions = default_actions(xnav_policy::ActionSet::HeightHold);
        }
        // Every drawn tick has the model's action count.
        let n = d.actions.len();
        let before = d.ticks.len();
        d.ticks.retain(|t| t.action.len() == n);
        if d.ticks.len() < before {
            d.malformed_ticks += (before - d.ticks.len()) as u64;
            d.malformed_reason.get_or_insert(format!(
                "ticks with another action count than the model's {n}"
            ));
        }
        if d.ticks.is_empty() {
            let mut why = format!(
                "flight log {} holds no drawable tick ({} file(s)",
                path.display(),
                d.files.len()
            );
            if d.truncated {
                why.push_str(", ends early: damaged or torn");
            }
            if let Some(r) = &d.malformed_reason {
                why.push_str(&format!(
                    ", {} malformed tick(s), first: {r}",
                    d.malformed_ticks
                ));
            }
            why.push(')');
            bail!(why);
        }
        Ok(d)
    }

    /// Episode indices present, in first-seen order.
    pub fn episode_ids(&self) -> Vec<u32> {
        let mut ids: Vec<u32> = Vec::new();
        for t in &self.ticks {
            if !ids.contains(&t.episode) {
                ids.push(t.episode);
            }
        }
        ids
    }

    /// The ticks of one episode, in order.
    pub fn episode_ticks(&self, episode: u32) -> Vec<&TickRecord> {
        self.ticks.iter().filter(|t| t.episode == episode).collect()
    }

    /// The world the episode was flown in, when the log came from the harness.
    pub fn world(&self, episode: u32) -> Option<&serde_json::Value> {
        self.worlds
            .iter()
            .find(|(e, _)| *e == episode)
            .map(|(_, w)| w)
    }

    /// The outcome record of an episode, if the log has one.
    pub fn episode_record(&self, episode: u32) -> Option<&EpisodeRecord> {
        self.episodes.iter().find(|e| e.episode == episode)
    }
}

/// What to draw in the local figures.
pub struct Selection {
    /// The episode of the strip, traces and trajectory.
    pub episode: u32,
    /// Index into `LogData::ticks` of the tick of the per-tick figures.
    pub tick_index: usize,
    /// Index into `LogData::ticks` of the tick whose depth image is shown with it (the
    /// tick itself when it carries one, else the nearest one of its episode that does).
    pub depth_index: Option<usize>,
    /// How the tick was chosen, for the page.
    pub why: String,
}

/// Pick the episode (given, the one of the given tick, or the first) and the tick (given,
/// or the one of that episode where the depth image drove the command most, among ticks
/// with a stored depth image and, when there are any, at least 1 m from any obstacle).
pub fn select(d: &LogData, tick: Option<u64>, episode: Option<u32>) -> Result<Selection> {
    let ids = d.episode_ids();
    if let Some(e) = episode {
        if !ids.contains(&e) {
            bail!("episode {e} is not in the log (episodes: {})", list(&ids));
        }
    }
    let (tick_index, why) = match tick {
        Some(n) => {
            let idx = d
                .ticks
                .iter()
                .position(|t| t.tick == n && episode.is_none_or(|e| t.episode == e));
            let Some(idx) = idx else {
                let ticks: Vec<&TickRecord> = match episode {
                    Some(e) => d.episode_ticks(e),
                    None => d.ticks.iter().collect(),
                };
                let lo = ticks.iter().map(|t| t.tick).min().unwrap_or(0);
                let hi = ticks.iter().map(|t| t.tick).max().unwrap_or(0);
                let scope = episode.map_or(String::new(), |e| format!(" of episode {e}"));
                bail!("tick {n} is not in the log{scope} (ticks {lo}..={hi})");
            };
            (idx, format!("tick {n} as asked (--tick)"))
        }
        None => {
            let e = episode.unwrap_or(ids[0]);
            let in_ep: Vec<usize> = (0..d.ticks.len())
                .filter(|&i| d.ticks[i].episode == e)
                .collect();
            let with_depth: Vec<usize> = in_ep
                .iter()
                .copied()
                .filter(|&i| d.ticks[i].depth_input.is_some())
                .collect();
            let pool = if with_depth.is_empty() {
                in_ep
            } else {
                with_depth
            };
            // Outside the crash distance when possible: inside an obstacle the image is
            // one grey wall and explains little.
            let clear: Vec<usize> = pool
                .iter()
                .copied()
                .filter(|&i| d.ticks[i].depth_min_m.is_nan() || d.ticks[i].depth_min_m >= CLEAR_M)
                .collect();
            let pool = if clear.is_empty() { pool } else { clear };
            let &i = pool
                .iter()
                .max_by(|&&a, &&b| {
                    image_attribution(&d.ticks[a]).total_cmp(&image_attribution(&d.ticks[b]))
                })
                .expect("every episode id comes from a tick");
            let t = &d.ticks[i];
            (
                i,
                format!(
                    "tick {} chosen: where the depth image drove the command most (|SHAP| of the CNN features {}, nearest obstacle {} m){}",
                    t.tick,
                    super::draw::fmt_num(image_attribution(t)),
                    super::draw::fmt_num(t.depth_min_m),
                    if t.depth_input.is_some() { "" } else { "; no tick of this episode has a stored depth image" }
                ),
            )
        }
    };
    let t = &d.ticks[tick_index];
    let episode = t.episode;
    let depth_index = if t.depth_input.is_some() {
        Some(tick_index)
    } else {
        d.ticks
            .iter()
            .enumerate()
            .filter(|(_, o)| o.episode == episode && o.depth_input.is_some())
            .min_by_key(|(_, o)| o.tick.abs_diff(t.tick))
            .map(|(i, _)| i)
    };
    Ok(Selection {
        episode,
        tick_index,
        depth_index,
        why,
    })
}

/// Nearest depth (m) under which the default tick is not taken (the paper's crash distance).
const CLEAR_M: f32 = 1.0;

/// How much the depth image drove the command: sum of |SHAP| of the 8 CNN features over
/// the three actions (non-finite values count 0).
pub fn image_attribution(t: &TickRecord) -> f32 {
    t.head_shap
        .iter()
        .flat_map(|r| r[..CNN_FEATURES].iter())
        .filter(|v| v.is_finite())
        .map(|v| v.abs())
        .sum()
}

fn list(ids: &[u32]) -> String {
    let v: Vec<String> = ids.iter().map(|i| i.to_string()).collect();
    v.join(", ")
}
