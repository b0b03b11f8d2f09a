//! The lockstep stage: every live actor steps its own copy of one world with the same
//! action, so the copies stay identical (MuJoCo is deterministic) and each is one camera on
//! the same state. The runtime runs the shared episodes: a common reset seed, who takes
//! part, divergence checks by state hash and reward, the episode's return; the method
//! stores each step and picks the next action.

use adrl_common::protocol::{Control, ControlKind, flags};
use anyhow::Result;

use super::Learner;
use super::training_thread::{self, Trainee};
use crate::algorithms::{LockstepStep, Replies, TickProgress};
use adrl_common::protocol::Stage;

/// The lockstep episode in progress.
pub struct LockEpisode {
    pub members: u32,
    pub seed: u64,
    /// The action chosen for the current state, applied on the next tick.
    pub next_action: Vec<f32>,
    /// A_k: the workers' actions at the current state (eq:delta0), and who was live.
    pub worker_actions: Vec<Vec<f32>>,
    pub live: Vec<bool>,
    pub ret: f64,
    pub ret_c: f64,
    pub len: u64,
}

impl LockEpisode {
    pub fn new(members: u32, seed: u64, views: usize, action_dim: usize) -> LockEpisode {
        LockEpisode {
            members,
            seed,
            next_action: vec![0.0; action_dim],
            worker_actions: vec![Vec::new(); views],
            live: vec![false; views],
            ret: 0.0,
            ret_c: 0.0,
            len: 0,
        }
    }
}

impl Learner {
    /// A step with the chosen action in a running episode, else a reset with a new seed.
    pub(super) fn lockstep_control(&mut self, c: &mut Control, available: u32) {
        let live = self.live_mask();
        match &self.lock {
            Some(lock) => {
                c.kind = ControlKind::Step;
                c.expect_mask = lock.members & live;
                c.action[..self.action_dim].copy_from_slice(&lock.next_action);
            }
            None => {
                c.kind = ControlKind::Reset;
                c.expect_mask = available;
                c.seed = self.cfg.run.seed.wrapping_mul(1_000_003).wrapping_add(self.counters.lockstep_episodes);
            }
        }
    }

    pub(super) fn store_lockstep(&mut self, ctrl: &Control, replies: &Replies) -> Result<TickProgress> {
        self.settle()?;
        let nothing = TickProgress { stage: Stage::Lockstep, env_steps: self.counters.env_steps };
        let Some((_, reference)) = replies.iter().next() else { return Ok(nothing) };
        let Some(mut lock) = self.lock.take() else { return Ok(nothing) };
        let h0 = reference.header;
        // MuJoCo is deterministic: every instance fed the same actions must agree.
        if replies.values().any(|r| r.header.state_hash != h0.state_hash || r.header.reward != h0.reward) {
            self.counters.lockstep_divergences += 1;
            if self.counters.lockstep_divergences.is_power_of_two() {
                eprintln!(
                    "learner: lockstep instances diverged at tick {} (episode seed {}): state hashes {:?}",
                    ctrl.tick,
                    lock.seed,
                    replies.iter().map(|(w, r)| (*w, r.header.state_hash)).collect::<Vec<_>>()
                );
            }
        }
        let live: Vec<bool> = (0..self.views).map(|w| replies.contains_key(&w)).collect();
        let mut frames = vec![0u8; self.views * self.frame_len];
        for (&w, r) in replies {
            frames[w * self.frame_len..(w + 1) * self.frame_len].copy_from_slice(&r.frame);
        }
        let live_mask = live.iter().enumerate().filter(|(_, l)| **l).fold(0u8, |m, (w, _)| m | (1 << w));
        let first = ctrl.kind == ControlKind::Reset;
        let step_flags = if first { flags::FIRST } else { h0.flags & (flags::TERMINATED | flags::TRUNCATED) };
        let reward = if first { 0.0 } else { h0.reward };
        let step = LockstepStep {
            first,
            replies,
            live,
            frames,
            live_mask,
            flags: step_flags,
            reward,
            action: &lock.next_action,
            prev_worker_actions: &lock.worker_actions,
            prev_live: &lock.live,
        };
        let stored = training_thread::lock(&self.trainee)?.method.lockstep_role()?.store_lockstep(&step)?;
        for &w in replies.keys() {
            self.counters.actors[w].stored += 1;
        }
        self.counters.lockstep_steps += 1;
        if !first {
            self.counters.env_steps += 1;
        }
        let nothing = TickProgress { stage: Stage::Lockstep, env_steps: self.counters.env_steps };
        if step.done() {
            drop(step);
            let (ret, ret_c, len) = (lock.ret + reward, lock.ret_c + stored.reward_c.unwrap_or(reward), lock.len + 1);
            self.counters.lockstep_episodes += 1;
            self.episode_done("global", ret, Some(ret_c), len, &h0)?;
            return Ok(nothing);
        }
        if !first {
            // The workers' disagreement at the state where the action was chosen (eq:delta0),
            // for the logs of every lockstep method.
            let deltas = crate::attention::deviations(step.prev_worker_actions, step.prev_live);
            let n_live = step.prev_live.iter().filter(|l| **l).count().max(1) as f64;
            self.window.deviation_sum += deltas.iter().sum::<f64>() / n_live;
            // Counted with its deviation: a reset step has none, and must not dilute the mean.
            self.window.lockstep_steps += 1;
        }
        let next = {
            let mut t = training_thread::lock(&self.trainee)?;
            let Trainee { method, rng } = &mut *t;
            let mut next = method.lockstep_role()?.lockstep_action(&step, rng);
            if self.warming_up() {
                // The exploration.random_steps warm-up: a uniformly random action for everyone.
                adrl_common::exploration::uniform_fill(&mut next.action, rng);
            }
            next
        };
        let reports = step.view_reports(self.views, self.action_dim);
        let live = step.live;
        if !first {
            lock.ret += reward;
            lock.ret_c += stored.reward_c.unwrap_or(reward);
            lock.len += 1;
        }
        lock.next_action = next.action;
        lock.worker_actions = reports.worker_actions;
        lock.live = live;
        self.lock = Some(lock);
        Ok(nothing)
    }
}
