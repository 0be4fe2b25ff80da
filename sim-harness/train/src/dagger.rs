//! Stage 1: DAgger (Ross et al. 2011) from the privileged planner. Round 0 flies the
//! planner; every later round flies the student, the planner's share of the executed
//! actions going to zero, and the planner labels every visited observation. After each
//! round the student is refitted on the aggregate (MSE on the tanh actions, Adam, every
//! weight from a random initialisation), exported, and judged on held-out seeds with
//! `sim-harness eval`'s code.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim_harness::env::eval::NEAR_M;
use sim_harness::env::{Env, Outcome};
use xnav_policy::DEPTH_LEN;

use crate::common::{self, CurvePoint, Progress, Task};
use crate::export;
use crate::net::{enc_backward, enc_forward, signed_halves_gain, Actor, Adam, EncCache, FEATURES};
use crate::teacher::{Teacher, TeacherParams};

/// Labelled observations: depth quantised to u16 (1/65535 of the 0..1 range), state, the
/// planner's action and whether an obstacle was near in view (the states where a late
/// reaction crashes).
#[derive(Default)]
pub struct Dataset {
    depth: Vec<u16>,
    state: Vec<[f32; 6]>,
    target: Vec<[f32; 3]>,
    near: Vec<bool>,
}

impl Dataset {
    /// Number of samples.
    pub fn len(&self) -> usize {
        self.state.len()
    }
    /// No samples.
    pub fn is_empty(&self) -> bool {
        self.state.is_empty()
    }
    /// Add one sample; `near`: the nearest depth in view is under [`NEAR_M`].
    pub fn push(&mut self, depth: &[f32], state: &[f32; 6], target: [f32; 3], near: bool) {
        self.depth.extend(
            depth
                .iter()
                .map(|v| (v.clamp(0.0, 1.0) * 65535.0).round() as u16),
        );
        self.state.push(*state);
        self.target.push(target);
        self.near.push(near);
    }
    /// Samples with an obstacle near in view.
    pub fn near_count(&self) -> usize {
        self.near.iter().filter(|n| **n).count()
    }
    /// Cumulative sampling weights: a near sample `near_weight` times as likely as another
    /// (`None` when uniform).
    fn cumulative(&self, near_weight: f32) -> Option<Vec<f64>> {
        (near_weight != 1.0).then(|| {
            let mut acc = 0.0f64;
            self.near
                .iter()
                .map(|n| {
                    acc += if *n { near_weight as f64 } else { 1.0 };
                    acc
                })
                .collect()
        })
    }
    /// Depth of sample `i` into `out`.
    pub fn depth_into(&self, i: usize, out: &mut [f32]) {
        for (o, q) in out
            .iter_mut()
            .zip(&self.depth[i * DEPTH_LEN..(i + 1) * DEPTH_LEN])
        {
            *o = *q as f32 / 65535.0;
        }
    }
}

/// How an episode's executed actions are chosen.
#[derive(Clone, Copy, Debug)]
pub enum Driver {
    /// Each step the planner's action with probability `beta`, else the student's.
    Mixed {
        /// The planner's share.
        beta: f32,
    },
}

/// One episode's end.
#[derive(Clone, Copy, Debug)]
pub struct Rollout {
    /// How it ended.
    pub outcome: Option<Outcome>,
    /// Steps taken.
    pub steps: u32,
}

