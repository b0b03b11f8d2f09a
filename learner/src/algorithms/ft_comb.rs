//! FT-COMB (paper, section "Baselines"): one DDPG whose state is the concatenation of every
//! view's features x^(w) (zeros for a dead view). Each view has its own encoder (the
//! actors run their copy to send x^(w)); this network's critic loss trains all of them.
//! All actors step one world in lockstep and apply this network's action.

use std::collections::{BTreeMap, HashMap};

use adrl_common::config::Config;
use adrl_common::exploration::add_gaussian_noise;
use adrl_common::nets::FeatureSource;
use adrl_common::protocol::Stage;
use anyhow::Result;
use rand::rngs::StdRng;
use tch::Tensor;

use super::off_policy::{Bookkeeping, DIAGNOSTIC_BATCH, lockstep_batch, lockstep_summary, push_lockstep};
use super::{
    ActingPolicy, ActorPlan, BuildContext, Checkpointed, Learn, Lockstep, LockstepAction, LockstepStep, LockstepStored,
    LogWindow, Method, MethodKind, Reporting, Stages, TrainContext, plans,
};
use crate::records::{LossKey, LossTerm};
use crate::replay::Batch;
use crate::training::{Diagnostics, GlobalLearner, IntraOpThreads, Losses, Workers, views_of};
use adrl_common::nets::{WorkerNet, policy, soft_update, value};
use tch::Kind;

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
                spec.feature_dim() * views as i64,
                views,
                cfg.adrl.attention_init,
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
    fn lockstep(&mut self) -> Option<&mut dyn Lockstep> {
        Some(self)
    }
}

impl Stages for FtComb {
    fn stage(&self) -> Stage {
        Stage::Lockstep
    }

    fn progress_label(&self) -> String {
        self.cfg.run.algo.label().to_string()
    }
}

impl Lockstep for FtComb {
    fn store_lockstep(&mut self, step: &LockstepStep) -> Result<LockstepStored> {
        push_lockstep(&mut self.book.replays[0], step, step.reward);
        Ok(LockstepStored::default())
    }

    fn lockstep_action(&mut self, step: &LockstepStep, rng: &mut StdRng) -> LockstepAction {
        let r = step.view_reports(self.encoders.members(), self.book.replays[0].action_dim);
        let mut action = act(&self.net, &r.features, &step.live);
        add_gaussian_noise(&mut action, self.cfg.exploration.noise_std as f32, rng);
        LockstepAction { action, attention: Vec::new() }
    }
}

impl Learn for FtComb {
    fn train(&mut self, ctx: &mut TrainContext) -> Result<u64> {
        let d = &self.cfg.ddpg;
        let mut done = 0;
        for _ in 0..self.book.clock.tick(d.updates_per_tick, ctx.ticks) {
            let Some(batch) = lockstep_batch(&self.book.replays[0], &self.cfg, ctx) else { continue };
            let l = update(&mut self.net, &mut self.encoders, &batch, self.cfg.returns.gamma, d.tau);
            self.book.losses.insert(LossKey::single(LossTerm::Critic), l.critic);
            self.book.losses.insert(LossKey::single(LossTerm::Actor), l.actor);
            done += 1;
        }
        Ok(done)
    }

    fn diagnostics(&self, ctx: &mut TrainContext) -> BTreeMap<String, Diagnostics> {
        let mut out = BTreeMap::new();
        if let Some((b, mc)) = self.book.replays[0].sample_with_returns(DIAGNOSTIC_BATCH, None, ctx.rng, ctx.device) {
            let d = tch::no_grad(|| {
                let x = concat(&self.encoders.net, &views_of(&b.obs), &b.live);
                self.net.diagnose_at(&x, &b.action, &mc)
            });
            out.insert("net".to_string(), d);
        }
        out
    }
}

impl ActingPolicy for FtComb {
    fn worker_params(&self) -> Vec<(usize, Vec<f32>)> {
        (0..self.encoders.members()).map(|w| (w, self.encoders.params_of(w))).collect()
    }

    fn params_per_worker(&self) -> usize {
        self.encoders.net.num_params()
    }

    fn act_deterministic(&self, obs: &[Vec<f32>]) -> (Vec<f32>, Vec<f64>) {
        let evals: Vec<_> = self.encoders.net.evaluate_members(obs, FeatureSource::Encoder);
        let features: Vec<Vec<f32>> = evals.iter().map(|e| e.0.clone()).collect();
        (act(&self.net, &features, &vec![true; evals.len()]), Vec::new())
    }
}

impl Checkpointed for FtComb {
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
}

impl Reporting for FtComb {
    fn log_window(&mut self) -> LogWindow {
        self.book.window(self.cfg.exploration.noise_std, self.encoders.members(), true)
    }

    fn summary_fields(&self) -> serde_json::Map<String, serde_json::Value> {
        lockstep_summary(&self.book.replays[0])
    }

    fn memory_note(&self) -> String {
        format!("replay {} B per lockstep step", self.book.replays[0].bytes_per_arrival())
    }
}

