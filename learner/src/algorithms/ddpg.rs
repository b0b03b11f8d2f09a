//! DDPG (Lillicrap et al. 2016): one actor-critic on the front camera, trained from a
//! replay memory of its own exploratory episodes. With N actors feeding the same network
//! and replay it is D3PG (`d3pg.rs`): the replay is kept as one ring per actor, sampled as
//! one, so that frame stacks never mix two actors' episodes.

use std::collections::{BTreeMap, HashMap};

use adrl_common::config::Config;
use adrl_common::nets::FeatureSource;
use adrl_common::protocol::Stage;
use anyhow::Result;
use tch::Tensor;

use super::off_policy::{Bookkeeping, DIAGNOSTIC_BATCH, push_own_steps};
use super::{
    ActingPolicy, ActorPlan, BuildContext, Checkpointed, Learn, LogWindow, Method, MethodKind, OwnEpisodes, Replies,
    Reporting, Stages, TrainContext, plans,
};
use crate::records::{LossKey, LossTerm};
use crate::replay::Replay;
use crate::training::{Diagnostics, GroupBatch, Workers};

pub struct Ddpg {
    cfg: Config,
    /// The one network (a one-member group).
    learner: Workers,
    /// One replay ring per actor, sampled as one memory.
    book: Bookkeeping,
}

impl MethodKind for Ddpg {
    fn actor_plan(cfg: &Config, actor: usize) -> ActorPlan {
        plans::front_shared_network(cfg, actor)
    }

    fn build(ctx: &BuildContext) -> Result<Ddpg> {
        let d = &ctx.cfg.ddpg;
        Ok(Ddpg {
            cfg: ctx.cfg.clone(),
            learner: Workers::new(&ctx.spec(), 1, ctx.device, d.actor_lr, d.critic_lr)
                .with_pre_tanh_penalty(d.pre_tanh_penalty)
                .with_actor_beside_critic(d.actor_beside_critic)
                .with_td3(crate::td3::Td3Settings::of(d), d.critic_lr),
            book: Bookkeeping::new((0..ctx.views()).map(|_| ctx.replay(1)).collect()),
        })
    }
}

impl Method for Ddpg {
    fn own_episodes(&mut self) -> Option<&mut dyn OwnEpisodes> {
        Some(self)
    }
}

impl Stages for Ddpg {
    fn stage(&self) -> Stage {
        Stage::Independent
    }

    /// A fixed exploration level (the deviation-driven one is ADRL's).
    fn exploration(&self, _actor: usize) -> f64 {
        self.cfg.exploration.noise_std
    }

    /// One stage and a fixed eps for the whole run.
    fn steady_until(&self) -> Option<u64> {
        Some(u64::MAX)
    }

    fn progress_label(&self) -> String {
        self.cfg.run.algo.label().to_string()
    }
}

impl OwnEpisodes for Ddpg {
    fn store_own_episodes(&mut self, _stage: Stage, replies: &Replies) -> Result<()> {
        push_own_steps(&mut self.book.replays, replies);
        Ok(())
    }
}

impl Learn for Ddpg {
    fn train(&mut self, ctx: &mut TrainContext) -> Result<u64> {
        let d = &self.cfg.ddpg;
        let mut done = 0;
        for _ in 0..self.book.clock.tick(d.updates_per_tick, ctx.ticks) {
            let stored: usize = self.book.replays.iter().map(|r| r.len()).sum();
            if stored < d.warmup {
                continue;
            }
            let Some(batch) = Replay::sample_union(&self.book.replays, d.batch_size, ctx.rng, ctx.device) else {
                continue;
            };
            let l = self.learner.update(&GroupBatch::of_own(&[batch]), self.cfg.returns.gamma, d.tau, None)[0];
            self.book.losses.insert(LossKey::single(LossTerm::Critic), l.critic);
            self.book.losses.insert(LossKey::single(LossTerm::Actor), l.actor);
            done += 1;
        }
        Ok(done)
    }

    fn diagnostics(&self, ctx: &mut TrainContext) -> BTreeMap<String, Diagnostics> {
        // On the fullest ring (every ring holds the same network's experience).
        let ring = self.book.replays.iter().max_by_key(|r| r.len()).expect("one ring per actor");
        let mut out = BTreeMap::new();
        if let Some((b, mc)) = ring.sample_with_returns(DIAGNOSTIC_BATCH, None, ctx.rng, ctx.device) {
            out.insert("net".to_string(), self.learner.diagnose(&GroupBatch::of_own(&[b]), &mc.unsqueeze(0))[0]);
        }
        out
    }
}

impl ActingPolicy for Ddpg {
    fn worker_params(&self) -> Vec<(usize, Vec<f32>)> {
        vec![(0, self.learner.params_of(0))]
    }

    fn params_per_worker(&self) -> usize {
        self.learner.net.num_params()
    }

    fn act_deterministic(&self, obs: &[Vec<f32>]) -> (Vec<f32>, Vec<f64>) {
        (self.learner.net.evaluate(&obs[0], FeatureSource::Encoder).1, Vec::new())
    }
}

impl Checkpointed for Ddpg {
    fn checkpoint_tensors(&self) -> Vec<(String, Tensor)> {
        self.learner.named_tensors("workers")
    }

    fn load_checkpoint_tensors(&mut self, saved: &HashMap<String, Tensor>) -> Result<()> {
        self.learner.load_named("workers", saved)
    }

    fn bookkeeping(&self) -> Option<&Bookkeeping> {
        Some(&self.book)
    }

    fn bookkeeping_mut(&mut self) -> Option<&mut Bookkeeping> {
        Some(&mut self.book)
    }
}

impl Reporting for Ddpg {
    fn log_window(&mut self) -> LogWindow {
        self.book.window(self.cfg.exploration.noise_std, self.book.replays.len(), false)
    }

    fn summary_fields(&self) -> serde_json::Map<String, serde_json::Value> {
        let r = &self.book.replays;
        let mut m = serde_json::Map::new();
        m.insert("eps".into(), serde_json::json!(vec![self.cfg.exploration.noise_std; r.len()]));
        m.insert("worker_replay_sizes".into(), serde_json::json!(r.iter().map(|r| r.len()).collect::<Vec<_>>()));
        m.insert("bytes_per_worker_arrival".into(), serde_json::json!(r[0].bytes_per_arrival()));
        m
    }

    fn memory_note(&self) -> String {
        format!("replay {} B per step", self.book.replays[0].bytes_per_arrival())
    }
}
