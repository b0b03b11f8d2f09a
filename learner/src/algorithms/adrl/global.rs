//! ADRL's global network: eq:pool's attention over the workers' features, the joint
//! update of the global stage, and the global action a^c.

use adrl_common::config::GlobalStage;
use adrl_common::nets::{AdamSlices, NetSpec, WorkerLayers, value};
use tch::{Device, Kind, Tensor};

use crate::attention::{attention_weights, pooled_state};
use crate::replay::Batch;
use crate::training::{
    Diagnostics, Encoded, GlobalLearner, GroupBatch, IntraOpThreads, Losses, MemberGroup, NextView, Workers,
    critic_losses_to, encode, losses_of, on_member_threads, views_of,
};

/// The global actor-critic on x_k (eq:pool), g, and the routing of the global stage.
pub struct AttentionGlobal {
    pub learner: GlobalLearner,
    /// Which layers x^(w) comes from, and where the global losses reach.
    pub stage: GlobalStage,
    /// `adrl.attention = "uniform"`: p = 1/N over the live views (g is multiplied by 0,
    /// so softmax(0 * f) is uniform and g gets no gradient).
    pub uniform_attention: bool,
    /// `adrl.pooled_norm`: x_k standardised before Q^c and mu^c read it.
    pub pooled_norm: bool,
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct GlobalLosses {
    pub critic: f64,
    pub actor: f64,
    pub workers: Vec<Losses>,
    /// Mean attention weight of each view over the batch.
    pub attention: Vec<f64>,
}

impl GlobalLosses {
    /// The numbers of one joint update: Q^c's and mu^c's losses, the workers', and the
    /// mean over the batch of p [B, N] for the first `views` views.
    fn of(critic: &Tensor, actor: &Tensor, workers: Vec<Losses>, p: &Tensor, views: usize) -> GlobalLosses {
        let attention = adrl_common::nets::to_vec(&p.mean_dim(0, false, Kind::Float));
        GlobalLosses {
            critic: critic.double_value(&[]),
            actor: actor.double_value(&[]),
            workers,
            attention: attention.into_iter().take(views).map(f64::from).collect(),
        }
    }
}

impl AttentionGlobal {
    pub fn new(
        spec: &NetSpec,
        views: usize,
        attention_init: f64,
        stage: GlobalStage,
        device: Device,
        lrs: (f64, f64),
    ) -> AttentionGlobal {
        // x^(w) = the worker actor's last hidden layer (its width is the last of net.fc),
        // or the encoder's output.
        let feat =
            if stage.pools_actor_hidden() { *spec.fc.last().expect("net.fc has a layer") } else { spec.feature_dim() };
        let learner = GlobalLearner::new(spec, feat, views, attention_init, device, lrs);
        AttentionGlobal { learner, stage, uniform_attention: false, pooled_norm: false }
    }

    /// The global learner's own settings (its pre-tanh penalty, its update threads).
    pub fn map_learner(mut self, f: impl FnOnce(GlobalLearner) -> GlobalLearner) -> AttentionGlobal {
        self.learner = f(self.learner);
        self
    }

    /// p = 1/N instead of eq:pool's learnt weights (`uniform_attention`).
    pub fn with_uniform_attention(mut self, uniform: bool) -> AttentionGlobal {
        self.uniform_attention = uniform;
        self
    }

    /// x_k standardised over its components (`adrl.pooled_norm`).
    pub fn with_pooled_norm(mut self, norm: bool) -> AttentionGlobal {
        self.pooled_norm = norm;
        self
    }

    /// x_k [B, D] as Q^c and mu^c read it, in the updates (through `pool_of`) and when
    /// acting: standardised per row under `pooled_norm`, else as pooled.
    fn read(&self, x: Tensor) -> Tensor {
        if self.pooled_norm {
            x.layer_norm([x.size()[1]], None::<Tensor>, None::<Tensor>, POOLED_NORM_EPS, false)
        } else {
            x
        }
    }

    /// g of eq:pool as the pooling uses it: zeros under uniform attention.
    fn attention_g(&self) -> Tensor {
        self.as_pooled(&self.learner.net.g)
    }

    fn as_pooled(&self, g: &Tensor) -> Tensor {
        if self.uniform_attention { g.zeros_like() } else { g.shallow_clone() }
    }