/// FT-COMB's state: the views' features side by side ([B, N * F]), zeros for dead views
/// (`live` [B, N]). The features keep their gradient: this network's critic loss trains
/// the encoders. `obs`: [N, B, ...].
pub fn concat(net: &WorkerNet, obs: &[Tensor], live: &Tensor) -> Tensor {
    let z = net.features(obs);
    let mask = live.transpose(0, 1).unsqueeze(2).to_kind(Kind::Float);
    let b = z.size()[1];
    (z * mask).transpose(0, 1).reshape([b, -1])
}

/// One DDPG update of the network on the concatenated features; the critic loss trains Q,
/// and through the features every view's encoder.
pub fn update(global: &mut GlobalLearner, workers: &mut Workers, b: &Batch, gamma: f64, tau: f64) -> Losses {
    let _threads = IntraOpThreads::set(global.update_threads);
    workers.observe_inputs(&views_of(&b.obs), None);
    workers.critic_opt.zero_grad();
    global.critic_opt.zero_grad();
    let x = concat(&workers.net, &views_of(&b.obs), &b.live);
    let q = value(&global.net.critic, &x, &b.action);
    let y: Tensor = tch::no_grad(|| {
        let xn = concat(&workers.target, &views_of(&b.next_obs), &b.next_live);
        let an = policy(&global.target.actor, &xn);
        &b.reward + (1.0 - &b.terminated) * value(&global.target.critic, &xn, &an) * gamma
    });
    let lc = (q - y).square().mean(Kind::Float);
    lc.backward();
    // Only the encoders have gradients in the workers' critic store (their own Q heads are
    // unused and never move: their gradients, hence Adam's moments, stay zero).
    workers.critic_opt.step();
    global.critic_opt.step();
    global.actor_opt.zero_grad();
    let la = global.actor_loss(&x.detach());
    la.backward();
    global.actor_opt.step();
    soft_update(&workers.target.critic_flat, &workers.net.critic_flat, tau);
    global.soft_update_targets(tau);
    Losses { critic: lc.double_value(&[]), actor: la.double_value(&[]) }
}

/// The action a = mu([x^(1) .. x^(N)]) for one lockstep step from the actors' features.
pub fn act(global: &GlobalLearner, features: &[Vec<f32>], live: &[bool]) -> Vec<f32> {
    let dim = features.iter().find(|x| !x.is_empty()).map(|x| x.len()).unwrap_or(0);
    let mut x = vec![0f32; dim * features.len()];
    for (w, f) in features.iter().enumerate() {
        if live[w] && f.len() == dim {
            x[w * dim..(w + 1) * dim].copy_from_slice(f);
        }
    }
    global.act_on(&x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::training::test_support::*;
    use rand::SeedableRng;
    use tch::Device;

    #[test]
    fn ft_comb_concatenates_every_views_features_and_trains_the_encoders() {
        let views = 3;
        let mut workers = Workers::new(&spec(), views, Device::Cpu, 1e-3, 1e-3);
        let mut ft =
            GlobalLearner::new(&spec(), views as i64 * spec().feature_dim(), views, 0.0, Device::Cpu, (1e-3, 1e-3));
        let mut rng = rand::rngs::StdRng::seed_from_u64(8);
        let b = lockstep_replay(views).sample(8, None, &mut rng, Device::Cpu).unwrap();
        let obs = views_of(&b.obs);
        let x = concat(&workers.net, &obs, &b.live);
        let f = spec().feature_dim();
        assert_eq!(x.size(), vec![8, views as i64 * f]);
        // View 1's block is worker 1's features of view 1.
        let own = workers.net.features(&obs).get(1);
        assert!((x.narrow(1, f, f) - own).abs().max().double_value(&[]) < 1e-6);
        // A dead view contributes zeros.
        let dead = b.live.copy();
        let _ = dead.select(1, 2).fill_(0);
        let xd = concat(&workers.net, &obs, &dead);
        assert_eq!(xd.narrow(1, 2 * f, f).abs().sum(Kind::Float).double_value(&[]), 0.0);
        // The acting path gives the same layout: features side by side.
        let feats: Vec<Vec<f32>> = (0..views).map(|v| vec![0.1 * v as f32; f as usize]).collect();
        let a = act(&ft, &feats, &[true; 3]);
        assert_eq!(a.len(), 2);
        let enc = |w: &Workers| -> Vec<f32> {
            w.net.encoder_variables().iter().flat_map(|(_, t)| adrl_common::nets::to_vec(t)).collect()
        };
        let heads = |w: &Workers| -> Vec<f32> {
            w.net
                .named_variables()
                .iter()
                .filter(|(n, _)| n.contains("q."))
                .flat_map(|(_, t)| adrl_common::nets::to_vec(t))
                .collect()
        };
        let (enc_before, heads_before) = (enc(&workers), heads(&workers));
        update(&mut ft, &mut workers, &b, 0.99, 0.01);
        assert_ne!(enc_before, enc(&workers), "FT-COMB's critic loss must train the encoders");
        assert_eq!(heads_before, heads(&workers), "the workers' own Q heads are not FT-COMB's and must not move");
    }
}
