//! FT-COMB (paper, section "Baselines"): one DDPG whose state is the concatenation of every
//! view's features x^(w) (zeros for a dead view). Each view has its own encoder (the
//! actors run their copy to send x^(w)); this network's critic loss trains all of them.
//! All actors step one world in lockstep and apply this network's action.

use std::collections::{BTreeMap, HashMap};

use adrl_common::config::Config;
use adrl_common::nets::FeatureSource;
use adrl_common::protocol::Stage;
use anyhow::Result;
use rand::rngs::StdRng;
use tch::Tensor;

use super::act::{add_noise, lockstep_batch, lockstep_summary, push_lockstep};
use super::{
    ActorPlan, Bookkeeping, BuildContext, DIAGNOSTIC_BATCH, LockstepAction, LockstepStep, LockstepStored, LogWindow,
    Method, MethodKind, TrainContext, plans,
};
use crate::training::{Diagnostics, GlobalLearner, Pooling, Workers};

pub struct FtComb {
    cfg: Config,
    /// The views' encoders (their actor/critic heads are unused).
    encoders: Workers,
    net: GlobalLearner,
    /// One replay of lockstep steps.
    book: Bookkeeping,
}

impl MethodKind for FtComb {
    fn actor_plan(_cfg: &Config, actor: usize) -> ActorPlan {
        plans::camera_per_actor(actor, FeatureSource::Encoder)
    }

    fn build(ctx: &BuildContext) -> Result<FtComb> {
        let (cfg, d) = (ctx.cfg, &ctx.cfg.ddpg);
        let spec = ctx.spec();
        let views = ctx.views();
        Ok(FtComb {
            cfg: cfg.clone(),
            encoders: Workers::new(&spec, views, ctx.device, d.actor_lr, d.critic_lr),
            net: GlobalLearner::new(
                &spec,
                views,
                cfg.adrl.attention_init,
                Pooling::Concat,
                ctx.device,
                (d.actor_lr, d.critic_lr),
            )
            .with_pre_tanh_penalty(d.pre_tanh_penalty)
            .with_update_threads(ctx.cfg.net.lockstep_threads()),
            book: Bookkeeping::new(vec![ctx.replay(views)]),
        })
    }
}

impl Method for FtComb {
    fn stage(&self) -> Stage {
        Stage::Lockstep
    }

    fn store_lockstep(&mut self, step: &LockstepStep) -> Result<LockstepStored> {
        push_lockstep(&mut self.book.replays[0], step, step.reward);
        Ok(LockstepStored::default())
    }

    fn lockstep_action(&mut self, step: &LockstepStep, rng: &mut StdRng) -> LockstepAction {
        let r = step.view_reports(self.encoders.members(), self.book.replays[0].action_dim);
        let (mut action, _) = self.net.act(&r.features, &r.q_values, &step.live);
        add_noise(&mut action, self.cfg.adrl.eps_init, rng);
        LockstepAction { action, attention: Vec::new() }
    }

    fn train(&mut self, ctx: &mut TrainContext) -> Result<u64> {
        let d = &self.cfg.ddpg;
        let mut done = 0;
        for _ in 0..self.book.clock.tick(d.updates_per_tick, ctx.ticks) {
            let Some(batch) = lockstep_batch(&self.book.replays[0], &self.cfg, ctx) else { continue };
            let l = self.net.update_concat(&mut self.encoders, &batch, d.gamma, d.tau);
            self.book.losses.insert("critic".into(), l.critic);
            self.book.losses.insert("actor".into(), l.actor);
            done += 1;
        }
        Ok(done)
    }

    fn worker_params(&self) -> Vec<(usize, Vec<f32>)> {
        (0..self.encoders.members()).map(|w| (w, self.encoders.params_of(w))).collect()
    }

    fn params_per_worker(&self) -> usize {
        self.encoders.net.num_params()
    }

    fn checkpoint_tensors(&self) -> Vec<(String, Tensor)> {
        let mut v = self.encoders.named_tensors("workers");
        v.extend(self.net.named_tensors("g"));
        v
    }

    fn load_checkpoint_tensors(&mut self, saved: &HashMap<String, Tensor>) -> Result<()> {
        self.encoders.load_named("workers", saved)?;
        self.net.load_named("g", saved)
    }

    fn bookkeeping(&self) -> Option<&Bookkeeping> {
        Some(&self.book)
    }

    fn bookkeeping_mut(&mut self) -> Option<&mut Bookkeeping> {
        Some(&mut self.book)
    }

    fn progress_label(&self) -> String {
        self.cfg.run.algo.label().to_string()
    }

    fn log_window(&mut self) -> LogWindow {
        self.book.window(self.cfg.adrl.eps_init, self.encoders.members(), true)
    }

    fn diagnostics(&self, ctx: &mut TrainContext) -> BTreeMap<String, Diagnostics> {
        let mut out = BTreeMap::new();
        if let Some((b, mc)) = self.book.replays[0].sample_with_returns(DIAGNOSTIC_BATCH, None, ctx.rng, ctx.device) {
            out.insert("net".to_string(), self.net.diagnose(&self.encoders, &b, &mc));
        }
        out
    }

    fn summary_fields(&self) -> serde_json::Map<String, serde_json::Value> {
        lockstep_summary(&self.book.replays[0])
    }

    fn memory_note(&self) -> String {
        format!("replay {} B per lockstep step", self.book.replays[0].bytes_per_arrival())
    }

    fn act_deterministic(&self, obs: &[Vec<f32>]) -> (Vec<f32>, Vec<f64>) {
        let evals: Vec<_> = self.encoders.net.evaluate_members(obs, FeatureSource::Encoder);
        let features: Vec<Vec<f32>> = evals.iter().map(|e| e.0.clone()).collect();
        let f: Vec<f64> = evals.iter().map(|e| e.2 as f64).collect();
        (self.net.act(&features, &f, &vec![true; evals.len()]).0, Vec::new())
    }
}