    /// eq:pool over the workers' encoder outputs z [N, B, F] (detached): x_k = sum_w
    /// p^(w) x^(w) with p = softmax(g_w f_w) over the views `live` ([B, N]) marks, f_w =
    /// Q^(w)(z, a^(w)) (eq:critic) with a^(w) detached. Paper routing: x^(w) = the actors'
    /// hidden FC layers on z; encoder routing: x^(w) = z. With `grad`, x^(w) and f_w keep
    /// their gradients to the workers' FC layers; the encoders never get one here.
    /// Returns (x_k [B, D] as Q^c and mu^c read it, p [B, N]).
    pub fn pool(
        &self,
        net: &WorkerLayers,
        z: &Tensor,
        live: &Tensor,
        g: &Tensor,
        stage: GlobalStage,
        grad: bool,
    ) -> (Tensor, Tensor) {
        let (x, f) =
            if grad { Self::pool_inputs(net, z, stage) } else { tch::no_grad(|| Self::pool_inputs(net, z, stage)) };
        self.pool_of(&x, &f, live, g)
    }

    /// What eq:pool takes from the workers `net` on z [N, B, F]: x^(w) [N, B, D] and f_w
    /// [N, B, 1], as `pool` says.
    fn pool_inputs(net: &WorkerLayers, z: &Tensor, stage: GlobalStage) -> (Tensor, Tensor) {
        let h = net.actor.hidden(z);
        let a = net.actor.head(&h).tanh().detach();
        let f = net.q(z, &a);
        let x = if stage.pools_actor_hidden() { h } else { z.shallow_clone() };
        (x, f)
    }

    /// eq:pool on the workers' x^(w) [N, B, D] and f_w [N, B, 1]: (x_k [B, D] through
    /// `read`, p [B, N]). Every pooling of the updates passes here.
    fn pool_of(&self, x: &Tensor, f: &Tensor, live: &Tensor, g: &Tensor) -> (Tensor, Tensor) {
        let p = attention_weights(g, &f.squeeze_dim(2).transpose(0, 1), live);
        (self.read(pooled_state(&p, &x.transpose(0, 1))), p)
    }

    /// mu^c's input in the global actor loss: x_k detached, so that the loss trains mu^c
    /// only (the paper's policy gradient with respect to theta^{mu^c}); under
    /// `PaperActorThroughX` x_k recomputed with its gradient to the workers' actor FC layers.
    fn actor_input(&self, workers: &Workers, e: &Encoded, b: &Batch, g: &Tensor, x: &Tensor) -> Tensor {
        match self.stage {
            GlobalStage::PaperActorThroughX => {
                self.pool(&workers.net.layers, &e.detached, &b.live, g, self.stage, true).0
            }
            GlobalStage::Paper | GlobalStage::Encoder | GlobalStage::FrozenWorkers => x.detach(),
        }
    }

    /// The joint update of the global stage on one batch of lockstep steps (all views),
    /// in two phases:
    /// 1. critics: every worker's critic on its own view (its encoder's only gradient) and
    ///    Q^c on x_k with r^c (eq:r_c); the latter trains g and, through f_w, the workers'
    ///    critic FC layers, and (paper routing) through x^(w) their actor FC layers;
    /// 2. actors: every worker's actor on its own view and mu^c on x_k detached (under
    ///    `PaperActorThroughX`: recomputed with the gradient to the workers' actor FC
    ///    layers); the workers' actor FC layers then take one Adam step on both phases'
    ///    gradients.
    ///
    /// The workers' own losses use r^c under the paper routing and r under the encoder one.
    ///
    /// With the workers' update spread over threads (`Workers::member_threads`), so is this
    /// one (`update_member_groups`), except under `PaperActorThroughX`.
    pub fn update(&mut self, workers: &mut Workers, b: &Batch, gamma: f64, tau: f64) -> GlobalLosses {
        let stage = self.stage;
        if stage == GlobalStage::FrozenWorkers {
            return self.update_global_only(workers, b, gamma, tau);
        }
        let views = workers.members();
        let worker_reward = if stage.pools_actor_hidden() { &b.reward_c } else { &b.reward };
        let gb = GroupBatch::of_views(b, worker_reward);
        workers.observe_inputs(&gb.obs, None);
        if workers.member_threads > 1 && stage != GlobalStage::PaperActorThroughX {
            return self.update_member_groups(workers, b, &gb, gamma, tau);
        }
        let _threads = IntraOpThreads::set(self.learner.update_threads);
        workers.critic_opt.zero_grad();
        workers.actor_opt.zero_grad();
        self.learner.critic_opt.zero_grad();
        self.learner.actor_opt.zero_grad();
        let e = workers.encode(&gb);
        let next = NextView::of(&workers.target.layers, &e.z_next, stage);

        // Phase 1: critics.
        let lc = critic_losses_to(&workers.net.layers, &gb, &e, &next.q, gamma);
        let g = self.attention_g();
        let (x, p) = self.pool(&workers.net.layers, &e.detached, &b.live, &g, stage, true);
        let lgc = self.global_critic_loss(&x, b, &next.pooled, &next.q, gamma);
        (lc.sum(Kind::Float) + &lgc).backward();
        workers.critic_opt.step();
        self.learner.critic_opt.step();

        // Phase 2: actors. The workers' actor gradients of phase 1 stay and add up.
        let la = workers.actor_losses(&gb, &e);
        let xa = self.actor_input(workers, &e, b, &g, &x);
        let lga = self.learner.actor_loss(&xa);
        (la.sum(Kind::Float) + &lga).backward();
        workers.actor_opt.step();
        workers.soft_update(tau);
        self.learner.actor_opt.step();
        self.learner.soft_update_targets(tau);
        GlobalLosses::of(&lgc, &lga, losses_of(&lc, &la), &p, views)
    }

