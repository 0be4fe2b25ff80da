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

use std::io::Write as _;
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

/// One worker thread's caches and gradient buffers for its share of a minibatch.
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

/// What TD3 trains: the actor, twin critics on its features, their targets and
/// optimisers, and the workers that share a minibatch.
struct Learner {
    actor: Actor,
    /// The head the run started from (the TD3+BC anchor).
    start_head: Mlp,
    critics: [Mlp; 2],
    t_critics: [Mlp; 2],
    t_head: Mlp,
    t_enc: Vec<f32>,
    opt_q: [Adam; 2],
    opt_a: Adam,
    opt_e: Adam,
    workers: Vec<Worker>,
    /// Mean |Q| of the last actor step (the TD3+BC normaliser).
    q_mean_abs: f32,
    grad_steps: u64,
    updates: u64,
    /// From scratch: the encoder trains too and the replay keeps pixels.
    scratch: bool,
}

impl Learner {
    /// The actor from `--init` (or random), random critics, targets as copies.
    fn new(a: &Td3Args, rng: &mut ChaCha8Rng) -> Result<Self> {
        let n_act = a.task.actions();
        let scratch = a.init.is_none();
        let actor = match &a.init {
            Some(p) => export::actor_from_checkpoint(p)?,
            None => Actor::new(n_act, signed_halves_gain(), rng),
        };
        anyhow::ensure!(
            actor.actions() == n_act,
            "checkpoint has {} actions, task {n_act}",
            actor.actions()
        );
        let cw = a.critic_width;
        let critics = [
            Mlp::new(&[HEAD_IN + n_act, cw, cw, 1], false, rng),
            Mlp::new(&[HEAD_IN + n_act, cw, cw, 1], false, rng),
        ];
        let workers = (0..a.threads.max(1))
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
        Ok(Self {
            start_head: actor.head.clone(),
            t_critics: critics.clone(),
            t_head: actor.head.clone(),
            t_enc: actor.enc.clone(),
            opt_q: [
                Adam::new(critics[0].p.len(), a.lr),
                Adam::new(critics[1].p.len(), a.lr),
            ],
            opt_a: Adam::new(actor.head.p.len(), a.lr),
            opt_e: Adam::new(ENC_PARAMS, a.lr),
            critics,
            actor,
            workers,
            q_mean_abs: 1.0,
            grad_steps: 0,
            updates: 0,
            scratch,
        })
    }

    /// One gradient step of the critics on the minibatch `idx` (and of the shared encoder
    /// from scratch), then, every `policy_delay` steps after the warm-up, one of the actor
    /// and the targets.
    fn learn(&mut self, a: &Td3Args, replay: &Replay, idx: &[usize], step: u64) {
        self.grad_steps += 1;
        self.critic_step(a, replay, idx);
        if self.grad_steps % a.policy_delay == 0 && step >= a.learning_starts + a.critic_warmup {
            self.updates += 1;
            self.actor_step(a);
            polyak(&mut self.t_head.p, &self.actor.head.p, a.tau);
            for c in 0..2 {
                polyak(&mut self.t_critics[c].p, &self.critics[c].p, a.tau);
            }
            if self.scratch {
                polyak(&mut self.t_enc, &self.actor.enc, a.tau);
            }
        }
    }

