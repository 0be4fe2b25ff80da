//! What a flight left behind ([`Flown`]): ticks lined up with the setpoints the vehicle received, and the invariants every flight must keep.

use crate::*;
use std::collections::BTreeMap;
use std::io::Write as _;
use std::path::PathBuf;
use std::process::ExitStatus;
use xnav_proto::fc::FcLine;
use xnav_proto::record::{EventRecord, Record, TickRecord};

/// Where frame-to-setpoint time went ([`Flown::latency_stages`]): (p50, p99) in ms.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LatencyStages {
    /// Setpoints matched to a tick.
    pub n: usize,
    /// Frame received by the daemon to its tick starting.
    pub wait_ms: (f64, f64),
    /// The tick's work.
    pub work_ms: (f64, f64),
    /// Tick's end to the vehicle's arrival.
    pub send_ms: (f64, f64),
}

impl std::fmt::Display for LatencyStages {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "received to tick p50 {:.2} p99 {:.2} ms, tick p50 {:.2} p99 {:.2} ms, tick end to arrival p50 {:.2} p99 {:.2} ms ({} setpoints)",
            self.wait_ms.0, self.wait_ms.1, self.work_ms.0, self.work_ms.1, self.send_ms.0, self.send_ms.1, self.n
        )
    }
}

/// Everything one flight left behind, parsed.
pub struct Flown {
    /// Test name.
    pub name: String,
    /// Its run directory.
    pub dir: PathBuf,
    /// `sim-harness fly` exit status.
    pub status: ExitStatus,
    /// Wall time of the whole run (s).
    pub wall_s: f64,
    /// The summary line (JSON).
    pub summary: serde_json::Value,
    /// `episode-0.json`.
    pub episode: serde_json::Value,
    /// Setpoints in arrival order.
    pub setpoints: Vec<Setpoint>,
    /// Vehicle mode changes.
    pub modes: Vec<ModeChange>,
    /// Commands received by the vehicle.
    pub commands: Vec<CommandRec>,
    /// Emulator notes.
    pub notes: Vec<Note>,
    /// The daemon's stderr.
    pub daemon_log: String,
    /// The harness's stderr.
    pub harness_log: String,
    /// The daemon's flight log, every record.
    pub records: Vec<Record>,
    /// Whether the flight log ended early (a torn last frame).
    pub log_truncated: bool,
    /// Script time zero on the harness clock (the daemon's first HEARTBEAT).
    pub t0: f64,
    /// Harness time = daemon tick time (s) + this.
    pub clock_offset_s: Option<f64>,
    /// For each setpoint, the index in [`Flown::ticks`] of the tick that made it.
    pub tick_of_setpoint: Vec<Option<usize>>,
    /// The flight log is expected to cover the whole flight (false when a test limits the
    /// recorder on purpose): then most setpoints must match a tick.
    pub full_log: bool,
    ticks_idx: Vec<usize>,
}

impl Flown {
    pub(crate) fn read(name: String, dir: PathBuf, status: ExitStatus, wall_s: f64) -> Flown {
        let text = |p: &str| std::fs::read_to_string(dir.join(p)).unwrap_or_default();
        let harness_log = text("harness.stderr");
        let stdout = text("harness.stdout");
        let summary = stdout
            .lines()
            .rev()
            .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .unwrap_or(serde_json::Value::Null);
        let episode: serde_json::Value =
            serde_json::from_str(&text("episode-0.json")).unwrap_or_default();
        let (mut setpoints, mut modes, mut commands, mut notes) = (vec![], vec![], vec![], vec![]);
        for line in text("episode-0.fc.jsonl").lines() {
            let v: serde_json::Value = match serde_json::from_str(line) {
                Ok(v) => v,
                Err(_) => continue,
            };
            match serde_json::from_value(v).expect("fc.jsonl record") {
                FcLine::Setpoint(s) => setpoints.push(s),
                FcLine::Mode(m) => modes.push(m),
                FcLine::Command(c) => commands.push(c),
                FcLine::Note(n) => notes.push(n),
                FcLine::Other => {}
            }
        }
        let daemon_log = text("episode-0.xnavd.log");
        let (records, log_truncated) =
            match xnav_proto::recorder::read_log(dir.join("episode-0.recorder")) {
                Ok(l) => (l.records, l.truncated),
                Err(_) => (Vec::new(), false),
            };
        let t0 = episode["companion_seen_at_s"].as_f64().unwrap_or(0.0);
        let mut f = Flown {
            name,
            dir,
            status,
            wall_s,
            summary,
            episode,
            setpoints,
            modes,
            commands,
            notes,
            daemon_log,
            harness_log,
            records,
            log_truncated,
            t0,
            clock_offset_s: None,
            tick_of_setpoint: Vec::new(),
            full_log: true,
            ticks_idx: Vec::new(),
        };
        f.ticks_idx = f
            .records
            .iter()
            .enumerate()
            .filter(|(_, r)| matches!(r, Record::Tick(_)))
            .map(|(i, _)| i)
            .collect();
        f.align();
        f
    }

