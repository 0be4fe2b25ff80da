//! Stage 2 and the paper's own run: TD3 (Fujimoto et al. 2018) with the paper's
//! hyper-parameters (gamma 0.99, lr 3e-4, batch 128, tau 0.005, policy delay 2, target
//! noise 0.2 clipped at 0.5, exploration sigma 0.3, 2000 learning starts, a 50 000 buffer)
//! and reward (eq. 3-5, the harness's `reward`).
//!
//! Two ways to run it, both measured:
//! * fine-tune (`--init CHECKPOINT`): the DAgger student's encoder is frozen, its 8
//!   features cached per transition, and TD3 trains the head (optionally with a TD3+BC
//!   anchor to the starting head and a terminal penalty: both flags, both documented);
//! * from scratch (no `--init`): every weight from a random initialisation. The critics
//!   share the actor's encoder and train it (their gradient flows into it; the actor's
//!   loss reaches only the head), the encoder-sharing of SAC-AE / DrQ: three separate
//!   CNNs would cost three times the compute on this machine.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sim_harness::env::Outcome;
use xnav_policy::DEPTH_LEN;

use crate::common::{self, CurvePoint, Progress, Task};
use crate::dagger::{export_actor, provenance};
use crate::export;
use crate::net::{
    enc_backward, enc_forward, signed_halves_gain, Actor, Adam, EncCache, Mlp, MlpCache,
    ENC_PARAMS, FEATURES,
};

const HEAD_IN: usize = FEATURES + 6;

/// Flags of `xnav-train td3`.
#[derive(Clone, Debug, clap::Args)]
pub struct Td3Args {
    /// The task.
    #[arg(long, value_enum)]
    pub task: Task,
    /// Seed of initialisation, exploration and minibatches.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Start from this actor checkpoint (a DAgger `round*.json` / `best.json`) with its
    /// encoder frozen; without it, TD3 from scratch.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Environment steps.
    #[arg(long, default_value_t = 200_000)]
    pub steps: u64,
    /// Random actions before learning (and before any gradient step).
    #[arg(long, default_value_t = 2000)]
    pub learning_starts: u64,
    /// Critic-only steps after the learning starts before the actor moves (fine-tune).
    #[arg(long, default_value_t = 0)]
    pub critic_warmup: u64,
    /// Replay buffer size.
    #[arg(long, default_value_t = 50_000)]
    pub buffer: usize,
    /// Minibatch.
    #[arg(long, default_value_t = 128)]
    pub batch: usize,
    /// Discount.
    #[arg(long, default_value_t = 0.99)]
    pub gamma: f32,
    /// Adam step size of actor and critics.
    #[arg(long, default_value_t = 3e-4)]
    pub lr: f32,
    /// Polyak factor of the target networks.
    #[arg(long, default_value_t = 0.005)]
    pub tau: f32,
    /// Critic updates per actor update.
    #[arg(long, default_value_t = 2)]
    pub policy_delay: u64,
    /// Target policy smoothing noise (tanh units) and its clip.
    #[arg(long, default_value_t = 0.2)]
    pub target_noise: f32,
    /// Clip of the target noise.
    #[arg(long, default_value_t = 0.5)]
    pub noise_clip: f32,
    /// Exploration noise (tanh units).
    #[arg(long, default_value_t = 0.3)]
    pub sigma: f32,
    /// Environment steps per gradient step (1 = the paper's).
    #[arg(long, default_value_t = 1)]
    pub train_every: u64,
    /// Critic hidden width (two layers).
    #[arg(long, default_value_t = 256)]
    pub critic_width: usize,
    /// Reward of a crash or leaving the area instead of the equation's continuous part
    /// (off by default: the paper's reward).
    #[arg(long, allow_negative_numbers = true)]
    pub terminal_penalty: Option<f32>,
    /// TD3+BC anchor weight to the starting actor (0 = plain TD3).
    #[arg(long, default_value_t = 0.0)]
    pub bc_weight: f32,
    /// Judge every this many environment steps.
    #[arg(long, default_value_t = 10_000)]
    pub val_every: u64,
    /// Validation episodes per judgement.
    #[arg(long, default_value_t = 40)]
    pub val_episodes: u32,
    /// First validation seed.
    #[arg(long, default_value_t = 3_000_000)]
    pub val_seed0: u64,
    /// First training-episode seed (episode k flies seed0 + k).
    #[arg(long, default_value_t = 40_000_000)]
    pub train_seed0: u64,
    /// Ceiling (m; stones default 4).
    #[arg(long)]
    pub ceiling: Option<f32>,
    /// Worker threads per minibatch.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Stop after this many wall seconds (the curve says where it stopped).
    #[arg(long)]
    pub max_wall_s: Option<f64>,
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
}