    /// y = r + gamma (1 - done) min_i Q'_i(s', pi'(s') + noise); MSE of both critics to y.
    fn critic_step(&mut self, a: &Td3Args, replay: &Replay, idx: &[usize]) {
        let n_act = a.task.actions();
        let chunk = a.batch.div_ceil(self.workers.len());
        let (actor_r, critics_r, t_critics_r, t_head_r, t_enc_r, replay_r) = (
            &self.actor,
            &self.critics,
            &self.t_critics,
            &self.t_head,
            &self.t_enc,
            replay,
        );
        std::thread::scope(|sc| {
            for (w, ids) in self.workers.iter_mut().zip(idx.chunks(chunk)) {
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
                            let hn = Actor::head_input(&w.ec_next.feat, &replay_r.next_state[i]);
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
                        let q1 = t_critics_r[0].forward(&qin[..HEAD_IN + n_act], &mut w.qc[0])[0];
                        let q2 = t_critics_r[1].forward(&qin[..HEAD_IN + n_act], &mut w.qc[1])[0];
                        let y = replay_r.reward[i]
                            + if replay_r.done[i] {
                                0.0
                            } else {
                                a.gamma * q1.min(q2)
                            };
                        qin[..HEAD_IN].copy_from_slice(&hcur);
                        qin[HEAD_IN..HEAD_IN + n_act].copy_from_slice(&replay_r.action[i][..n_act]);
                        let mut dh_total = [0.0f32; HEAD_IN + 3];
                        for c in 0..2 {
                            let q = critics_r[c].forward(&qin[..HEAD_IN + n_act], &mut w.qc[c])[0];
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
            let mut g = vec![0.0f32; self.critics[c].p.len()];
            for w in &self.workers {
                for (x, y) in g.iter_mut().zip(&w.g_q[c]) {
                    *x += y;
                }
            }
            self.opt_q[c].step(&mut self.critics[c].p, &g);
        }
        if self.scratch {
            let mut g = vec![0.0f32; ENC_PARAMS];
            for w in &self.workers {
                for (x, y) in g.iter_mut().zip(&w.g_enc) {
                    *x += y;
                }
            }
            self.opt_e.step(&mut self.actor.enc, &g);
        }
    }

    /// Maximise Q1(s, pi(s)) over the minibatch's features [+ the BC anchor's pull].
    fn actor_step(&mut self, a: &Td3Args) {
        let n_act = a.task.actions();
        let q_mean_abs = self.q_mean_abs;
        let (critic0, head_r, start_r) = (&self.critics[0], &self.actor.head, &self.start_head);
        let qs: Vec<f32> = std::thread::scope(|sc| {
            let hs: Vec<_> = self
                .workers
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
                            let q = critic0.forward(&qin[..HEAD_IN + n_act], &mut w.qc[0])[0];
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
        self.q_mean_abs = qs.iter().sum::<f32>() / a.batch as f32;
        let mut g = vec![0.0f32; self.actor.head.p.len()];
        for w in &self.workers {
            for (x, y) in g.iter_mut().zip(&w.g_actor) {
                *x += y;
            }
        }
        self.opt_a.step(&mut self.actor.head.p, &g);
    }
}

/// The environment side of the run: the current observation, the episode count and the
/// last 20 episodes' returns.
struct Explorer {
    obs: sim_harness::env::Obs,
    ec: EncCache,
    ec_next: EncCache,
    hc: MlpCache,
    episode: u64,
    ep_reward: f64,
    recent: Vec<f64>,
}

impl Explorer {
    /// Act (random before `learning_starts` from scratch, else the actor plus Gaussian
    /// noise), step the world, store the transition, reset at an episode's end.
    fn step(
        &mut self,
        a: &Td3Args,
        actor: &Actor,
        env: &mut sim_harness::env::Env,
        replay: &mut Replay,
        rng: &mut ChaCha8Rng,
        step: u64,
    ) -> Result<()> {
        let n_act = a.task.actions();
        let scratch = a.init.is_none();
        enc_forward(&actor.enc, &actor.gain, &self.obs.depth[..], &mut self.ec);
        let h = Actor::head_input(&self.ec.feat, &self.obs.state);
        let mut act = [0.0f32; 3];
        if step < a.learning_starts && scratch {
            for v in act.iter_mut().take(n_act) {
                *v = rng.gen_range(-1.0..1.0);
            }
        } else {
            let y = actor.head.forward(&h, &mut self.hc);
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
        self.ep_reward += r as f64;
        let nh = if scratch {
            [0.0; HEAD_IN]
        } else {
            enc_forward(
                &actor.enc,
                &actor.gain,
                &tr.obs.depth[..],
                &mut self.ec_next,
            );
            Actor::head_input(&self.ec_next.feat, &tr.obs.state)
        };
        replay.push(
            &self.obs.depth[..],
            &h,
            &self.obs.state,
            act,
            r,
            &tr.obs.depth[..],
            &nh,
            &tr.obs.state,
            tr.terminated,
        );
        if tr.terminated || tr.truncated {
            self.episode += 1;
            self.recent.push(self.ep_reward);
            if self.recent.len() > 20 {
                self.recent.remove(0);
            }
            self.ep_reward = 0.0;
            self.obs = env
                .reset(a.train_seed0 + self.episode)
                .map_err(anyhow::Error::msg)?;
        } else {
            self.obs = tr.obs;
        }
        Ok(())
    }

    /// Mean return of the last 20 episodes (0 before the first ends).
    fn mean_reward(&self) -> f64 {
        if self.recent.is_empty() {
            0.0
        } else {
            self.recent.iter().sum::<f64>() / self.recent.len() as f64
        }
    }
}

/// The run's record: `log.jsonl`, the held-out curve, and the best point so far
/// (`best.onnx` / `best.json`).
struct RunRecord {
    out: PathBuf,
    log: std::fs::File,
    curve: Vec<CurvePoint>,
    best: Option<(f64, f64, u64)>,
    t0: Instant,
    title: String,
}

impl RunRecord {
    fn start(out: &std::path::Path, a: &Td3Args) -> Result<Self> {
        let scratch = a.init.is_none();
        let mut log = std::fs::File::create(out.join("log.jsonl")).context("log.jsonl")?;
        writeln!(
            log,
            "{}",
            serde_json::json!({"event": "start", "command": common::command_line(), "commit": common::git_commit(), "scratch": scratch})
        )?;
        Ok(Self {
            out: out.to_path_buf(),
            log,
            curve: Vec::new(),
            best: None,
            t0: Instant::now(),
            title: format!(
                "TD3 {} seed {}{}",
                a.task.world_name(),
                a.seed,
                if scratch {
                    " from scratch"
                } else {
                    " fine-tune"
                }
            ),
        })
    }

    fn wall_s(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    /// Export `actor` at `steps` and fly it on the validation seeds.
    fn validate(
        &self,
        a: &Td3Args,
        actor: &Actor,
        steps: u64,
        tag: &str,
    ) -> Result<(PathBuf, sim_harness::env::eval::Summary)> {
        let scratch = a.init.is_none();
        let ceiling = a.ceiling.or(a.task.default_ceiling());
        let onnx = self.out.join(format!("actor_{tag}.onnx"));
        let prov = provenance(
            "td3",
            serde_json::json!({"task": a.task, "seed": a.seed, "scratch": scratch, "init": a.init, "env_steps": steps, "train_seeds": format!("{}+k", a.train_seed0), "validation_seeds": format!("{}..{}", a.val_seed0, a.val_seed0 + a.val_episodes as u64 - 1), "hyper": {"gamma": a.gamma, "lr": a.lr, "batch": a.batch, "tau": a.tau, "policy_delay": a.policy_delay, "target_noise": a.target_noise, "noise_clip": a.noise_clip, "sigma": a.sigma, "learning_starts": a.learning_starts, "buffer": a.buffer, "train_every": a.train_every, "terminal_penalty": a.terminal_penalty, "bc_weight": a.bc_weight, "critic_width": a.critic_width}}),
        );
        export_actor(&onnx, actor, a.task, prov)?;
        let s = common::judge(&onnx, a.task, a.val_seed0, a.val_episodes, ceiling, 1)?;
        Ok((onnx, s))
    }

    /// The starting actor's validation (a fine-tune starts from a file that already flies).
    fn start_point(&mut self, a: &Td3Args, actor: &Actor) -> Result<()> {
        let (onnx, v) = self.validate(a, actor, 0, "0")?;
        writeln!(
            self.log,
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
        self.curve.push(CurvePoint {
            point: 0,
            env_steps: 0,
            grad_steps: 0,
            train_metric: 0.0,
            success: v.success_rate,
            crash: v.crash_rate,
            other: common::other_rate(&v),
            wall_s: self.wall_s(),
        });
        self.best = Some((v.success_rate, -v.crash_rate, 0));
        self.save_best(&onnx, actor)
    }

    /// `best.onnx` and `best.json`: the point chosen so far.
    fn save_best(&self, onnx: &std::path::Path, actor: &Actor) -> Result<()> {
        std::fs::copy(onnx, self.out.join("best.onnx"))?;
        std::fs::write(
            self.out.join("best.json"),
            export::checkpoint_json(actor).to_string(),
        )?;
        Ok(())
    }

    /// A validation point after `steps` env steps: log line, curve, checkpoint, and the
    /// best file when it beats the best so far (success first, then fewer crashes).
    fn point(
        &mut self,
        a: &Td3Args,
        learner: &Learner,
        explorer: &Explorer,
        steps: u64,
    ) -> Result<()> {
        let actor = &learner.actor;
        let mean_r = explorer.mean_reward();
        let (onnx, v) = self.validate(a, actor, steps, &format!("{steps}"))?;
        std::fs::write(
            self.out.join(format!("actor_{steps}.json")),
            export::checkpoint_json(actor).to_string(),
        )?;
        let p = CurvePoint {
            point: self.curve.len() as u32,
            env_steps: steps,
            grad_steps: learner.grad_steps,
            train_metric: mean_r,
            success: v.success_rate,
            crash: v.crash_rate,
            other: common::other_rate(&v),
            wall_s: self.wall_s(),
        };
        writeln!(
            self.log,
            "{}",
            serde_json::json!({"event": "validation", "env_steps": steps, "grad_steps": learner.grad_steps, "actor_updates": learner.updates, "episodes": explorer.episode, "mean_reward_20": mean_r, "validation": common::summary_json(&v), "wall_s": p.wall_s})
        )?;
        eprintln!(
            "\n{steps} env steps: validation {}/{}/{} of {}, reward(20) {mean_r:.1}",
            v.success,
            v.crash,
            v.episodes - v.success - v.crash,
            v.episodes
        );
        self.curve.push(p);
        common::write_curve(&self.out, &self.title, &self.curve)?;
        let key = (v.success_rate, -v.crash_rate, steps);
        if self.best.is_none_or(|b| (key.0, key.1) > (b.0, b.1)) {
            self.best = Some(key);
            self.save_best(&onnx, actor)?;
        }
        Ok(())
    }

    /// The wall-time limit (`--max-wall-s`), logged when it ends the run.
    fn past_wall_limit(&mut self, a: &Td3Args, step: u64) -> Result<bool> {
        let Some(m) = a.max_wall_s else {
            return Ok(false);
        };
        if self.wall_s() <= m {
            return Ok(false);
        }
        eprintln!("\nstopped at {step} env steps: wall-time limit {m} s");
        writeln!(
            self.log,
            "{}",
            serde_json::json!({"event": "wall_limit", "env_steps": step})
        )?;
        Ok(true)
    }

    /// The chosen point, logged; its file is `best.onnx`.
    fn finish(mut self) -> Result<PathBuf> {
        if let Some((s, c, at)) = self.best {
            writeln!(
                self.log,
                "{}",
                serde_json::json!({"event": "selected", "env_steps": at, "success": s, "crash": -c, "wall_s": self.wall_s()})
            )?;
        }
        Ok(self.out.join("best.onnx"))
    }
}

/// Run TD3; returns the best validated ONNX file.
pub fn run(a: &Td3Args) -> Result<PathBuf> {
    let out = common::out_dir(&a.out)?;
    let ceiling = a.ceiling.or(a.task.default_ceiling());
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed);
    let mut learner = Learner::new(a, &mut rng)?;
    let scratch = learner.scratch;
    let mut replay = Replay::new(a.buffer, scratch);
    let mut env = a.task.env(ceiling)?;
    let mut record = RunRecord::start(&out, a)?;
    let mut explorer = Explorer {
        obs: env.reset(a.train_seed0).map_err(anyhow::Error::msg)?,
        ec: EncCache::default(),
        ec_next: EncCache::default(),
        hc: learner.actor.head.cache(),
        episode: 0,
        ep_reward: 0.0,
        recent: Vec::new(),
    };
    let mut prog = Progress::new(
        &format!(
            "td3 {} seed {}{}",
            a.task.world_name(),
            a.seed,
            if scratch { " scratch" } else { "" }
        ),
        a.steps,
    );
    if !scratch {
        record.start_point(a, &learner.actor)?;
    }
    for step in 0..a.steps {
        if record.past_wall_limit(a, step)? {
            break;
        }
        explorer.step(a, &learner.actor, &mut env, &mut replay, &mut rng, step)?;
        if step >= a.learning_starts && replay.n >= a.batch && step % a.train_every == 0 {
            let idx: Vec<usize> = (0..a.batch).map(|_| rng.gen_range(0..replay.n)).collect();
            learner.learn(a, &replay, &idx, step);
        }
        prog.inc(
            1,
            &format!(
                "ep {} reward(20) {:.1}",
                explorer.episode,
                explorer.mean_reward()
            ),
        );
        if (step + 1) % a.val_every == 0 || step + 1 == a.steps {
            record.point(a, &learner, &explorer, step + 1)?;
        }
    }
    record.finish()
}