/// Fly one episode, labelling every observation with the planner's action.
pub fn rollout(
    env: &mut Env,
    seed: u64,
    teacher: &mut Teacher,
    student: Option<&Actor>,
    driver: Driver,
    rng: &mut ChaCha8Rng,
    data: Option<&mut Dataset>,
) -> Result<Rollout> {
    let mut obs = env.reset(seed).map_err(anyhow::Error::msg)?;
    teacher.reset();
    let mut ec = EncCache::default();
    let mut hc = student.map(|s| s.head.cache());
    let mut data = data;
    let n = teacher.actions;
    loop {
        let sim = env.sim().context("env not reset")?;
        let t = teacher.act(sim);
        if let Some(d) = data.as_deref_mut() {
            d.push(&obs.depth[..], &obs.state, t, env.depth_min_m() < NEAR_M);
        }
        let Driver::Mixed { beta } = driver;
        let use_teacher = student.is_none() || rng.gen::<f32>() < beta;
        let mut a = [0.0f32; 3];
        if use_teacher {
            a[..n].copy_from_slice(&t[..n]);
        } else if let (Some(s), Some(hc)) = (student, hc.as_mut()) {
            let y = s.act(&obs.depth[..], &obs.state, &mut ec, hc);
            a[..n].copy_from_slice(&y[..n]);
        }
        let tr = env.step(a).map_err(anyhow::Error::msg)?;
        obs = tr.obs;
        if tr.terminated || tr.truncated {
            return Ok(Rollout {
                outcome: tr.info.outcome,
                steps: tr.info.step,
            });
        }
    }
}

/// One sample index: uniform without `cumulative`, else proportional to its weight.
fn draw(cumulative: Option<&[f64]>, len: usize, rng: &mut ChaCha8Rng) -> usize {
    match cumulative {
        None => rng.gen_range(0..len),
        Some(c) => {
            let u = rng.gen::<f64>() * c[c.len() - 1];
            c.partition_point(|v| *v <= u).min(c.len() - 1)
        }
    }
}

/// Supervised fitting settings.
#[derive(Clone, Debug)]
pub struct FitSettings {
    /// Minibatch size.
    pub batch: usize,
    /// Adam step size.
    pub lr: f32,
    /// Worker threads for a batch.
    pub threads: usize,
    /// Decay of the weights' exponential moving average kept beside the trained weights
    /// (0 = none).
    pub ema: f32,
    /// How much likelier a minibatch draws a sample with an obstacle near in view (1 =
    /// uniform).
    pub near_weight: f32,
}

/// `steps` Adam steps of MSE between the student's and the planner's actions on
/// minibatches drawn from `data` (near samples weighted by `s.near_weight`), moving `average` (when given) towards the
/// weights after each step by `1 - s.ema`. Returns the mean loss of the last tenth.
#[allow(clippy::too_many_arguments)]
pub fn fit(
    actor: &mut Actor,
    mut average: Option<&mut Actor>,
    opt: &mut (Adam, Adam),
    data: &Dataset,
    steps: usize,
    s: &FitSettings,
    rng: &mut ChaCha8Rng,
    progress: &mut Progress,
) -> f64 {
    let n_act = actor.actions();
    let threads = s.threads.max(1);
    let mut loss_tail = 0.0f64;
    let mut tail_n = 0usize;
    let mut ge = vec![0.0f32; actor.enc.len()];
    let mut gh = vec![0.0f32; actor.head.p.len()];
    let mut workers: Vec<(EncCache, crate::net::MlpCache, Vec<f32>, Vec<f32>, Vec<f32>)> = (0
        ..threads)
        .map(|_| {
            (
                EncCache::default(),
                actor.head.cache(),
                vec![0.0f32; actor.enc.len()],
                vec![0.0f32; actor.head.p.len()],
                vec![0.0f32; DEPTH_LEN],
            )
        })
        .collect();
    let cumulative = data.cumulative(s.near_weight);
    for step in 0..steps {
        let idx: Vec<usize> = (0..s.batch)
            .map(|_| draw(cumulative.as_deref(), data.len(), rng))
            .collect();
        let chunk = s.batch.div_ceil(threads);
        let a: &Actor = actor;
        let losses: Vec<f64> = std::thread::scope(|sc| {
            let hs: Vec<_> = workers
                .iter_mut()
                .zip(idx.chunks(chunk))
                .map(|((ec, hc, wge, wgh, dbuf), ids)| {
                    sc.spawn(move || {
                        wge.fill(0.0);
                        wgh.fill(0.0);
                        let mut l = 0.0f64;
                        for &i in ids {
                            data.depth_into(i, dbuf);
                            enc_forward(&a.enc, &a.gain, dbuf, ec);
                            let h = Actor::head_input(&ec.feat, &data.state[i]);
                            let y = a.head.forward(&h, hc).to_vec();
                            let mut dy = [0.0f32; 3];
                            for k in 0..n_act {
                                let e = y[k] - data.target[i][k];
                                l += (e * e) as f64;
                                dy[k] = 2.0 * e / n_act as f32;
                            }
                            let mut dh = [0.0f32; FEATURES + 6];
                            a.head.backward(hc, &dy[..n_act], wgh, Some(&mut dh));
                            let mut df = [0.0f32; FEATURES];
                            df.copy_from_slice(&dh[..FEATURES]);
                            enc_backward(&a.enc, &df, ec, wge);
                        }
                        l
                    })
                })
                .collect();
            hs.into_iter()
                .map(|h| h.join().unwrap_or(f64::NAN))
                .collect()
        });
        ge.fill(0.0);
        gh.fill(0.0);
        for (_, _, wge, wgh, _) in &workers {
            for (g, w) in ge.iter_mut().zip(wge.iter()) {
                *g += w / s.batch as f32;
            }
            for (g, w) in gh.iter_mut().zip(wgh.iter()) {
                *g += w / s.batch as f32;
            }
        }
        opt.0.step(&mut actor.enc, &ge);
        opt.1.step(&mut actor.head.p, &gh);
        if let Some(avg) = average.as_deref_mut() {
            let tau = 1.0 - s.ema;
            for (m, w) in avg
                .enc
                .iter_mut()
                .zip(&actor.enc)
                .chain(avg.head.p.iter_mut().zip(&actor.head.p))
            {
                *m += tau * (w - *m);
            }
        }
        let l = losses.iter().sum::<f64>() / (s.batch * n_act) as f64;
        if step * 10 >= steps * 9 {
            loss_tail += l;
            tail_n += 1;
        }
        progress.inc(1, &format!("loss {l:.4}"));
    }
    loss_tail / tail_n.max(1) as f64
}

