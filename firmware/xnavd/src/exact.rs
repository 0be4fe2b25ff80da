//! Exact head Shapley beside the control loop: the loop hands over each tick's 14 head
//! inputs (latest wins), a worker thread computes all 2^14 coalitions at a bounded rate
//! and hands the newest result back (latest wins). The loop never waits for it, and a
//! slow worker only lowers the rate at which exact values reach the flight log.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use xnav_policy::{ExactHeadShapley, HEAD_INPUTS};

pub use xnav_logic::ports::ExactResult;
use xnav_logic::ports::ExactShapley;

use crate::slots::{triple_buffer, TripleConsumer, TripleProducer};

/// One tick's head inputs and the reference's, for the worker.
#[derive(Clone, Copy, Debug, Default)]
pub struct ExactRequest {
    /// The tick these inputs belong to.
    pub tick: u64,
    /// Head inputs of the tick.
    pub x: [f32; HEAD_INPUTS],
    /// Head inputs of the DeepSHAP reference (the "absent" values).
    pub r: [f32; HEAD_INPUTS],
}

/// The loop's end: post requests, collect results; never blocks, never allocates.
pub struct ExactLane {
    req: TripleProducer<ExactRequest>,
    res: TripleConsumer<ExactResult>,
    stats: Arc<ExactStats>,
}

/// Counters for the health report and tests.
#[derive(Debug, Default)]
pub struct ExactStats {
    /// Explanations finished.
    pub done: AtomicU64,
    /// Time of the last one (ns).
    pub last_ns: AtomicU64,
}

impl ExactLane {
    /// Hand over this tick's head inputs (replaces an unconsumed older request).
    pub fn post(&mut self, tick: u64, x: &[f32; HEAD_INPUTS], r: &[f32; HEAD_INPUTS]) {
        let b = self.req.back_mut();
        b.tick = tick;
        b.x = *x;
        b.r = *r;
        self.req.publish();
    }

    /// The newest result not taken yet.
    pub fn take(&mut self) -> Option<ExactResult> {
        if self.res.refresh() {
            self.res.get().copied()
        } else {
            None
        }
    }

    /// Shared counters.
    pub fn stats(&self) -> &Arc<ExactStats> {
        &self.stats
    }
}

impl ExactShapley for ExactLane {
    fn post(&mut self, tick: u64, x: &[f32; HEAD_INPUTS], r: &[f32; HEAD_INPUTS]) {
        ExactLane::post(self, tick, x, r)
    }

    fn take(&mut self) -> Option<ExactResult> {
        ExactLane::take(self)
    }
}

/// Start the worker thread at most `hz` explanations a second; it stops when `stop` is set.
pub fn spawn(
    mut explainer: ExactHeadShapley,
    hz: f32,
    stop: Arc<AtomicBool>,
) -> std::io::Result<(ExactLane, std::thread::JoinHandle<()>)> {
    let (req_tx, mut req_rx) = triple_buffer(ExactRequest::default);
    let (mut res_tx, res_rx) = triple_buffer(ExactResult::default);
    let stats = Arc::new(ExactStats::default());
    let st = stats.clone();
    let period = Duration::from_secs_f64(1.0 / hz.max(0.1) as f64);
    let handle = std::thread::Builder::new()
        .name("xnav-exact".into())
        .spawn(move || {
            if let Err(msg) =
                crate::sched::lower_thread_priority(crate::sched::helper_nice::EXACT_LANE)
            {
                tracing::warn!("{msg}");
            }
            let mut next = Instant::now();
            while !stop.load(Ordering::Relaxed) {
                let now = Instant::now();
                if now < next {
                    std::thread::sleep((next - now).min(Duration::from_millis(20)));
                    continue;
                }
                if !req_rx.refresh() {
                    std::thread::sleep(Duration::from_millis(2));
                    continue;
                }
                let Some(req) = req_rx.get().copied() else {
                    continue;
                };
                let t0 = Instant::now();
                let out = res_tx.back_mut();
                out.tick = req.tick;
                explainer.explain(&req.x, &req.r, &mut out.values);
                res_tx.publish();
                st.done.fetch_add(1, Ordering::Relaxed);
                st.last_ns
                    .store(t0.elapsed().as_nanos() as u64, Ordering::Relaxed);
                next = t0 + period;
            }
        })?;
    Ok((
        ExactLane {
            req: req_tx,
            res: res_rx,
            stats,
        },
        handle,
    ))
}