/// Replay: cached head inputs (frozen encoder) or quantised depth (from scratch).
struct Replay {
    cap: usize,
    n: usize,
    at: usize,
    pixels: bool,
    depth: Vec<u16>,
    next_depth: Vec<u16>,
    h: Vec<[f32; HEAD_IN]>,
    next_h: Vec<[f32; HEAD_IN]>,
    state: Vec<[f32; 6]>,
    next_state: Vec<[f32; 6]>,
    action: Vec<[f32; 3]>,
    reward: Vec<f32>,
    done: Vec<bool>,
}

fn quant(out: &mut [u16], d: &[f32]) {
    for (o, v) in out.iter_mut().zip(d) {
        *o = (v.clamp(0.0, 1.0) * 65535.0).round() as u16;
    }
}

fn dequant(out: &mut [f32], q: &[u16]) {
    for (o, v) in out.iter_mut().zip(q) {
        *o = *v as f32 / 65535.0;
    }
}

impl Replay {
    fn new(cap: usize, pixels: bool) -> Replay {
        let px = if pixels { cap * DEPTH_LEN } else { 0 };
        Replay {
            cap,
            n: 0,
            at: 0,
            pixels,
            depth: vec![0; px],
            next_depth: vec![0; px],
            h: vec![[0.0; HEAD_IN]; cap],
            next_h: vec![[0.0; HEAD_IN]; cap],
            state: vec![[0.0; 6]; cap],
            next_state: vec![[0.0; 6]; cap],
            action: vec![[0.0; 3]; cap],
            reward: vec![0.0; cap],
            done: vec![false; cap],
        }
    }
    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        d: &[f32],
        h: &[f32; HEAD_IN],
        s: &[f32; 6],
        a: [f32; 3],
        r: f32,
        nd: &[f32],
        nh: &[f32; HEAD_IN],
        ns: &[f32; 6],
        done: bool,
    ) {
        let i = self.at;
        if self.pixels {
            quant(&mut self.depth[i * DEPTH_LEN..(i + 1) * DEPTH_LEN], d);
            quant(&mut self.next_depth[i * DEPTH_LEN..(i + 1) * DEPTH_LEN], nd);
        }
        self.h[i] = *h;
        self.next_h[i] = *nh;
        self.state[i] = *s;
        self.next_state[i] = *ns;
        self.action[i] = a;
        self.reward[i] = r;
        self.done[i] = done;
        self.at = (self.at + 1) % self.cap;
        self.n = (self.n + 1).min(self.cap);
    }
}

fn polyak(target: &mut [f32], src: &[f32], tau: f32) {
    for (t, s) in target.iter_mut().zip(src) {
        *t += tau * (s - *t);
    }
}

struct Worker {
    ec: EncCache,
    ec_next: EncCache,
    ac: MlpCache,
    qc: [MlpCache; 2],
    dbuf: Vec<f32>,
    g_q: [Vec<f32>; 2],
    g_enc: Vec<f32>,
    g_actor: Vec<f32>,
    rng: ChaCha8Rng,
    feats: Vec<[f32; HEAD_IN]>,
}