/// Flags of `xnav-train dagger`.
#[derive(Clone, Debug, clap::Args)]
pub struct DaggerArgs {
    /// The task (world and action set).
    #[arg(long, value_enum)]
    pub task: Task,
    /// Training seed: the network's initialisation, minibatches and the mixing draws.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Planner gains (JSON, `TeacherParams` fields); default: the built-in gains.
    #[arg(long)]
    pub teacher: Option<PathBuf>,
    /// DAgger rounds after round 0.
    #[arg(long, default_value_t = 6)]
    pub rounds: u32,
    /// Episodes flown per round.
    #[arg(long, default_value_t = 30)]
    pub episodes: u32,
    /// Gradient steps after round 0.
    #[arg(long, default_value_t = 3000)]
    pub fit_steps0: usize,
    /// Gradient steps after each later round.
    #[arg(long, default_value_t = 1500)]
    pub fit_steps: usize,
    /// Minibatch.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    /// Adam step size.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f32,
    /// Threads per minibatch.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// First training-episode seed (round r, episode e flies seed0 + r * 10000 + e).
    #[arg(long, default_value_t = 10_000_000)]
    pub train_seed0: u64,
    /// First validation seed (each round is judged on the same seeds).
    #[arg(long, default_value_t = 3_000_000)]
    pub val_seed0: u64,
    /// Validation episodes per round.
    #[arg(long, default_value_t = 60)]
    pub val_episodes: u32,
    /// Ceiling of the training and validation world (m; stones default 4).
    #[arg(long)]
    pub ceiling: Option<f32>,
    /// Output directory: per-round ONNX, checkpoints, log, curve.
    #[arg(long)]
    pub out: PathBuf,
    /// Fly, judge and export an exponential moving average of the weights (decay per
    /// gradient step, e.g. 0.999) instead of the last step's weights: the student of one
    /// fit is the average of its last ~1/(1 - decay) steps, which evens out how far one
    /// minibatch moves it. 0 = the last step's weights.
    #[arg(long, default_value_t = 0.0)]
    pub ema: f32,
    /// Draw samples with an obstacle near in view (nearest depth under 4 m) this many times
    /// as often as the others when fitting: most of a flight is open air, and the crashes
    /// come from reacting late in the few near states. 1 = uniform.
    #[arg(long, default_value_t = 1.0)]
    pub near_weight: f32,
}