    /// `update` with the workers spread over `workers.member_threads` groups, each on a
    /// thread with one libtorch thread, and the global network's part on the calling thread
    /// beside its own group: in the lockstep stage the actors wait for the global action, so
    /// the second core is otherwise idle. The same computation in three rounds: (1) each
    /// group's passes, its critic losses and what eq:pool takes (x^(w), f_w); (2) on the
    /// calling thread, Q^c's loss on the pooled state, its backward and step, which give
    /// each group the gradient at its x^(w) and f_w that one backward through both would
    /// pass it; (3) each group's backward of its losses with those gradients, its critic
    /// step, actor loss and step, and target update, while the calling thread also trains
    /// mu^c. Only the order of floating-point sums differs from `update`. Not under
    /// `PaperActorThroughX`, whose mu^c loss reaches every group's actor layers again.
    fn update_member_groups(
        &mut self,
        workers: &mut Workers,
        b: &Batch,
        gb: &GroupBatch,
        gamma: f64,
        tau: f64,
    ) -> GlobalLosses {
        let (n, stage) = (workers.members(), self.stage);
        let (critic_step, actor_step) =
            (workers.critic_opt.slices_for_next_step(), workers.actor_opt.slices_for_next_step());
        let jobs = workers.member_groups(gb);
        // Round 1.
        let (passes, ()) = on_member_threads(
            jobs,
            |job| {
                let p = job.passes(gamma, stage);
                (job, p)
            },
            || (),
        );
        // Round 2: Q^c on leaves standing for the groups' x^(w) and f_w.
        self.learner.critic_opt.zero_grad();
        self.learner.actor_opt.zero_grad();
        let joined = |part: fn(&GroupPasses) -> &Tensor| {
            Tensor::cat(&passes.iter().map(|(_, p)| part(p).detach()).collect::<Vec<_>>(), 0)
        };
        let x_in = joined(|p| &p.x).set_requires_grad(stage.pools_actor_hidden());
        let f_in = joined(|p| &p.f).set_requires_grad(true);
        let (x, p) = self.pool_of(&x_in, &f_in, &b.live, &self.attention_g());
        let lgc = self.global_critic_loss(&x, b, &joined(|p| &p.next.pooled), &joined(|p| &p.next.q), gamma);
        lgc.backward();
        self.learner.critic_opt.step();
        let grad_at = |t: &Tensor| {
            let g = t.grad();
            if g.defined() { g } else { t.zeros_like() }
        };
        let (dx, df) = (grad_at(&x_in), grad_at(&f_in));
        // Round 3.
        let finishing: Vec<_> = passes
            .into_iter()
            .map(|(job, p)| {
                let (first, count) = (job.first as i64, job.count as i64);
                (job, p, dx.narrow(0, first, count), df.narrow(0, first, count))
            })
            .collect();
        let (losses, lga) = on_member_threads(
            finishing,
            |(job, p, dx, df)| job.finish(p, &dx, &df, tau, critic_step, actor_step),
            || {
                let lga = self.learner.actor_loss(&x.detach());
                lga.backward();
                self.learner.actor_opt.step();
                self.learner.soft_update_targets(tau);
                lga
            },
        );
        let (lc, la): (Vec<Tensor>, Vec<Tensor>) = losses.into_iter().unzip();
        GlobalLosses::of(&lgc, &lga, losses_of(&Tensor::cat(&lc, 0), &Tensor::cat(&la, 0)), &p, n)
    }

