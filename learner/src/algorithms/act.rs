//! ACT-AVG, ACT-CNT, ACT-MJV (paper, section "Baselines", after Wiering & van Hasselt): one
//! DDPG worker per camera; all actors step one world in lockstep, and the applied action
//! combines the workers' actions a^(w) by the rule of `combine` (average, medoid, per-
//! dimension majority of 10 bins). Every worker trains on its own camera's frames with the
//! action that was applied. The rule is the only difference between the three.

use std::collections::{BTreeMap, HashMap};

use adrl_common::config::Config;
use adrl_common::exploration::add_gaussian_noise;
use adrl_common::nets::FeatureSource;
use adrl_common::protocol::Stage;
use anyhow::{Result, bail};
use rand::rngs::StdRng;
use tch::Tensor;

use super::off_policy::{Bookkeeping, DIAGNOSTIC_BATCH, lockstep_batch, lockstep_summary, push_lockstep};
use super::{
    ActingPolicy, ActorPlan, BuildContext, Checkpointed, Learn, Lockstep, LockstepAction, LockstepStep, LockstepStored,
    LogWindow, Method, MethodKind, Reporting, Stages, TrainContext, plans,
};
use crate::combine::{self, Rule};
use crate::records::{LossKey, LossTerm};
use crate::training::{Diagnostics, GroupBatch, Workers};

pub struct Act {
    cfg: Config,
    rule: Rule,
    /// One worker per camera.
    workers: Workers,
    /// One replay of lockstep steps: every view's frame, the applied action, the reward.
    book: Bookkeeping,
}

impl MethodKind for Act {
    fn actor_plan(_cfg: &Config, actor: usize) -> ActorPlan {
        plans::camera_per_actor(actor, FeatureSource::Encoder)
    }

    fn build(ctx: &BuildContext) -> Result<Act> {
        let (cfg, d) = (ctx.cfg, &ctx.cfg.ddpg);
        let Some(rule) = combine::rule_of(cfg.run.algo) else {
            bail!("{} is not an action-combination baseline", cfg.run.algo.name())
        };
        let spec = ctx.spec();
        Ok(Act {
            cfg: cfg.clone(),
            rule,
            workers: Workers::new(&spec, ctx.views(), ctx.device, d.actor_lr, d.critic_lr)
                .with_member_threads(ctx.cfg.net.member_threads())
                .with_pre_tanh_penalty(d.pre_tanh_penalty),
            book: Bookkeeping::new(vec![ctx.replay(ctx.views())]),
        })
    }
}

impl Method for Act {
    fn lockstep(&mut self) -> Option<&mut dyn Lockstep> {
        Some(self)
    }
}

impl Stages for Act {
    fn stage(&self) -> Stage {
        Stage::Lockstep
    }

    fn progress_label(&self) -> String {
        self.cfg.run.algo.label().to_string()
    }
}

impl Lockstep for Act {
    fn store_lockstep(&mut self, step: &LockstepStep) -> Result<LockstepStored> {
        push_lockstep(&mut self.book.replays[0], step, step.reward);
        Ok(LockstepStored::default())
    }

    fn lockstep_action(&mut self, step: &LockstepStep, rng: &mut StdRng) -> LockstepAction {
        let reports = step.view_reports(self.workers.members(), self.book.replays[0].action_dim);
        let mut action = (self.rule)(&reports.worker_actions, &step.live);
        add_gaussian_noise(&mut action, self.cfg.exploration.noise_std as f32, rng);
        LockstepAction { action, attention: Vec::new() }
    }
}

impl Learn for Act {
    fn train(&mut self, ctx: &mut TrainContext) -> Result<u64> {
        let d = &self.cfg.ddpg;
        let mut done = 0;
        for _ in 0..self.book.clock.tick(d.updates_per_tick, ctx.ticks) {
            let Some(batch) = lockstep_batch(&self.book.replays[0], &self.cfg, ctx) else { continue };
            let losses =
                self.workers.update(&GroupBatch::of_views(&batch, &batch.reward), self.cfg.returns.gamma, d.tau, None);
            for (w, l) in losses.iter().enumerate() {
                self.book.losses.insert(LossKey::worker(w, LossTerm::Critic), l.critic);
                self.book.losses.insert(LossKey::worker(w, LossTerm::Actor), l.actor);
            }
            done += 1;
        }
        Ok(done)
    }

    fn diagnostics(&self, ctx: &mut TrainContext) -> BTreeMap<String, Diagnostics> {
        let mut out = BTreeMap::new();
        if let Some((b, mc)) = self.book.replays[0].sample_with_returns(DIAGNOSTIC_BATCH, None, ctx.rng, ctx.device) {
            let n = self.workers.members() as i64;
            let gb = GroupBatch::of_views(&b, &b.reward);
            for (w, d) in
                self.workers.diagnose(&gb, &mc.unsqueeze(0).expand([n, -1, -1], false)).into_iter().enumerate()
            {
                out.insert(format!("worker{w}"), d);
            }
        }
        out
    }
}

impl ActingPolicy for Act {
    fn worker_params(&self) -> Vec<(usize, Vec<f32>)> {
        (0..self.workers.members()).map(|w| (w, self.workers.params_of(w))).collect()
    }

    fn params_per_worker(&self) -> usize {
        self.workers.net.num_params()
    }

    fn act_deterministic(&self, obs: &[Vec<f32>]) -> (Vec<f32>, Vec<f64>) {
        let actions: Vec<Vec<f32>> =
            self.workers.net.evaluate_members(obs, FeatureSource::Encoder).into_iter().map(|e| e.1).collect();
        ((self.rule)(&actions, &vec![true; actions.len()]), Vec::new())
    }
}

impl Checkpointed for Act {
    fn checkpoint_tensors(&self) -> Vec<(String, Tensor)> {
        self.workers.named_tensors("workers")
    }

    fn load_checkpoint_tensors(&mut self, saved: &HashMap<String, Tensor>) -> Result<()> {
        self.workers.load_named("workers", saved)
    }

    fn bookkeeping(&self) -> Option<&Bookkeeping> {
        Some(&self.book)
    }

    fn bookkeeping_mut(&mut self) -> Option<&mut Bookkeeping> {
        Some(&mut self.book)
    }
}

impl Reporting for Act {
    fn log_window(&mut self) -> LogWindow {
        self.book.window(self.cfg.exploration.noise_std, self.workers.members(), true)
    }

    fn summary_fields(&self) -> serde_json::Map<String, serde_json::Value> {
        lockstep_summary(&self.book.replays[0])
    }

    fn memory_note(&self) -> String {
        format!("replay {} B per lockstep step", self.book.replays[0].bytes_per_arrival())
    }
}