fn beta_of(round: u32) -> f32 {
    match round {
        0 => 1.0,
        1 => 0.5,
        2 => 0.25,
        _ => 0.0,
    }
}

/// Provenance shared by every file a run writes.
pub fn provenance(
    stage: &str,
    extra: serde_json::Value,
) -> serde_json::Map<String, serde_json::Value> {
    let mut m = serde_json::Map::new();
    m.insert("trainer".into(), format!("xnav-train {stage}").into());
    m.insert("command".into(), common::command_line().into());
    m.insert("commit".into(), common::git_commit().into());
    m.insert("architecture".into(), "paper actor (CustomPolicyVGGBigV3) with the fixed signed-halves depth gain; every conv and linear weight learned from PyTorch's default random init".into());
    if let serde_json::Value::Object(e) = extra {
        m.extend(e);
    }
    m
}

/// Export `actor` for `task` with provenance.
pub fn export_actor(
    path: &Path,
    actor: &Actor,
    task: Task,
    prov: serde_json::Map<String, serde_json::Value>,
) -> Result<()> {
    let env = task.env(None)?;
    let reference = env.reference_depth().map_err(anyhow::Error::msg)?;
    let meta = export::meta_for(task.actions(), task.hold_height_m(), &reference[..], prov)?;
    export::write_onnx(path, actor, &meta)
}

