//! Every trainable network of a run, chosen by `run.algo`; the runtime, checkpoints and
//! evaluation all build them here so that the three agree.

use adrl_common::config::{Algo, Config};
use adrl_common::nets::NetSpec;
use tch::Device;

use crate::onpolicy::{OnPolicyLearner, OnPolicyParams};
use crate::training::{GlobalLearner, Pooling, WorkerLearner};

pub struct Networks {
    pub algo: Algo,
    /// DDPG workers: one per view (ADRL, ACT-*, FT-COMB's encoders), one shared by every
    /// actor (DDPG, D3PG), none for the on-policy baselines.
    pub workers: Vec<WorkerLearner>,
    /// ADRL's attention network, or FT-COMB's network on concatenated features.
    pub global: Option<GlobalLearner>,
    /// PPO or A3C.
    pub onpolicy: Option<OnPolicyLearner>,
}

impl Networks {
    pub fn new(cfg: &Config, action_dim: usize, device: Device) -> Networks {
        let algo = cfg.run.algo;
        let spec = NetSpec::new(cfg, action_dim);
        let views = cfg.run.actors;
        let d = &cfg.ddpg;
        let n_workers = if algo.on_policy() {
            0
        } else if algo.shared_network() {
            1
        } else {
            views
        };
        let workers = (0..n_workers).map(|_| WorkerLearner::new(&spec, device, d.actor_lr, d.critic_lr)).collect();
        let pooling = match algo {
            Algo::Adrl => Some(Pooling::Attention),
            Algo::FtComb => Some(Pooling::Concat),
            _ => None,
        };
        let global = pooling
            .map(|p| GlobalLearner::new(&spec, views, cfg.adrl.attention_init, p, device, (d.actor_lr, d.critic_lr)));
        let onpolicy = algo.on_policy().then(|| OnPolicyLearner::new(&spec, OnPolicyParams::of(cfg), views, device));
        Networks { algo, workers, global, onpolicy }
    }

    /// The worker network whose parameters actor `actor` runs; None when the learner does
    /// the inference (PPO, A3C).
    pub fn worker_of_actor(&self, actor: usize) -> Option<usize> {
        if self.algo.on_policy() {
            None
        } else if self.algo.shared_network() {
            Some(0)
        } else {
            Some(actor)
        }
    }

    /// Attention parameters g_w (ADRL only; empty otherwise).
    pub fn attention_g(&self) -> Vec<f64> {
        match &self.global {
            Some(g) if g.pooling == Pooling::Attention => g.net.g_values(),
            _ => Vec::new(),
        }
    }
}