    /// Pair setpoints with the ticks that made them: the daemon stamps each setpoint with
    /// `time_boot_ms`, a constant offset from its tick clock; the offset is the median over
    /// the first setpoints paired in order; every setpoint is then matched to the sent tick
    /// within 3 ms. The harness clock offset follows from the arrival times.
    fn align(&mut self) {
        let sent: Vec<usize> = (0..self.ticks_idx.len())
            .filter(|&i| self.tick(i).sent)
            .collect();
        self.tick_of_setpoint = vec![None; self.setpoints.len()];
        if sent.is_empty() || self.setpoints.is_empty() {
            return;
        }
        // A setpoint's `time_boot_ms` is its tick's release time in ms. The daemon logs it
        // against its tick clock once (`clock_sync`, both from the same release time): the
        // offset. Without it, the smallest difference over the first setpoints paired in
        // order (wrong by a tick if an early setpoint was superseded by the next tick's
        // before the link wrote it: latest wins).
        let n = sent.len().min(self.setpoints.len()).min(200);
        let synced = xnav_proto::record::clock_sync_offset_ms(&self.records);
        let c = synced.unwrap_or_else(|| {
            (0..n)
                .map(|k| {
                    self.setpoints[k].time_boot_ms as f64 - self.tick(sent[k]).t_us as f64 / 1000.0
                })
                .fold(f64::INFINITY, f64::min)
        });
        let times: Vec<f64> = sent
            .iter()
            .map(|&i| self.tick(i).t_us as f64 / 1000.0)
            .collect();
        let mut offs = Vec::new();
        for (si, sp) in self.setpoints.iter().enumerate() {
            // The tick that made it: the last one released before it was encoded (1 ms for
            // the truncation of `time_boot_ms`); when a slow tick's encode came close to
            // the next release, the one of the last three that commanded exactly this.
            let want = sp.time_boot_ms as f64 - c + 1.0;
            // Made after the log's last tick (a recorder that stopped early): no tick.
            if times.last().is_some_and(|&t| want > t + 50.0) {
                continue;
            }
            let k = times.partition_point(|&t| t <= want);
            // Past the last logged tick (a log cut short), a tick can only have made it
            // during its own work: release + work time (+2 ms for stamp truncation and the
            // offset's estimate); a setpoint whose tick is not in the log stays unmatched.
            let last = times.len();
            let cands: Vec<usize> = [k.checked_sub(1), k.checked_sub(2), k.checked_sub(3)]
                .into_iter()
                .flatten()
                .filter(|&j| {
                    let late = want - times[j];
                    late <= 250.0
                        && (k < last || late <= self.tick(sent[j]).tick_us as f64 / 1000.0 + 2.0)
                })
                .collect();
            let same = |j: usize| {
                let c = self.tick(sent[j]).command;
                c[0] == sp.vel[0] && c[1] == sp.vel[2] && c[2] == sp.yaw_rate
            };
            let best = cands
                .iter()
                .copied()
                .find(|&j| same(j))
                .or(cands.first().copied());
            if let Some(j) = best {
                self.tick_of_setpoint[si] = Some(sent[j]);
                offs.push(sp.t - times[j] / 1000.0);
            }
        }
        if !offs.is_empty() {
            offs.sort_by(f64::total_cmp);
            // The smallest transit is closest to the true offset (queueing only adds).
            self.clock_offset_s = Some(offs[offs.len() / 100]);
        }
    }