/// Run DAgger; returns the selected round's ONNX path.
pub fn run(a: &DaggerArgs) -> Result<PathBuf> {
    let out = common::out_dir(&a.out)?;
    let tp: TeacherParams = match &a.teacher {
        Some(p) => serde_json::from_str(
            &std::fs::read_to_string(p).with_context(|| format!("cannot read {}", p.display()))?,
        )
        .with_context(|| format!("bad teacher params {}", p.display()))?,
        None => TeacherParams::default(),
    };
    let mut teacher = Teacher::new(tp.clone(), a.task.actions());
    let ceiling = a.ceiling.or(a.task.default_ceiling());
    let mut env = a.task.env(ceiling)?;
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed);
    let mut actor = Actor::new(a.task.actions(), signed_halves_gain(), &mut rng);
    let mut opt = (
        Adam::new(actor.enc.len(), a.lr),
        Adam::new(actor.head.p.len(), a.lr),
    );
    anyhow::ensure!(
        (0.0..1.0).contains(&a.ema),
        "--ema {}: a decay in [0, 1)",
        a.ema
    );
    anyhow::ensure!(
        a.near_weight.is_finite() && a.near_weight > 0.0,
        "--near-weight {}: a positive factor",
        a.near_weight
    );
    let fs = FitSettings {
        batch: a.batch,
        lr: a.lr,
        threads: a.threads,
        ema: a.ema,
        near_weight: a.near_weight,
    };
    // What is flown, judged and exported: the average when there is one.
    let mut average = (a.ema > 0.0).then(|| actor.clone());
    let mut data = Dataset::default();
    let mut curve = Vec::new();
    let mut log = std::fs::File::create(out.join("log.jsonl")).context("log.jsonl")?;
    let t0 = Instant::now();
    let (mut env_steps, mut grad_steps) = (0u64, 0u64);
    let total_grad = a.fit_steps0 + a.fit_steps * a.rounds as usize;
    let mut prog = Progress::new(
        &format!("dagger {} seed {}", a.task.world_name(), a.seed),
        total_grad as u64,
    );
    let mut best: Option<(f64, f64, u32)> = None;
    use std::io::Write as _;
    writeln!(
        log,
        "{}",
        serde_json::json!({"event": "start", "command": common::command_line(), "commit": common::git_commit(), "teacher": tp})
    )?;
    for round in 0..=a.rounds {
        let beta = beta_of(round);
        let (mut succ, mut crash) = (0u32, 0u32);
        let tr = Instant::now();
        for e in 0..a.episodes {
            let seed = a.train_seed0 + round as u64 * 10_000 + e as u64;
            let student = (round > 0).then_some(average.as_ref().unwrap_or(&actor));
            let r = rollout(
                &mut env,
                seed,
                &mut teacher,
                student,
                Driver::Mixed { beta },
                &mut rng,
                Some(&mut data),
            )?;
            env_steps += r.steps as u64;
            succ += (r.outcome == Some(Outcome::Success)) as u32;
            crash += (r.outcome == Some(Outcome::Crash)) as u32;
        }
        let roll_s = tr.elapsed().as_secs_f64();
        let steps = if round == 0 {
            a.fit_steps0
        } else {
            a.fit_steps
        };
        let tf = Instant::now();
        let loss = fit(
            &mut actor,
            average.as_mut(),
            &mut opt,
            &data,
            steps,
            &fs,
            &mut rng,
            &mut prog,
        );
        let flown = average.as_ref().unwrap_or(&actor);
        grad_steps += steps as u64;
        let fit_s = tf.elapsed().as_secs_f64();
        let onnx = out.join(format!("round{round}.onnx"));
        let prov = provenance(
            "dagger",
            serde_json::json!({"task": a.task, "seed": a.seed, "round": round, "train_seeds": format!("{}+r*10000+e, e<{}", a.train_seed0, a.episodes), "validation_seeds": format!("{}..{}", a.val_seed0, a.val_seed0 + a.val_episodes as u64 - 1), "env_steps": env_steps, "grad_steps": grad_steps, "weights_ema": a.ema, "near_weight": a.near_weight}),
        );
        export_actor(&onnx, flown, a.task, prov)?;
        std::fs::write(
            out.join(format!("round{round}.json")),
            export::checkpoint_json(flown).to_string(),
        )?;
        let tv = Instant::now();
        let v = common::judge(&onnx, a.task, a.val_seed0, a.val_episodes, ceiling, 1)?;
        let val_s = tv.elapsed().as_secs_f64();
        let point = CurvePoint {
            point: round,
            env_steps,
            grad_steps,
            train_metric: loss,
            success: v.success_rate,
            crash: v.crash_rate,
            other: common::other_rate(&v),
            wall_s: t0.elapsed().as_secs_f64(),
        };
        writeln!(
            log,
            "{}",
            serde_json::json!({"event": "round", "round": round, "beta": beta, "samples": data.len(), "near_samples": data.near_count(), "rollout_success": succ, "rollout_crash": crash, "episodes": a.episodes, "fit_loss": loss, "validation": common::summary_json(&v), "rollout_s": roll_s, "fit_s": fit_s, "validation_s": val_s, "env_steps": env_steps, "grad_steps": grad_steps})
        )?;
        eprintln!(
            "\nround {round}: beta {beta} samples {} rollouts {succ}/{crash} of {} loss {loss:.4} validation {}/{}/{} (fit {fit_s:.0}s, rollouts {roll_s:.0}s, judge {val_s:.0}s)",
            data.len(),
            a.episodes,
            v.success,
            v.crash,
            v.episodes - v.success - v.crash
        );
        curve.push(point);
        common::write_curve(
            &out,
            &format!(
                "DAgger {} seed {} (validation {} episodes)",
                a.task.world_name(),
                a.seed,
                a.val_episodes
            ),
            &curve,
        )?;
        let key = (v.success_rate, -v.crash_rate, round);
        if best.is_none_or(|b| (key.0, key.1) > (b.0, b.1)) {
            best = Some(key);
        }
    }
    let (bs, bc, br) = best.context("no round")?;
    let sel = out.join("best.onnx");
    std::fs::copy(out.join(format!("round{br}.onnx")), &sel)?;
    std::fs::copy(out.join(format!("round{br}.json")), out.join("best.json"))?;
    writeln!(
        log,
        "{}",
        serde_json::json!({"event": "selected", "round": br, "success": bs, "crash": -bc, "wall_s": t0.elapsed().as_secs_f64()})
    )?;
    eprintln!(
        "selected round {br}: validation success {bs:.3} crash {:.3}",
        -bc
    );
    Ok(sel)
}