/// Run TD3; returns the best validated ONNX file.
pub fn run(a: &Td3Args) -> Result<PathBuf> {
    let out = common::out_dir(&a.out)?;
    let n_act = a.task.actions();
    let ceiling = a.ceiling.or(a.task.default_ceiling());
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed);
    let scratch = a.init.is_none();
    let mut actor = match &a.init {
        Some(p) => export::actor_from_checkpoint(p)?,
        None => Actor::new(n_act, signed_halves_gain(), &mut rng),
    };
    anyhow::ensure!(
        actor.actions() == n_act,
        "checkpoint has {} actions, task {n_act}",
        actor.actions()
    );
    let start_head = actor.head.clone();
    let cw = a.critic_width;
    let mut critics = [
        Mlp::new(&[HEAD_IN + n_act, cw, cw, 1], false, &mut rng),
        Mlp::new(&[HEAD_IN + n_act, cw, cw, 1], false, &mut rng),
    ];
    let mut t_critics = critics.clone();
    let mut t_head = actor.head.clone();
    let mut t_enc = actor.enc.clone();
    let mut opt_q = [
        Adam::new(critics[0].p.len(), a.lr),
        Adam::new(critics[1].p.len(), a.lr),
    ];
    let mut opt_a = Adam::new(actor.head.p.len(), a.lr);
    let mut opt_e = Adam::new(ENC_PARAMS, a.lr);
    let mut replay = Replay::new(a.buffer, scratch);
    let threads = a.threads.max(1);
    let mut workers: Vec<Worker> = (0..threads)
        .map(|k| Worker {
            ec: EncCache::default(),
            ec_next: EncCache::default(),
            ac: actor.head.cache(),
            qc: [critics[0].cache(), critics[1].cache()],
            dbuf: vec![0.0; DEPTH_LEN],
            g_q: [vec![0.0; critics[0].p.len()], vec![0.0; critics[1].p.len()]],
            g_enc: vec![0.0; ENC_PARAMS],
            g_actor: vec![0.0; actor.head.p.len()],
            rng: ChaCha8Rng::seed_from_u64(a.seed * 1000 + k as u64 + 1),
            feats: Vec::new(),
        })
        .collect();
    let mut env = a.task.env(ceiling)?;
    let mut log = std::fs::File::create(out.join("log.jsonl")).context("log.jsonl")?;
    use std::io::Write as _;
    writeln!(
        log,
        "{}",
        serde_json::json!({"event": "start", "command": common::command_line(), "commit": common::git_commit(), "scratch": scratch})
    )?;
    let t0 = Instant::now();
    let mut curve: Vec<CurvePoint> = Vec::new();
    let mut best: Option<(f64, f64, u64)> = None;
    let mut ec = EncCache::default();
    let mut ec_next = EncCache::default();
    let mut hc = actor.head.cache();
    let mut episode = 0u64;
    let mut obs = env.reset(a.train_seed0).map_err(anyhow::Error::msg)?;
    let mut ep_reward = 0.0f64;
    let mut recent: Vec<f64> = Vec::new();
    let mut grad_steps = 0u64;
    let mut updates = 0u64;
    let mut prog = Progress::new(
        &format!(
            "td3 {} seed {}{}",
            a.task.world_name(),
            a.seed,
            if scratch { " scratch" } else { "" }
        ),
        a.steps,
    );
    let mut q_mean_abs = 1.0f32;
    let validate = |actor: &Actor,
                    steps: u64,
                    tag: &str|
     -> Result<(std::path::PathBuf, sim_harness::env::eval::Summary)> {
        let onnx = out.join(format!("actor_{tag}.onnx"));
        let prov = provenance(
            "td3",
            serde_json::json!({"task": a.task, "seed": a.seed, "scratch": scratch, "init": a.init, "env_steps": steps, "train_seeds": format!("{}+k", a.train_seed0), "validation_seeds": format!("{}..{}", a.val_seed0, a.val_seed0 + a.val_episodes as u64 - 1), "hyper": {"gamma": a.gamma, "lr": a.lr, "batch": a.batch, "tau": a.tau, "policy_delay": a.policy_delay, "target_noise": a.target_noise, "noise_clip": a.noise_clip, "sigma": a.sigma, "learning_starts": a.learning_starts, "buffer": a.buffer, "train_every": a.train_every, "terminal_penalty": a.terminal_penalty, "bc_weight": a.bc_weight, "critic_width": a.critic_width}}),
        );
        export_actor(&onnx, actor, a.task, prov)?;
        let s = common::judge(&onnx, a.task, a.val_seed0, a.val_episodes, ceiling, 1)?;
        Ok((onnx, s))
    };
    if !scratch {
        let (onnx, v) = validate(&actor, 0, "0")?;
        writeln!(
            log,
            "{}",
            serde_json::json!({"event": "validation", "env_steps": 0, "validation": common::summary_json(&v)})
        )?;
        eprintln!(
            "start: validation {}/{}/{} of {}",
            v.success,
            v.crash,
            v.episodes - v.success - v.crash,
            v.episodes
        );
        curve.push(CurvePoint {
            point: 0,
            env_steps: 0,
            grad_steps: 0,
            train_metric: 0.0,
            success: v.success_rate,
            crash: v.crash_rate,
            other: common::other_rate(&v),
            wall_s: t0.elapsed().as_secs_f64(),
        });
        best = Some((v.success_rate, -v.crash_rate, 0));
        std::fs::copy(&onnx, out.join("best.onnx"))?;
        std::fs::write(
            out.join("best.json"),
            export::checkpoint_json(&actor).to_string(),
        )?;
    }
    for step in 0..a.steps {
        if let Some(m) = a.max_wall_s {
            if t0.elapsed().as_secs_f64() > m {
                eprintln!("\nstopped at {step} env steps: wall-time limit {m} s");
                writeln!(
                    log,
                    "{}",
                    serde_json::json!({"event": "wall_limit", "env_steps": step})
                )?;
                break;
            }
        }
        // act
        enc_forward(&actor.enc, &actor.gain, &obs.depth[..], &mut ec);
        let h = Actor::head_input(&ec.feat, &obs.state);
        let mut act = [0.0f32; 3];
        if step < a.learning_starts && scratch {
            for v in act.iter_mut().take(n_act) {
                *v = rng.gen_range(-1.0..1.0);
            }
        } else {
            let y = actor.head.forward(&h, &mut hc);
            for k in 0..n_act {
                let z: f32 = (0..12).map(|_| rng.gen::<f32>()).sum::<f32>() - 6.0;
                act[k] = (y[k] + a.sigma * z).clamp(-1.0, 1.0);
            }
        }
        let tr = env.step(act).map_err(anyhow::Error::msg)?;
        let mut r = tr.reward;
        if let (Some(p), Some(Outcome::Crash | Outcome::OutOfArea)) =
            (a.terminal_penalty, tr.info.outcome)
        {
            r = p;
        }
        ep_reward += r as f64;
        let nh = if scratch {
            [0.0; HEAD_IN]
        } else {
            enc_forward(&actor.enc, &actor.gain, &tr.obs.depth[..], &mut ec_next);
            Actor::head_input(&ec_next.feat, &tr.obs.state)
        };
        replay.push(
            &obs.depth[..],
            &h,
            &obs.state,
            act,
            r,
            &tr.obs.depth[..],
            &nh,
            &tr.obs.state,
            tr.terminated,
        );
        if tr.terminated || tr.truncated {
            episode += 1;
            recent.push(ep_reward);
            if recent.len() > 20 {
                recent.remove(0);
            }
            ep_reward = 0.0;
            obs = env
                .reset(a.train_seed0 + episode)
                .map_err(anyhow::Error::msg)?;
        } else {
            obs = tr.obs;
        }
        // learn
        if step >= a.learning_starts && replay.n >= a.batch && step % a.train_every == 0 {
            grad_steps += 1;
            let idx: Vec<usize> = (0..a.batch).map(|_| rng.gen_range(0..replay.n)).collect();
            let chunk = a.batch.div_ceil(threads);
            let (actor_r, critics_r, t_critics_r, t_head_r, t_enc_r, replay_r) =
                (&actor, &critics, &t_critics, &t_head, &t_enc, &replay);
            // critic step: y = r + gamma (1 - done) min_i Q'_i(s', pi'(s') + noise)
            std::thread::scope(|sc| {
                for (w, ids) in workers.iter_mut().zip(idx.chunks(chunk)) {
                    sc.spawn(move || {
                        w.g_q[0].fill(0.0);
                        w.g_q[1].fill(0.0);
                        w.g_enc.fill(0.0);
                        w.feats.clear();
                        for &i in ids {
                            let (hcur, hnext) = if replay_r.pixels {
                                dequant(
                                    &mut w.dbuf,
                                    &replay_r.next_depth[i * DEPTH_LEN..(i + 1) * DEPTH_LEN],
                                );
                                enc_forward(t_enc_r, &actor_r.gain, &w.dbuf, &mut w.ec_next);
                                let hn =
                                    Actor::head_input(&w.ec_next.feat, &replay_r.next_state[i]);
                                dequant(
                                    &mut w.dbuf,
                                    &replay_r.depth[i * DEPTH_LEN..(i + 1) * DEPTH_LEN],
                                );
                                enc_forward(&actor_r.enc, &actor_r.gain, &w.dbuf, &mut w.ec);
                                (Actor::head_input(&w.ec.feat, &replay_r.state[i]), hn)
                            } else {
                                (replay_r.h[i], replay_r.next_h[i])
                            };
                            w.feats.push(hcur);
                            let an = t_head_r.forward(&hnext, &mut w.ac).to_vec();
                            let mut qin = [0.0f32; HEAD_IN + 3];
                            qin[..HEAD_IN].copy_from_slice(&hnext);
                            for k in 0..n_act {
                                let z: f32 = (0..12).map(|_| w.rng.gen::<f32>()).sum::<f32>() - 6.0;
                                let noise = (a.target_noise * z).clamp(-a.noise_clip, a.noise_clip);
                                qin[HEAD_IN + k] = (an[k] + noise).clamp(-1.0, 1.0);
                            }
                            let q1 =
                                t_critics_r[0].forward(&qin[..HEAD_IN + n_act], &mut w.qc[0])[0];
                            let q2 =
                                t_critics_r[1].forward(&qin[..HEAD_IN + n_act], &mut w.qc[1])[0];
                            let y = replay_r.reward[i]
                                + if replay_r.done[i] {
                                    0.0
                                } else {
                                    a.gamma * q1.min(q2)
                                };
                            qin[..HEAD_IN].copy_from_slice(&hcur);
                            qin[HEAD_IN..HEAD_IN + n_act]
                                .copy_from_slice(&replay_r.action[i][..n_act]);
                            let mut dh_total = [0.0f32; HEAD_IN + 3];
                            for c in 0..2 {
                                let q =
                                    critics_r[c].forward(&qin[..HEAD_IN + n_act], &mut w.qc[c])[0];
                                let dq = [2.0 * (q - y) / a.batch as f32];
                                let mut dx = [0.0f32; HEAD_IN + 3];
                                critics_r[c].backward(
                                    &mut w.qc[c],
                                    &dq,
                                    &mut w.g_q[c],
                                    Some(&mut dx[..HEAD_IN + n_act]),
                                );
                                for k in 0..FEATURES {
                                    dh_total[k] += dx[k];
                                }
                            }
                            if replay_r.pixels {
                                let mut df = [0.0f32; FEATURES];
                                df.copy_from_slice(&dh_total[..FEATURES]);
                                enc_backward(&actor_r.enc, &df, &mut w.ec, &mut w.g_enc);
                            }
                        }
                    });
                }
            });
            for c in 0..2 {
                let mut g = vec![0.0f32; critics[c].p.len()];
                for w in &workers {
                    for (x, y) in g.iter_mut().zip(&w.g_q[c]) {
                        *x += y;
                    }
                }
                opt_q[c].step(&mut critics[c].p, &g);
            }
            if scratch {
                let mut g = vec![0.0f32; ENC_PARAMS];
                for w in &workers {
                    for (x, y) in g.iter_mut().zip(&w.g_enc) {
                        *x += y;
                    }
                }
                opt_e.step(&mut actor.enc, &g);
            }
            // actor step (delayed): maximise Q1(s, pi(s)) [+ BC anchor]
            let actor_moves =
                grad_steps % a.policy_delay == 0 && step >= a.learning_starts + a.critic_warmup;
            if actor_moves {
                updates += 1;
                let (critic0, head_r, start_r) = (&critics[0], &actor.head, &start_head);
                let qs: Vec<f32> = std::thread::scope(|sc| {
                    let hs: Vec<_> = workers
                        .iter_mut()
                        .map(|w| {
                            sc.spawn(move || {
                                w.g_actor.fill(0.0);
                                let mut qsum = 0.0f32;
                                let mut sc0 = start_r.cache();
                                for i in 0..w.feats.len() {
                                    let f = w.feats[i];
                                    let y = head_r.forward(&f, &mut w.ac).to_vec();
                                    let mut qin = [0.0f32; HEAD_IN + 3];
                                    qin[..HEAD_IN].copy_from_slice(&f);
                                    qin[HEAD_IN..HEAD_IN + n_act].copy_from_slice(&y[..n_act]);
                                    let q =
                                        critic0.forward(&qin[..HEAD_IN + n_act], &mut w.qc[0])[0];
                                    qsum += q.abs();
                                    let mut dx = [0.0f32; HEAD_IN + 3];
                                    let scale = if a.bc_weight > 0.0 {
                                        1.0 / q_mean_abs.max(1e-3)
                                    } else {
                                        1.0
                                    };
                                    critic0.backward(
                                        &mut w.qc[0],
                                        &[-scale / a.batch as f32],
                                        // only dQ/da is wanted: the critic's own gradient
                                        // buffer (already applied) takes the rest
                                        &mut w.g_q[0],
                                        Some(&mut dx[..HEAD_IN + n_act]),
                                    );
                                    let mut da = [0.0f32; 3];
                                    da[..n_act].copy_from_slice(&dx[HEAD_IN..HEAD_IN + n_act]);
                                    if a.bc_weight > 0.0 {
                                        let y0 = start_r.forward(&f, &mut sc0).to_vec();
                                        for k in 0..n_act {
                                            da[k] += a.bc_weight * 2.0 * (y[k] - y0[k])
                                                / (a.batch * n_act) as f32;
                                        }
                                    }
                                    head_r.backward(&mut w.ac, &da[..n_act], &mut w.g_actor, None);
                                }
                                qsum
                            })
                        })
                        .collect();
                    hs.into_iter().map(|h| h.join().unwrap_or(0.0)).collect()
                });
                q_mean_abs = qs.iter().sum::<f32>() / a.batch as f32;
                let mut g = vec![0.0f32; actor.head.p.len()];
                for w in &workers {
                    for (x, y) in g.iter_mut().zip(&w.g_actor) {
                        *x += y;
                    }
                }
                opt_a.step(&mut actor.head.p, &g);
                polyak(&mut t_head.p, &actor.head.p, a.tau);
                for c in 0..2 {
                    polyak(&mut t_critics[c].p, &critics[c].p, a.tau);
                }
                if scratch {
                    polyak(&mut t_enc, &actor.enc, a.tau);
                }
            }
        }
        let mean_r = if recent.is_empty() {
            0.0
        } else {
            recent.iter().sum::<f64>() / recent.len() as f64
        };
        prog.inc(1, &format!("ep {episode} reward(20) {mean_r:.1}"));
        let done_all = step + 1 == a.steps;
        if (step + 1) % a.val_every == 0 || done_all {
            let (onnx, v) = validate(&actor, step + 1, &format!("{}", step + 1))?;
            std::fs::write(
                out.join(format!("actor_{}.json", step + 1)),
                export::checkpoint_json(&actor).to_string(),
            )?;
            let p = CurvePoint {
                point: curve.len() as u32,
                env_steps: step + 1,
                grad_steps,
                train_metric: mean_r,
                success: v.success_rate,
                crash: v.crash_rate,
                other: common::other_rate(&v),
                wall_s: t0.elapsed().as_secs_f64(),
            };
            writeln!(
                log,
                "{}",
                serde_json::json!({"event": "validation", "env_steps": step + 1, "grad_steps": grad_steps, "actor_updates": updates, "episodes": episode, "mean_reward_20": mean_r, "validation": common::summary_json(&v), "wall_s": p.wall_s})
            )?;
            eprintln!(
                "\n{} env steps: validation {}/{}/{} of {}, reward(20) {mean_r:.1}",
                step + 1,
                v.success,
                v.crash,
                v.episodes - v.success - v.crash,
                v.episodes
            );
            curve.push(p);
            common::write_curve(
                &out,
                &format!(
                    "TD3 {} seed {}{}",
                    a.task.world_name(),
                    a.seed,
                    if scratch {
                        " from scratch"
                    } else {
                        " fine-tune"
                    }
                ),
                &curve,
            )?;
            let key = (v.success_rate, -v.crash_rate, step + 1);
            if best.is_none_or(|b| (key.0, key.1) > (b.0, b.1)) {
                best = Some(key);
                std::fs::copy(&onnx, out.join("best.onnx"))?;
                std::fs::write(
                    out.join("best.json"),
                    export::checkpoint_json(&actor).to_string(),
                )?;
            }
        }
    }
    if let Some((s, c, at)) = best {
        writeln!(
            log,
            "{}",
            serde_json::json!({"event": "selected", "env_steps": at, "success": s, "crash": -c, "wall_s": t0.elapsed().as_secs_f64()})
        )?;
    }
    Ok(out.join("best.onnx"))
}