    /// `update` under `FrozenWorkers`: Q^c on r^c, mu^c and g on the workers' features as
    /// they stand; nothing of the workers moves (networks, targets, Adam moments, input
    /// statistics), so the batch's x_k is what the actors report for the same observations.
    /// Also the workers' stage's global update (`adrl.global_trains_in_workers_stage`).
    pub fn update_global_only(&mut self, workers: &Workers, b: &Batch, gamma: f64, tau: f64) -> GlobalLosses {
        let _threads = IntraOpThreads::set(self.learner.update_threads);
        self.learner.critic_opt.zero_grad();
        self.learner.actor_opt.zero_grad();
        let (z, next) = tch::no_grad(|| {
            let z = workers.net.features(&views_of(&b.obs));
            let z_next = workers.target.features(&views_of(&b.next_obs));
            (z, NextView::of(&workers.target.layers, &z_next, self.stage))
        });
        let (x, p) = self.pool(&workers.net.layers, &z, &b.live, &self.attention_g(), self.stage, false);
        let lgc = self.global_critic_loss(&x, b, &next.pooled, &next.q, gamma);
        lgc.backward();
        self.learner.critic_opt.step();
        let lga = self.learner.actor_loss(&x.detach());
        lga.backward();
        self.learner.actor_opt.step();
        self.learner.soft_update_targets(tau);
        GlobalLosses::of(&lgc, &lga, Vec::new(), &p, workers.members())
    }

    /// Q^c's TD loss on the pooled state x of batch `b` (eq:critic with r^c, eq:r_c): the
    /// target pools the target workers' x'^(w) [N, B, D] and Q'^(w) [N, B, 1] at s'.
    fn global_critic_loss(&self, x: &Tensor, b: &Batch, xn_w: &Tensor, qn_w: &Tensor, gamma: f64) -> Tensor {
        let (net, target) = (&self.learner.net, &self.learner.target);
        let qc = value(&net.critic, x, &b.action);
        let y: Tensor = tch::no_grad(|| {
            let xn = self.pool_of(xn_w, qn_w, &b.next_live, &self.as_pooled(&target.g)).0;
            let an = adrl_common::nets::policy(&target.actor, &xn);
            &b.reward_c + (1.0 - &b.terminated) * value(&target.critic, &xn, &an) * gamma
        });
        (qc - y).square().mean(Kind::Float)
    }

    /// `Diagnostics` of the global network on the pooled state of a lockstep batch.
    pub fn diagnose(&self, workers: &Workers, b: &Batch, mc: &Tensor) -> Diagnostics {
        tch::no_grad(|| {
            let z = workers.net.features(&views_of(&b.obs));
            let x = self.pool(&workers.net.layers, &z, &b.live, &self.attention_g(), self.stage, false).0;
            self.learner.diagnose_at(&x, &b.action, mc)
        })
    }