/// Flags of `xnav-train teacher`.
#[derive(Clone, Debug, clap::Args)]
pub struct TeacherArgs {
    /// The task.
    #[arg(long, value_enum)]
    pub task: Task,
    /// Planner gains (JSON); default: built in.
    #[arg(long)]
    pub teacher: Option<PathBuf>,
    /// Episodes.
    #[arg(long, default_value_t = 100)]
    pub episodes: u32,
    /// First seed.
    #[arg(long, default_value_t = 10_000_000)]
    pub seed: u64,
    /// Ceiling (m; stones default 4).
    #[arg(long)]
    pub ceiling: Option<f32>,
}

/// Fly the planner alone; returns (success, crash, episodes).
pub fn fly_teacher(
    task: Task,
    tp: &TeacherParams,
    seed0: u64,
    episodes: u32,
    ceiling: Option<f32>,
) -> Result<(u32, u32, u32, u64)> {
    let mut teacher = Teacher::new(tp.clone(), task.actions());
    let mut env = task.env(ceiling)?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let (mut s, mut c, mut steps) = (0, 0, 0u64);
    for e in 0..episodes {
        let r = rollout(
            &mut env,
            seed0 + e as u64,
            &mut teacher,
            None,
            Driver::Mixed { beta: 1.0 },
            &mut rng,
            None,
        )?;
        s += (r.outcome == Some(Outcome::Success)) as u32;
        c += (r.outcome == Some(Outcome::Crash)) as u32;
        steps += r.steps as u64;
        if std::env::var_os("XNAV_TRAIN_VERBOSE").is_some() {
            let m = env.metrics();
            let h = env.sim().map_or(0.0, |s| s.state().height());
            eprintln!("seed {} {:?} steps {} path {:.0} m final goal {:.1} m height {:.1} min obstacle {:.2} crash {:?}", seed0 + e as u64, m.outcome, m.steps, m.path_m, m.final_goal_distance_m, h, m.min_obstacle_m, m.crash);
        }
    }
    Ok((s, c, episodes, steps))
}

/// Flags of `xnav-train teacher-search`.
#[derive(Clone, Debug, clap::Args)]
pub struct SearchArgs {
    /// The task.
    #[arg(long, value_enum)]
    pub task: Task,
    /// Start gains (JSON); default: built in.
    #[arg(long)]
    pub teacher: Option<PathBuf>,
    /// Iterations of the cross-entropy method.
    #[arg(long, default_value_t = 6)]
    pub iters: u32,
    /// Candidates per iteration.
    #[arg(long, default_value_t = 12)]
    pub pop: u32,
    /// Episodes per candidate (training seeds from `seed`).
    #[arg(long, default_value_t = 30)]
    pub episodes: u32,
    /// First training seed of the search.
    #[arg(long, default_value_t = 20_000_000)]
    pub seed: u64,
    /// Ceiling (m; stones default 4).
    #[arg(long)]
    pub ceiling: Option<f32>,
    /// Where the best gains go (JSON).
    #[arg(long)]
    pub out: PathBuf,
}

const SEARCHED: [&str; 8] = [
    "k_avoid",
    "k_goal",
    "goal_gate",
    "k_tie",
    "cruise",
    "brake",
    "range_m",
    "stop_m",
];

fn get(p: &TeacherParams, k: &str) -> f32 {
    match k {
        "k_avoid" => p.k_avoid,
        "k_goal" => p.k_goal,
        "goal_gate" => p.goal_gate,
        "k_tie" => p.k_tie,
        "cruise" => p.cruise,
        "brake" => p.brake,
        "range_m" => p.range_m,
        _ => p.stop_m,
    }
}

fn set(p: &mut TeacherParams, k: &str, v: f32) {
    match k {
        "k_avoid" => p.k_avoid = v.max(0.0),
        "k_goal" => p.k_goal = v.max(0.0),
        "goal_gate" => p.goal_gate = v.clamp(0.0, 1.0),
        "k_tie" => p.k_tie = v.max(0.0),
        "cruise" => p.cruise = v.clamp(0.2, 1.0),
        "brake" => p.brake = v.clamp(0.0, 1.0),
        "range_m" => p.range_m = v.clamp(3.0, 10.0),
        _ => p.stop_m = v.clamp(0.5, 4.0),
    }
    if p.stop_m > p.range_m - 1.0 {
        p.stop_m = p.range_m - 1.0;
    }
}

