//! The off-policy core the DDPG-style methods share (DDPG, D3PG, ACT-*, FT-COMB, ADRL):
//! replay bookkeeping, storing the actors' steps, drawing batches, exploration noise,
//! and restoring saved tensors.

use std::collections::BTreeMap;

use adrl_common::config::Config;
use tch::Tensor;

use super::{LockstepStep, LogWindow, Replies, TrainContext};
use crate::records::LossKey;
use crate::replay::{Arrival, Replay};
use crate::training::{GroupBatch, UpdateClock};

/// What the DDPG-style methods keep besides their networks.
pub struct Bookkeeping {
    /// In a fixed order per method (ADRL: the workers' own, then the lockstep one).
    pub replays: Vec<Replay>,
    pub clock: UpdateClock,
    /// The latest loss of each network, for the logs.
    pub losses: BTreeMap<LossKey, f64>,
}

impl Bookkeeping {
    pub fn new(replays: Vec<Replay>) -> Bookkeeping {
        Bookkeeping { replays, clock: UpdateClock::default(), losses: BTreeMap::new() }
    }

    /// A log window with a fixed exploration level for `actors` actors, the losses, and
    /// the replay sizes (worker replays unless `lockstep`).
    pub fn window(&self, eps: f64, actors: usize, lockstep: bool) -> LogWindow {
        let sizes: Vec<usize> = self.replays.iter().map(|r| r.len()).collect();
        LogWindow {
            eps: vec![eps; actors],
            losses: self.losses.clone(),
            worker_replay: if lockstep { Vec::new() } else { sizes.clone() },
            global_replay: if lockstep { sizes.iter().sum() } else { 0 },
            ..Default::default()
        }
    }
}

/// Store each actor's reply of an independent tick in that actor's replay.
pub fn push_own_steps(replays: &mut [Replay], replies: &Replies) {
    for (&w, r) in replies {
        let dim = replays[w].action_dim;
        replays[w].push(crate::replay::Arrival {
            frames: &r.frame,
            live_mask: 1,
            flags: r.header.flags,
            action: r.applied_action(dim),
            reward: r.header.reward as f32,
            reward_c: r.header.reward as f32,
        });
    }
}

/// One batch per worker from its own replay, as one group batch; `active` marks the
/// workers whose replay has `warmup` arrivals (the others ride along with a copy of
/// another's batch and count zero). None before any replay is ready. With `returns`, only
/// transitions of finished episodes, and their discounted returns [N, B, 1].
pub fn own_batches(
    replays: &[Replay],
    n: usize,
    warmup: usize,
    returns: bool,
    ctx: &mut TrainContext,
) -> Option<(GroupBatch, Vec<bool>, Option<Tensor>)> {
    let mut drawn: Vec<Option<(crate::replay::Batch, Option<Tensor>)>> = replays
        .iter()
        .map(|r| {
            if r.len() < warmup {
                return None;
            }
            if returns {
                r.sample_with_returns(n, None, ctx.rng, ctx.device).map(|(b, g)| (b, Some(g)))
            } else {
                r.sample(n, None, ctx.rng, ctx.device).map(|b| (b, None))
            }
        })
        .collect();
    let active: Vec<bool> = drawn.iter().map(|d| d.is_some()).collect();
    let stand_in =
        drawn.iter().flatten().next().map(|(b, g)| (b.shallow_clone(), g.as_ref().map(|g| g.shallow_clone())))?;
    for d in drawn.iter_mut().filter(|d| d.is_none()) {
        *d = Some((stand_in.0.shallow_clone(), stand_in.1.as_ref().map(|g| g.shallow_clone())));
    }
    let (batches, mc): (Vec<crate::replay::Batch>, Vec<Option<Tensor>>) = drawn.into_iter().flatten().unzip();
    let mc = returns.then(|| Tensor::stack(&mc.into_iter().flatten().collect::<Vec<_>>(), 0));
    Some((GroupBatch::of_own(&batches), active, mc))
}

pub use crate::training::copy_saved;

/// Transitions sampled for each diagnostics window.
pub const DIAGNOSTIC_BATCH: usize = 256;

/// Store a lockstep step in a replay of all views (shared by the lockstep baselines).
pub fn push_lockstep(replay: &mut Replay, step: &LockstepStep, reward_c: f64) {
    replay.push(Arrival {
        frames: &step.frames,
        live_mask: step.live_mask,
        flags: step.flags,
        action: step.action,
        reward: step.reward as f32,
        reward_c: reward_c as f32,
    });
}

/// A training batch of a lockstep replay once it holds `ddpg.warmup` steps.
pub fn lockstep_batch(replay: &Replay, cfg: &Config, ctx: &mut TrainContext) -> Option<crate::replay::Batch> {
    if replay.len() < cfg.ddpg.warmup {
        return None;
    }
    replay.sample(cfg.ddpg.batch_size, None, ctx.rng, ctx.device)
}

/// summary.json fields of a method with one lockstep replay.
pub fn lockstep_summary(replay: &Replay) -> serde_json::Map<String, serde_json::Value> {
    let mut m = serde_json::Map::new();
    m.insert("global_replay_size".into(), serde_json::json!(replay.len()));
    m.insert("bytes_per_global_arrival".into(), serde_json::json!(replay.bytes_per_arrival()));
    m
}