    /// The global action for one lockstep step from the actors' reports: p =
    /// softmax(g_w f_w) over live views (eq:pool), x_k = sum p x^(w), a^c = mu^c(x_k).
    pub fn act(&self, features: &[Vec<f32>], f: &[f64], live: &[bool]) -> (Vec<f32>, Vec<f64>) {
        let dim = features.iter().find(|x| !x.is_empty()).map(|x| x.len()).unwrap_or(0);
        let g = if self.uniform_attention { vec![0.0; f.len()] } else { self.learner.net.g_values() };
        let p = crate::attention::attention_weights_plain(&g, f, live);
        let mut xk = vec![0f32; dim];
        for (w, x) in features.iter().enumerate() {
            if live[w] && x.len() == dim {
                for (acc, v) in xk.iter_mut().zip(x) {
                    *acc += p[w] as f32 * v;
                }
            }
        }
        if self.pooled_norm {
            // The one standardisation the updates use (`read`), on this x_k alone.
            xk = adrl_common::nets::to_vec(&self.read(Tensor::from_slice(&xk).view([1, dim as i64])));
        }
        (self.learner.act_on(&xk), p)
    }
}

/// The eps of `adrl.pooled_norm`'s standardisation (libtorch's layer_norm default).
const POOLED_NORM_EPS: f64 = 1e-5;

/// A group's passes of round 1, kept for its backward in round 3.
struct GroupPasses {
    e: Encoded,
    next: NextView,
    /// The group's critic losses [k].
    lc: Tensor,
    /// x^(w) [k, B, D] and f_w [k, B, 1], with their gradients to the group's FC layers.
    x: Tensor,
    f: Tensor,
}

/// A group of workers in `AttentionGlobal::update_member_groups`'s rounds.
impl MemberGroup {
    fn passes(&self, gamma: f64, stage: GlobalStage) -> GroupPasses {
        let (net, target) = (&self.net.layers, &self.target.layers);
        let e = encode(net, target, &self.batch);
        let next = NextView::of(target, &e.z_next, stage);
        let lc = critic_losses_to(net, &self.batch, &e, &next.q, gamma);
        let (x, f) = AttentionGlobal::pool_inputs(net, &e.detached, stage);
        GroupPasses { e, next, lc, x, f }
    }