/// Cross-entropy search of the planner's gains on training seeds: score = success - 3 crash.
pub fn search(a: &SearchArgs) -> Result<TeacherParams> {
    let mut mean: TeacherParams = match &a.teacher {
        Some(p) => serde_json::from_str(&std::fs::read_to_string(p)?)?,
        None => TeacherParams::default(),
    };
    if a.task == Task::Stones && a.teacher.is_none() {
        mean.levels_m = vec![-1.1, 0.0, 1.1];
    }
    let ceiling = a.ceiling.or(a.task.default_ceiling());
    let mut sd: Vec<f32> = SEARCHED
        .iter()
        .map(|k| 0.25 * get(&mean, k).abs().max(0.2))
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed);
    let mut best = (f64::NEG_INFINITY, mean.clone());
    let mut prog = Progress::new("teacher search", (a.iters * a.pop) as u64);
    for it in 0..a.iters {
        let mut scored = Vec::new();
        for c in 0..a.pop {
            let mut p = mean.clone();
            if c > 0 {
                for (k, s) in SEARCHED.iter().zip(&sd) {
                    let z: f32 = (0..6).map(|_| rng.gen::<f32>()).sum::<f32>() - 3.0;
                    set(&mut p, k, get(&mean, k) + s * z * 1.41);
                }
            }
            let seed = a.seed + it as u64 * 1000;
            let (s, cr, n, _) = fly_teacher(a.task, &p, seed, a.episodes, ceiling)?;
            let score = (s as f64 - 3.0 * cr as f64) / n as f64;
            prog.inc(1, &format!("iter {it} best {:.3}", best.0));
            scored.push((score, p));
        }
        scored.sort_by(|x, y| y.0.total_cmp(&x.0));
        let elite = &scored[..(a.pop as usize / 3).max(2)];
        for (i, k) in SEARCHED.iter().enumerate() {
            let vals: Vec<f32> = elite.iter().map(|(_, p)| get(p, k)).collect();
            let m = vals.iter().sum::<f32>() / vals.len() as f32;
            let v = vals.iter().map(|x| (x - m).powi(2)).sum::<f32>() / vals.len() as f32;
            set(&mut mean, k, m);
            sd[i] = v.sqrt().max(0.02 * m.abs().max(0.1));
        }
        if scored[0].0 > best.0 {
            best = (scored[0].0, scored[0].1.clone());
        }
        eprintln!(
            "\niter {it}: best {:.3} elite mean {:.3} {}",
            scored[0].0,
            elite.iter().map(|e| e.0).sum::<f64>() / elite.len() as f64,
            serde_json::to_string(&mean)?
        );
    }
    std::fs::write(&a.out, serde_json::to_string_pretty(&best.1)?)?;
    Ok(best.1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn near_samples_are_drawn_as_often_as_their_weight_says() {
        let mut d = Dataset::default();
        let depth = vec![0.0f32; DEPTH_LEN];
        for i in 0..10 {
            d.push(&depth, &[0.0; 6], [0.0; 3], i < 2);
        }
        assert_eq!(d.near_count(), 2);
        assert!(
            d.cumulative(1.0).is_none(),
            "weight 1 keeps the uniform draw"
        );
        // 2 near samples at weight 4 against 8 others at 1: half the draws
        let c = d.cumulative(4.0).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = 20_000;
        let near = (0..n)
            .filter(|_| draw(Some(&c), d.len(), &mut rng) < 2)
            .count();
        let share = near as f64 / n as f64;
        assert!((share - 0.5).abs() < 0.02, "near share {share}");
        // every index can be drawn, none out of range
        let mut seen = [false; 10];
        for _ in 0..2000 {
            seen[draw(Some(&c), d.len(), &mut rng)] = true;
        }
        assert!(seen.iter().all(|s| *s));
    }
}