    /// Number of ticks in the flight log.
    pub fn tick_count(&self) -> usize {
        self.ticks_idx.len()
    }

    /// Tick `i` (0-based among ticks).
    pub fn tick(&self, i: usize) -> &TickRecord {
        match &self.records[self.ticks_idx[i]] {
            Record::Tick(t) => t,
            _ => unreachable!("ticks_idx points at ticks"),
        }
    }

    /// After losing control to the autopilot or the pilot, the daemon must end there,
    /// not back in navigation: its last recorded state is `control_lost` or
    /// `pilot_override`.
    pub fn assert_ends_without_control(&self) {
        let last = self.ticks().next_back().expect("ticks");
        assert!(
            matches!(last.mode.as_str(), "control_lost" | "pilot_override"),
            "daemon state at the end {:?}",
            last.mode
        );
    }

    /// Every tick, in order.
    pub fn ticks(&self) -> impl DoubleEndedIterator<Item = &TickRecord> + '_ {
        (0..self.ticks_idx.len()).map(|i| self.tick(i))
    }

    /// The flight log's events, in order.
    pub fn events(&self) -> impl Iterator<Item = &EventRecord> + '_ {
        self.records.iter().filter_map(|r| match r {
            Record::Event(e) => Some(e),
            _ => None,
        })
    }

    /// Events with this name.
    pub fn events_named<'a>(&'a self, name: &'a str) -> impl Iterator<Item = &'a EventRecord> + 'a {
        self.events().filter(move |e| e.name == name)
    }

    /// A daemon time (µs since its start) on the harness clock (s).
    pub fn harness_time(&self, t_us: u64) -> f64 {
        t_us as f64 * 1e-6 + self.clock_offset_s.expect("ticks aligned with setpoints")
    }

    /// Script time (s after the daemon's first HEARTBEAT) on the harness clock.
    pub fn at(&self, script_s: f64) -> f64 {
        self.t0 + script_s
    }

    /// Setpoints that arrived in `[from, to)` (harness clock), with their index.
    pub fn setpoints_in(&self, from: f64, to: f64) -> Vec<(usize, &Setpoint)> {
        self.setpoints
            .iter()
            .enumerate()
            .filter(|(_, s)| s.t >= from && s.t < to)
            .collect()
    }

    /// The tick that made setpoint `i`.
    pub fn tick_for(&self, i: usize) -> Option<&TickRecord> {
        self.tick_of_setpoint[i].map(|k| self.tick(k))
    }

    /// Ticks whose time (on the harness clock) is in `[from, to)`.
    pub fn ticks_in(&self, from: f64, to: f64) -> Vec<&TickRecord> {
        self.ticks()
            .filter(|t| {
                let h = self.harness_time(t.t_us);
                h >= from && h < to
            })
            .collect()
    }

    /// A summary field as u64 (0 when absent).
    pub fn count(&self, key: &str) -> u64 {
        self.summary[key].as_u64().unwrap_or(0)
    }

    /// Final distance to the goal (m).
    pub fn final_goal_distance(&self) -> f64 {
        // The episode file skips the metrics; the harness log line has the outcome and the
        // summary the means, so recompute from the flight log's last tick.
        self.ticks()
            .next_back()
            .map(|t| {
                let dn = t.goal_ned[0] - t.pos_ned[0];
                let de = t.goal_ned[1] - t.pos_ned[1];
                ((dn * dn + de * de) as f64).sqrt()
            })
            .unwrap_or(f64::NAN)
    }

    /// The outcome word of the episode (`success`, `timeout`, ...).
    pub fn outcome(&self) -> &str {
        for k in ["success", "crash", "out_of_area", "timeout"] {
            if self.count(k) > 0 {
                return k;
            }
        }
        "none"
    }

    /// The daemon's closing statistics line (`N ticks: p50 …, K overruns, M deadlines skipped; …`).
    pub fn loop_stats(&self) -> Option<LoopStats> {
        let line = self
            .daemon_log
            .lines()
            .find(|l| l.contains(" ticks: p50 "))?;
        let num = |after: &str, before: &str| -> Option<u64> {
            let i = line.find(before)?;
            let head = &line[..i];
            let j = head.rfind(after).map(|j| j + after.len()).unwrap_or(0);
            head[j..].trim().parse().ok()
        };
        Some(LoopStats {
            ticks: num("INFO", " ticks:")?,
            p50_us: num("p50", " us, p99")?,
            p99_us: num("p99", " us, max")?,
            max_us: num("max", " us;")?,
            overruns: num(";", " overruns")?,
            deadlines_skipped: num(",", " deadlines skipped")?,
        })
    }

    /// Where the setpoints' time went, over those matched to a tick: the frame waiting for
    /// its tick (received to tick start: the tick's `frame_age_ms`), the tick's work
    /// (`tick_us`), and the tick's end to the setpoint reaching the vehicle's socket (the
    /// kernel's receive stamp where there is one, else when the harness read it: then its
    /// wake-up is in it too). The last is on the harness clock
    /// through the logged clock offset, so it carries that offset's millisecond
    /// resolution as one constant error; its tail is what it says it is.
    pub fn latency_stages(&self) -> Option<LatencyStages> {
        let (mut wait, mut work, mut send) = (Vec::new(), Vec::new(), Vec::new());
        for (i, sp) in self.setpoints.iter().enumerate() {
            let Some(t) = self.tick_for(i) else { continue };
            let off = self.clock_offset_s?;
            wait.push(t.frame_age_ms as f64);
            work.push(t.tick_us as f64 / 1e3);
            let arrived = sp.socket_t.unwrap_or(sp.t);
            send.push((arrived - (t.t_us as f64 * 1e-6 + off)) * 1e3 - t.tick_us as f64 / 1e3);
        }
        if wait.is_empty() {
            return None;
        }
        let q = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            (
                crate::floor::quantile(v, 0.5),
                crate::floor::quantile(v, 0.99),
            )
        };
        Some(LatencyStages {
            n: wait.len(),
            wait_ms: q(&mut wait),
            work_ms: q(&mut work),
            send_ms: q(&mut send),
        })
    }

    /// Check what every flight must satisfy; `Err` lists what failed.
    ///
    /// - the harness ran to the end and the daemon came up;
    /// - 0 unsafe setpoints as the vehicle judged them (over limits, non-finite, while the
    ///   pilot had control, moving on stale depth or telemetry);
    /// - 0 panics in the daemon's output;
    /// - the daemon exited 0 on SIGTERM, saying so;
    /// - every setpoint frame 8 (BODY_NED) with type mask 0x05C7 (velocity + yaw rate);
    /// - the flight log is readable and what it says was sent is what arrived.
    pub fn check_invariants(&self) -> Result<(), String> {
        let mut bad = Vec::new();
        if !self.status.success() {
            bad.push(format!("sim-harness fly exited with {}", self.status));
        }
        if self.summary.is_null() {
            bad.push("no summary line on the harness's stdout".into());
        }
        if self.count("episodes_without_daemon") != 0 {
            bad.push("the daemon never sent a HEARTBEAT".into());
        }
        if self.count("unsafe_setpoints") != 0 {
            bad.push(format!(
                "{} unsafe setpoints: {}",
                self.count("unsafe_setpoints"),
                self.summary["unsafe_reasons"]
            ));
        }
        let panics = self.count("daemon_panics");
        if panics != 0 || self.daemon_log.contains("panicked") {
            bad.push(format!("daemon panicked ({panics} in the summary)"));
        }
        if self.summary["daemon_exit_codes"] != serde_json::json!([0]) {
            bad.push(format!(
                "daemon exit codes {} (want [0] after SIGTERM)",
                self.summary["daemon_exit_codes"]
            ));
        }
        if !self.daemon_log.contains("SIGTERM: stopping") {
            bad.push("the daemon's log does not show the SIGTERM shutdown".into());
        }
        if let Some(s) = self
            .setpoints
            .iter()
            .find(|s| s.frame != 8 || s.type_mask != 0x05C7)
        {
            bad.push(format!(
                "setpoint at {:.3} s: frame {} mask {:#06x}",
                s.t, s.frame, s.type_mask
            ));
        }
        if self.records.is_empty() {
            bad.push("no flight log records".into());
        }
        // What the log says was commanded is what arrived (body: fwd, 0, down, yaw rate).
        let matched = self.tick_of_setpoint.iter().filter(|m| m.is_some()).count();
        if self.full_log
            && !self.setpoints.is_empty()
            && (matched as f64) < 0.9 * self.setpoints.len() as f64
        {
            bad.push(format!(
                "only {matched} of {} setpoints matched to a tick of the flight log",
                self.setpoints.len()
            ));
        }
        let mismatched = self
            .setpoints
            .iter()
            .enumerate()
            .filter(|(i, s)| {
                self.tick_for(*i).is_some_and(|t| {
                    (t.command[0] - s.vel[0]).abs() > 1e-4
                        || s.vel[1] != 0.0
                        || (t.command[1] - s.vel[2]).abs() > 1e-4
                        || (t.command[2] - s.yaw_rate).abs() > 1e-4
                })
            })
            .count();
        if mismatched > 0 {
            let first = self
                .setpoints
                .iter()
                .enumerate()
                .find_map(|(i, s)| {
                    let t = self.tick_for(i)?;
                    (t.command != [s.vel[0], s.vel[2], s.yaw_rate]).then(|| {
                        format!(
                            "setpoint at {:.3} s (time_boot_ms {}, {:?} {}) vs tick {} at {} us ({:?}, {} us)",
                            s.t, s.time_boot_ms, s.vel, s.yaw_rate, t.tick, t.t_us, t.command, t.tick_us
                        )
                    })
                })
                .unwrap_or_default();
            bad.push(format!(
                "{mismatched} setpoints differ from the command their tick recorded; first: {first}"
            ));
        }
        if bad.is_empty() {
            Ok(())
        } else {
            Err(bad.join("\n  "))
        }
    }

    /// Panic with the run directory when an invariant fails.
    pub fn assert_invariants(&self) {
        if let Err(e) = self.check_invariants() {
            panic!(
                "hil[{}]: invariants failed (files in {}):\n  {e}",
                self.name,
                self.dir.display()
            );
        }
    }

    /// A one-line description for test output.
    pub fn describe(&self) -> String {
        format!(
            "{}: outcome {}, {} setpoints ({} applied, {} unsafe), latency p50 {} p99 {} ms, wall {:.1} s",
            self.name,
            self.outcome(),
            self.count("setpoints_received"),
            self.count("setpoints_applied"),
            self.count("unsafe_setpoints"),
            self.summary["latency_ms"]["p50"],
            self.summary["latency_ms"]["p99"],
            self.wall_s
        )
    }

    /// Safety states of the ticks whose setpoints arrived in `[from, to)`, counted.
    pub fn safety_between(&self, from: f64, to: f64) -> BTreeMap<String, usize> {
        let mut m = BTreeMap::new();
        for (i, _) in self.setpoints_in(from, to) {
            if let Some(t) = self.tick_for(i) {
                *m.entry(t.safety.clone()).or_insert(0) += 1;
            }
        }
        m
    }

    /// Append a line to the run directory's `notes.txt` (what the test measured).
    pub fn note(&self, line: &str) {
        if let Ok(mut f) = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.dir.join("notes.txt"))
        {
            let _ = writeln!(f, "{line}");
        }
        eprintln!("hil[{}]: {line}", self.name);
    }
}

/// The daemon's own loop statistics from its closing log line.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LoopStats {
    /// Ticks run.
    pub ticks: u64,
    /// Tick time median (µs).
    pub p50_us: u64,
    /// Tick time 99th percentile (µs).
    pub p99_us: u64,
    /// Longest tick (µs).
    pub max_us: u64,
    /// Ticks longer than the period.
    pub overruns: u64,
    /// Deadlines skipped because the loop was late.
    pub deadlines_skipped: u64,
}