    /// Round 3: the backward of the group's critic losses with Q^c's gradients `dx`, `df` at
    /// its x^(w) and f_w, the critic step, the actor loss (its gradient adds to round 1's
    /// at the actor layers) and step, the target update. Returns the losses ([k], [k]).
    fn finish(
        self,
        p: GroupPasses,
        dx: &Tensor,
        df: &Tensor,
        tau: f64,
        critic_step: AdamSlices,
        actor_step: AdamSlices,
    ) -> (Tensor, Tensor) {
        let carried = (&p.f * df).sum(Kind::Float);
        let carried = if p.x.requires_grad() { carried + (&p.x * dx).sum(Kind::Float) } else { carried };
        (p.lc.sum(Kind::Float) + carried).backward();
        let la = self.step_actor(&p.e, None, tau, critic_step, actor_step);
        (p.lc.detach(), la)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::training::deterministic_actor_loss;
    use crate::training::test_support::*;
    use adrl_common::nets::{policy, sorted_variables};
    use rand::SeedableRng;

    /// `to`'s networks, targets and Adam moments set to `from`'s.
    fn copy_global(from: &AttentionGlobal, to: &AttentionGlobal) {
        tch::no_grad(|| {
            for ((_, a), (_, b)) in from.learner.named_tensors("g").iter().zip(to.learner.named_tensors("g")) {
                b.shallow_clone().copy_(a);
            }
        });
    }

    #[test]
    fn the_global_losses_never_reach_the_encoders_and_reach_the_workers_fc_layers_as_routed() {
        for stage in [GlobalStage::Paper, GlobalStage::PaperActorThroughX, GlobalStage::Encoder] {
            let views = 3;
            let workers = Workers::new(&spec(), views, Device::Cpu, 1e-3, 1e-3);
            let global = AttentionGlobal::new(&spec(), views, 0.1, stage, Device::Cpu, (1e-3, 1e-3));
            let mut rng = rand::rngs::StdRng::seed_from_u64(5);
            let b = lockstep_replay(views).sample(8, None, &mut rng, Device::Cpu).unwrap();
            // The encoders' output as the joint update gets it: detached.
            let z = workers.net.features(&views_of(&b.obs)).detach();
            let (x, _) = global.pool(&workers.net.layers, &z, &b.live, &global.learner.net.g, stage, true);
            let critic = value(&global.learner.net.critic, &x, &b.action).mean(Kind::Float);
            let actor = value(&global.learner.net.critic, &x, &policy(&global.learner.net.actor, &x)).mean(Kind::Float);
            (critic + actor).backward();
            assert_eq!(grad_sum(&workers.net, "enc."), 0.0, "{stage:?}: an encoder got a global gradient");
            assert!(grad_sum(&workers.net, "critic/q.") > 0.0, "{stage:?}: f_w must carry the gradient to Q^(w)'s FC");
            let actor_fc = grad_sum(&workers.net, "actor/mu.");
            if stage.pools_actor_hidden() {
                assert!(actor_fc > 0.0, "{stage:?}: x^(w) must carry the gradient to mu^(w)'s FC");
            } else {
                assert_eq!(actor_fc, 0.0, "x^(w) is the detached encoder output");
            }
            assert!(global.learner.net.g.grad().abs().sum(Kind::Float).double_value(&[]) > 0.0, "g must be trained");
        }
    }

    #[test]
    fn uniform_attention_weighs_every_live_view_alike_and_leaves_g_alone() {
        let views = 3;
        let mut workers = Workers::new(&spec(), views, Device::Cpu, 1e-3, 1e-3);
        let mut global = AttentionGlobal::new(&spec(), views, 0.1, GlobalStage::Paper, Device::Cpu, (1e-3, 1e-3))
            .with_uniform_attention(true);
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let b = lockstep_replay(views).sample(8, None, &mut rng, Device::Cpu).unwrap();
        let g_before = global.learner.net.g_values();
        let losses = global.update(&mut workers, &b, 0.99, 0.01);
        for p in &losses.attention {
            assert!((p - 1.0 / 3.0).abs() < 1e-6, "uniform over the live views: {:?}", losses.attention);
        }
        assert_eq!(global.learner.net.g_values(), g_before, "g is not trained under uniform attention");
        // Neither g of the network nor of its target enters the update: two learners that
        // differ only in g compute the same losses.
        // Copies, not seeds: other tests draw from libtorch's global generator concurrently.
        let (base, base_global) =
            (copy(&workers), AttentionGlobal::new(&spec(), views, 0.1, GlobalStage::Paper, Device::Cpu, (1e-3, 1e-3)));
        let twin = |g: f64| {
            let mut w = copy(&base);
            let mut l = AttentionGlobal::new(&spec(), views, g, GlobalStage::Paper, Device::Cpu, (1e-3, 1e-3))
                .with_uniform_attention(true);
            copy_global(&base_global, &l);
            let _ = tch::no_grad(|| (l.learner.net.g.fill_(g), l.learner.target.g.fill_(-g)));
            l.update(&mut w, &b, 0.99, 0.01).critic
        };
        assert_eq!(twin(0.1), twin(3.0));
        let features = vec![vec![1.0f32; 16]; views];
        let (_, p) = global.act(&features, &[5.0, -3.0, 0.5], &[true, false, true]);
        assert_eq!(p, vec![0.5, 0.0, 0.5], "the acting path: 1/N over the live views only");
    }

    #[test]
    fn a_joint_update_moves_encoders_only_by_their_own_loss_and_fc_layers_by_the_global_one() {
        // Same start, two runs: the joint update, and the workers' own DDPG update on their
        // views alone (with the reward the routing gives the workers). The encoders must end
        // identical: the global losses add nothing to them. The FC layers the global losses
        // reach get another gradient (paper routing: actor and critic FC; encoder routing:
        // critic FC, through f_w); Adam's first step is about lr * sign(gradient) whatever
        // its size, so the gradients are compared through Adam's first moments.
        for stage in [GlobalStage::Paper, GlobalStage::PaperActorThroughX, GlobalStage::Encoder] {
            let views = 2;
            let mut joint = Workers::new(&spec(), views, Device::Cpu, 1e-3, 1e-3);
            let mut g = AttentionGlobal::new(&spec(), views, 0.1, stage, Device::Cpu, (1e-3, 1e-3));
            // Copies, not seeds: other tests draw from libtorch's global generator concurrently.
            let mut alone = copy(&joint);
            let mut rng = rand::rngs::StdRng::seed_from_u64(6);
            let b = lockstep_replay(views).sample(8, None, &mut rng, Device::Cpu).unwrap();
            g.update(&mut joint, &b, 0.99, 0.01);
            let reward = if stage.pools_actor_hidden() { &b.reward_c } else { &b.reward };
            alone.update(&GroupBatch::of_views(&b, reward), 0.99, 0.01, None);
            for ((n, x), (_, y)) in joint.net.encoder_variables().iter().zip(alone.net.encoder_variables()) {
                let diff = (x - y).abs().max().double_value(&[]);
                assert!(diff < 1e-7, "{stage:?}: {n} differs by {diff}");
            }
            let moved = |part: &str| {
                moments(&joint, part).iter().zip(moments(&alone, part)).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max)
            };
            assert!(moved("q.fc") > 0.0, "{stage:?}: the critic FC layers got no global gradient");
            if stage.pools_actor_hidden() {
                assert!(moved("mu.fc") > 0.0, "{stage:?}: the actor FC layers got no global gradient");
            }
        }
    }

    #[test]
    fn the_joint_update_spread_over_member_threads_computes_the_joint_update() {
        // The same networks, targets and Adam moments (workers' and global) after a few
        // updates as on one thread, for both routings the threads take; the losses and the
        // attention alike.
        let views = 3;
        let batches = lockstep_batches(views, 12);
        for stage in [GlobalStage::Paper, GlobalStage::Encoder] {
            let mut serial = Workers::new(&spec(), views, Device::Cpu, 1e-3, 1e-3);
            let mut global = AttentionGlobal::new(&spec(), views, 0.1, stage, Device::Cpu, (1e-3, 1e-3));
            let mut spread = copy(&serial).with_member_threads(2);
            assert_eq!(spread.member_threads, 2);
            let mut twin = AttentionGlobal::new(&spec(), views, 0.1, stage, Device::Cpu, (1e-3, 1e-3));
            copy_global(&global, &twin);
            for b in &batches {
                let (one, two) = (global.update(&mut serial, b, 0.99, 0.01), twin.update(&mut spread, b, 0.99, 0.01));
                let pairs = [(one.critic, two.critic), (one.actor, two.actor)].into_iter();
                let pairs = pairs.chain(one.attention.iter().copied().zip(two.attention.iter().copied()));
                let pairs = pairs.chain(
                    one.workers.iter().zip(&two.workers).flat_map(|(a, b)| [(a.critic, b.critic), (a.actor, b.actor)]),
                );
                for (a, b) in pairs {
                    assert!((a - b).abs() < 1e-5, "{stage:?}: a loss or weight {a} / {b} on two threads");
                }
            }
            let mut tensors = serial.named_tensors("w").into_iter().zip(spread.named_tensors("w")).collect::<Vec<_>>();
            tensors.extend(global.learner.named_tensors("g").into_iter().zip(twin.learner.named_tensors("g")));
            for ((name, a), (_, b)) in tensors {
                let diff = (&a - &b).abs().max().double_value(&[]);
                assert!(diff < 1e-5, "{stage:?}: {name} differs by {diff} on two threads");
            }
        }
    }

    #[test]
    fn the_pooled_norm_standardises_x_k_alike_when_acting_and_when_training() {
        let views = 3;
        let global = AttentionGlobal::new(&spec(), views, 0.1, GlobalStage::Paper, Device::Cpu, (1e-3, 1e-3))
            .with_pooled_norm(true);
        let features: Vec<Vec<f32>> =
            (0..views).map(|w| (0..16).map(|i| (i * (w + 1)) as f32 * 0.3 + w as f32).collect()).collect();
        let (action, p) = global.act(&features, &[2.0, -1.0, 0.5], &[true, true, false]);
        // The same x_k on the update's path: eq:pool on tensors, then `read`.
        let x = Tensor::from_slice(&features.concat()).view([views as i64, 1, 16]);
        let p = Tensor::from_slice(&p.iter().map(|&v| v as f32).collect::<Vec<_>>()).view([1, views as i64]);
        let xk = global.read(crate::attention::pooled_state(&p, &x.transpose(0, 1)));
        let (mean, var) = (xk.mean(Kind::Float).double_value(&[]), xk.var(false).double_value(&[]));
        assert!(mean.abs() < 1e-5 && (var - 1.0).abs() < 1e-3, "x_k standardised: mean {mean}, var {var}");
        let want = adrl_common::nets::to_vec(&policy(&global.learner.net.actor, &xk));
        for (a, b) in action.iter().zip(&want) {
            assert!((a - b).abs() < 1e-5, "the acting path's a^c {action:?} against the update's {want:?}");
        }
        let plain = AttentionGlobal::new(&spec(), views, 0.1, GlobalStage::Paper, Device::Cpu, (1e-3, 1e-3));
        assert_eq!(
            plain.read(xk.shallow_clone() * 3.0).sum(Kind::Float).double_value(&[]),
            (xk * 3.0).sum(Kind::Float).double_value(&[]),
            "off: x_k as pooled"
        );
    }

    /// `adrl.global_trains_in_workers_stage` (and `global_updates_per_tick > 1`) call the
    /// global-only update under every routing; the encoder routing pools z (bottleneck 8
    /// here) where the others pool the actor layers (16), so a target built from the wrong
    /// one fails on the shapes (a run under the encoder routing stopped on it).
    #[test]
    fn the_global_only_update_pools_the_next_state_as_its_routing_does() {
        let views = 2;
        for stage in
            [GlobalStage::Paper, GlobalStage::PaperActorThroughX, GlobalStage::Encoder, GlobalStage::FrozenWorkers]
        {
            let workers = Workers::new(&spec(), views, Device::Cpu, 1e-3, 1e-3);
            let mut global = AttentionGlobal::new(&spec(), views, 0.1, stage, Device::Cpu, (1e-3, 1e-3));
            for b in &lockstep_batches(views, 2) {
                let l = global.update_global_only(&workers, b, 0.99, 0.01);
                assert!(l.critic.is_finite() && l.actor.is_finite(), "{stage:?}: losses {} {}", l.critic, l.actor);
            }
        }
    }

    #[test]
    fn the_frozen_workers_routing_trains_the_global_network_and_leaves_every_worker_tensor_alone() {
        let views = 3;
        let mut workers = Workers::new(&spec(), views, Device::Cpu, 1e-3, 1e-3);
        let before = copy(&workers);
        let mut global =
            AttentionGlobal::new(&spec(), views, 0.1, GlobalStage::FrozenWorkers, Device::Cpu, (1e-3, 1e-3));
        let global_before: Vec<Tensor> = global.learner.named_tensors("g").into_iter().map(|(_, t)| t.copy()).collect();
        for b in &lockstep_batches(views, 4) {
            let losses = global.update(&mut workers, b, 0.99, 0.01);
            assert!(losses.workers.is_empty(), "no worker loss is computed");
            assert!(losses.critic.is_finite() && losses.actor.is_finite());
        }
        for ((name, a), (_, b)) in workers.named_tensors("w").into_iter().zip(before.named_tensors("w")) {
            assert_eq!((&a - &b).abs().max().double_value(&[]), 0.0, "{name} moved in a frozen global stage");
        }
        let moved = global
            .learner
            .named_tensors("g")
            .into_iter()
            .zip(&global_before)
            .filter(|((_, a), b)| (a - *b).abs().max().double_value(&[]) > 0.0)
            .map(|((n, _), _)| n)
            .collect::<Vec<_>>();
        for part in ["critic", "actor", "attention"] {
            assert!(moved.iter().any(|n| n.contains(part)), "{part} of the global network did not move: {moved:?}");
        }
    }

    #[test]
    fn the_global_actor_loss_trains_mu_c_alone_except_under_the_through_x_routing() {
        for stage in [GlobalStage::Paper, GlobalStage::PaperActorThroughX, GlobalStage::Encoder] {
            let views = 2;
            let workers = Workers::new(&spec(), views, Device::Cpu, 1e-3, 1e-3);
            let global = AttentionGlobal::new(&spec(), views, 0.1, stage, Device::Cpu, (1e-3, 1e-3));
            let mut rng = rand::rngs::StdRng::seed_from_u64(7);
            let b = lockstep_replay(views).sample(8, None, &mut rng, Device::Cpu).unwrap();
            let e = workers.encode(&GroupBatch::of_views(&b, &b.reward_c));
            let (x, _) = global.pool(&workers.net.layers, &e.detached, &b.live, &global.learner.net.g, stage, true);
            let xa = global.actor_input(&workers, &e, &b, &global.learner.net.g, &x);
            deterministic_actor_loss(&global.learner.net.critic, &global.learner.net.actor, &xa, 0.0).backward();
            let actor_fc = grad_sum(&workers.net, "actor/mu.");
            let mu_c: f64 = sorted_variables(&global.learner.net.actor_vs, "")
                .iter()
                .map(|(_, t)| t.grad().abs().sum(Kind::Float).double_value(&[]))
                .sum();
            assert!(mu_c > 0.0, "{stage:?}: mu^c got no gradient");
            if stage == GlobalStage::PaperActorThroughX {
                assert!(actor_fc > 0.0, "{stage:?}: the global actor loss must reach mu^(w)'s FC");
            } else {
                assert_eq!(actor_fc, 0.0, "{stage:?}: the global actor loss moved the workers' actor FC");
            }
        }
    }
}
