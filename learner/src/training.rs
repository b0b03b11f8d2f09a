//! DDPG for the workers and the global network, and the joint update of the global stage.
//!
//! The N workers of a method are one `Workers` learner: their networks are stacked (see
//! `WorkerNet`), so one update runs all of them in the same batched kernels, each on its own
//! batch (the workers' stage: its own replay; the lockstep methods: its own camera of a
//! shared batch). Each worker's loss reaches only its own parameters.
//!
//! Workers' stage: every worker's critic trains its encoder and Q on its own view; its actor
//! trains mu on the detached features of that same pass. Global stage (`GlobalLearner::
//! update`): one mini-batch of lockstep steps trains the workers on their own views and the
//! global actor-critic on the pooled state x_k (eq:pool) with r^c (eq:r_c), routed as
//! `GlobalStage` says.

use std::collections::HashMap;

use adrl_common::config::GlobalStage;
use adrl_common::nets::{
    Adam, AdamSlices, MemberSlice, Mlp, NetSpec, WorkerLayers, WorkerNet, flatten_variables, policy, soft_update,
    sorted_variables, value,
};
use tch::{Device, Kind, Tensor, nn};

use crate::replay::Batch;
use crate::td3::{Td3Settings, TwinCritic};

/// N workers' networks, target networks and optimisers (N = 1 for DDPG and D3PG).
pub struct Workers {
    pub net: WorkerNet,
    pub target: WorkerNet,
    pub critic_opt: Adam,
    pub actor_opt: Adam,
    /// Threads that `update` spreads the members over (`net.learner_parallelism = "members"`),
    /// each running its group's update on one libtorch thread; 1: all members in the same
    /// kernels on the calling thread's libtorch threads.
    pub member_threads: usize,
    /// `ddpg.pre_tanh_penalty`: lambda of the actors' lambda * mean(u^2) term.
    pub pre_tanh_penalty: f64,
    /// `ddpg.actor_beside_critic`: `update` runs the actor's passes on a second thread
    /// beside the critic's, on the critic before its step.
    pub actor_beside_critic: bool,
    /// `ddpg.td3`: the second critic and TD3's update (`crate::td3`).
    pub td3: Option<TwinCritic>,
}

#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Losses {
    pub critic: f64,
    pub actor: f64,
}

/// A batch for N workers at once, member first: worker w's observations, actions, rewards
/// and masks (where its view was live) at index w.
pub struct GroupBatch {
    /// Each worker's observations [B, ...] (N of them; pixel batches keep the replay's
    /// channels-last layout).
    pub obs: Vec<Tensor>,
    pub next_obs: Vec<Tensor>,
    /// [N, B, A]
    pub action: Tensor,
    /// [N, B, 1]
    pub reward: Tensor,
    pub terminated: Tensor,
    /// [N, B, 1]: the view live in s (actor loss), and in both s and s' (critic loss).
    pub live: Tensor,
    pub both_live: Tensor,
}

impl GroupBatch {
    /// The views of one lockstep batch ([B, V, ...]), one per worker, with `reward` (r or
    /// r^c, [B, 1]) and the applied action for every worker.
    pub fn of_views(b: &Batch, reward: &Tensor) -> GroupBatch {
        let v = b.obs.size()[1];
        let per_view = |t: &Tensor| t.unsqueeze(0).expand([v, -1, -1], false);
        let live = b.live.transpose(0, 1).unsqueeze(2).to_kind(Kind::Float);
        let next_live = b.next_live.transpose(0, 1).unsqueeze(2).to_kind(Kind::Float);
        GroupBatch {
            obs: views_of(&b.obs),
            next_obs: views_of(&b.next_obs),
            action: per_view(&b.action),
            reward: per_view(reward),
            terminated: per_view(&b.terminated),
            both_live: &live * next_live,
            live,
        }
    }

    /// One batch per worker, each of that worker's own (one-view) replay.
    /// Member `m` alone, as a one-member group (its slice of every field).
    pub fn member(&self, m: usize) -> GroupBatch {
        self.members(m, 1)
    }

    /// Members `first..first + count`, as a group of their own.
    pub fn members(&self, first: usize, count: usize) -> GroupBatch {
        let part = |t: &Tensor| t.narrow(0, first as i64, count as i64);
        let shallow = |v: &[Tensor]| v[first..first + count].iter().map(|t| t.shallow_clone()).collect();
        GroupBatch {
            obs: shallow(&self.obs),
            next_obs: shallow(&self.next_obs),
            action: part(&self.action),
            reward: part(&self.reward),
            terminated: part(&self.terminated),
            live: part(&self.live),
            both_live: part(&self.both_live),
        }
    }

    pub fn of_own(batches: &[Batch]) -> GroupBatch {
        let cat = |f: fn(&Batch) -> &Tensor| Tensor::stack(&batches.iter().map(f).collect::<Vec<_>>(), 0);
        let live = cat(|b| &b.live).to_kind(Kind::Float);
        let next_live = cat(|b| &b.next_live).to_kind(Kind::Float);
        GroupBatch {
            obs: batches.iter().map(|b| b.obs.select(1, 0)).collect(),
            next_obs: batches.iter().map(|b| b.next_obs.select(1, 0)).collect(),
            action: cat(|b| &b.action),
            reward: cat(|b| &b.reward),
            terminated: cat(|b| &b.terminated),
            both_live: &live * next_live,
            live,
        }
    }
}

/// The views of a batch's observations [B, V, ...] as V tensors [B, ...].
pub fn views_of(obs: &Tensor) -> Vec<Tensor> {
    (0..obs.size()[1]).map(|v| obs.select(1, v)).collect()
}

/// The encoders' passes over a group batch: online (with gradient, for the critic loss)
/// and the targets' on the next states. Every loss of an update reuses them, so each
/// encoder runs once per batch and network.
pub struct Encoded {
    /// z(s) [N, B, F] with the gradient to the encoders.
    pub z: Tensor,
    pub detached: Tensor,
    /// The targets' z(s'), no gradient.
    pub z_next: Tensor,
}

/// Mean over each member's batch where `mask` is 1: [N, B, 1] -> [N].
fn masked_means(values: &Tensor, mask: &Tensor) -> Tensor {
    (values * mask).sum_dim_intlist([1, 2].as_slice(), false, Kind::Float)
        / mask.sum_dim_intlist([1, 2].as_slice(), false, Kind::Float).clamp_min(1.0)
}

impl Workers {
    pub fn new(spec: &NetSpec, members: usize, device: Device, actor_lr: f64, critic_lr: f64) -> Workers {
        let net = WorkerNet::new(spec, members, device);
        let mut target = WorkerNet::new(spec, members, device);
        target.copy_from(&net);
        let critic_opt = Adam::new(&net.critic_flat, sorted_variables(&net.critic_vs, ""), critic_lr);
        let actor_opt = Adam::new(&net.actor_flat, sorted_variables(&net.actor_vs, ""), actor_lr);
        Workers {
            net,
            target,
            critic_opt,
            actor_opt,
            member_threads: 1,
            pre_tanh_penalty: 0.0,
            actor_beside_critic: false,
            td3: None,
        }
    }

    /// TD3's update instead of DDPG's (`ddpg.td3`; None: DDPG). It runs on the calling
    /// thread: `update` then spreads nothing over member threads.
    pub fn with_td3(mut self, settings: Option<Td3Settings>, critic_lr: f64) -> Workers {
        let (spec, n, device) = (&self.net.spec, self.members(), self.net.device());
        self.td3 = settings.map(|s| TwinCritic::new(spec, n, device, critic_lr, s));
        self
    }

    /// Spread `update` over `threads` groups of members (CPU only; 1 or a single member:
    /// no spreading).
    pub fn with_member_threads(mut self, threads: usize) -> Workers {
        self.set_member_threads(threads);
        self
    }

    /// The actors' losses with `ddpg.pre_tanh_penalty` = `lambda` (default 0, the paper's).
    pub fn with_pre_tanh_penalty(mut self, lambda: f64) -> Workers {
        self.pre_tanh_penalty = lambda;
        self
    }

    /// `ddpg.actor_beside_critic` (CPU only: the two passes share the device elsewhere).
    pub fn with_actor_beside_critic(mut self, beside: bool) -> Workers {
        self.actor_beside_critic = beside && self.net.device() == Device::Cpu;
        self
    }

    /// `with_member_threads` on a built learner.
    pub fn set_member_threads(&mut self, threads: usize) {
        if self.net.device() == Device::Cpu {
            self.member_threads = threads.clamp(1, self.members());
        }
    }

    pub fn members(&self) -> usize {
        self.net.members
    }

    pub fn encode(&self, b: &GroupBatch) -> Encoded {
        encode(&self.net.layers, &self.target.layers, b)
    }

    /// Per member, the masked mean of squared TD errors: y = r + gamma (1 - terminated)
    /// Q'(s', mu'(s')). [N]
    pub fn critic_losses(&self, b: &GroupBatch, e: &Encoded, gamma: f64) -> Tensor {
        critic_losses(&self.net.layers, &self.target.layers, b, e, gamma)
    }

    /// Per member, -Q(s, mu(s)) (+ the pre-tanh penalty) on the detached features of the
    /// critic's pass: the actor loss trains mu only (the encoder belongs to the critic). [N]
    pub fn actor_losses(&self, b: &GroupBatch, e: &Encoded) -> Tensor {
        actor_losses(&self.net.layers, b, e, self.pre_tanh_penalty)
    }

    /// One DDPG update of every worker on its part of the batch; `active` (default: all)
    /// leaves out workers without data (their losses count zero).
    pub fn update(&mut self, b: &GroupBatch, gamma: f64, tau: f64, active: Option<&[bool]>) -> Vec<Losses> {
        let weight = active.map(|a| {
            Tensor::from_slice(&a.iter().map(|&x| if x { 1f32 } else { 0.0 }).collect::<Vec<_>>())
                .to_device(self.net.device())
        });
        self.observe_inputs(&b.obs, weight.as_ref());
        if self.td3.is_some() {
            return self.update_td3(b, gamma, tau, weight);
        }
        if self.member_threads > 1 {
            return self.update_member_groups(b, gamma, tau, weight);
        }
        if self.actor_beside_critic {
            return self.update_actor_beside_critic(b, gamma, tau, weight);
        }
        let weighted = |l: &Tensor| weighted_sum(l, weight.as_ref());
        self.critic_opt.zero_grad();
        let e = self.encode(b);
        let lc = self.critic_losses(b, &e, gamma);
        weighted(&lc).backward();
        self.critic_opt.step();
        self.actor_opt.zero_grad();
        let la = self.actor_losses(b, &e);
        weighted(&la).backward();
        self.actor_opt.step();
        self.soft_update(tau);
        losses_of(&lc, &la)
    }

    /// `update` with the members split into `member_threads` groups, each updated on a
    /// thread of its own with one libtorch thread: the same computation per member (its
    /// losses reach only its own parameters, and Adam is elementwise), in coarse parallel
    /// pieces. Two threads of intra-op parallelism meet at every kernel, so an actor holding
    /// one core stalls both; here it delays one group (docs/bench.md).
    fn update_member_groups(&mut self, b: &GroupBatch, gamma: f64, tau: f64, weight: Option<Tensor>) -> Vec<Losses> {
        let (critic_step, actor_step) = (self.critic_opt.slices_for_next_step(), self.actor_opt.slices_for_next_step());
        let jobs: Vec<(MemberGroup, Option<Tensor>)> = self
            .member_groups(b)
            .into_iter()
            .map(|g| {
                let w = weight.as_ref().map(|w| w.narrow(0, g.first as i64, g.count as i64));
                (g, w)
            })
            .collect();
        let (results, ()) =
            on_member_threads(jobs, |(g, w)| g.update(w.as_ref(), gamma, tau, critic_step, actor_step), || ());
        let (lc, la): (Vec<Tensor>, Vec<Tensor>) = results.into_iter().unzip();
        losses_of(&Tensor::cat(&lc, 0), &Tensor::cat(&la, 0))
    }

    /// `update` with the actor's passes on a thread beside the critic's, each on one
    /// libtorch thread: both losses on the parameters as they are before this update (the
    /// actor loss reads the critic through leaves of its own, so neither backward touches
    /// the other's gradients), then both Adam steps and the target update. The one
    /// difference from `update`: the actor follows the critic of one step before.
    fn update_actor_beside_critic(
        &mut self,
        b: &GroupBatch,
        gamma: f64,
        tau: f64,
        weight: Option<Tensor>,
    ) -> Vec<Losses> {
        let n = self.members();
        let (critic_step, actor_step) = (self.critic_opt.slices_for_next_step(), self.actor_opt.slices_for_next_step());
        // Each thread owns its views of the batch: tensors are not shared between threads.
        let own = |part| (part, b.members(0, n), weight.as_ref().map(Tensor::shallow_clone));
        let parts = vec![
            own(PassPart {
                net: self.net.member_slice(0, n, true),
                critic_target: Some(self.target.member_slice(0, n, false)),
            }),
            own(PassPart { net: self.net.member_slice(0, n, true), critic_target: None }),
        ];
        let penalty = self.pre_tanh_penalty;
        let (mut done, ()) = on_member_threads(
            parts,
            |(part, b, weight)| {
                let net = &part.net.layers;
                let loss = match &part.critic_target {
                    Some(target) => critic_losses(net, &target.layers, &b, &encode(net, &target.layers, &b), gamma),
                    None => actor_losses_on(net, &b, &tch::no_grad(|| net.features(&b.obs)), penalty),
                };
                weighted_sum(&loss, weight.as_ref()).backward();
                (part, loss.detach())
            },
            || (),
        );
        let (actor, la) = done.pop().expect("two parts");
        let (critic, lc) = done.pop().expect("two parts");
        // SAFETY: each slice set covers its whole store once, its gradients its own leaves';
        // both passes are done and nothing else reads or writes the stores meanwhile.
        unsafe {
            step_slices(&critic.net.critic_vars, critic_step);
            step_slices(&actor.net.actor_vars, actor_step);
        }
        self.soft_update(tau);
        losses_of(&lc, &la)
    }

    /// `update` under TD3 (`crate::td3`): both critics on the clipped double-Q target at a
    /// smoothed target action; the actor and every target only when `TwinCritic::actor_due`
    /// (between those, the actor loss reported is the last one taken; 0 before the first).
    fn update_td3(&mut self, b: &GroupBatch, gamma: f64, tau: f64, weight: Option<Tensor>) -> Vec<Losses> {
        let weighted = |l: &Tensor| weighted_sum(l, weight.as_ref());
        let twin = self.td3.as_mut().expect("update_td3 runs with TD3 on");
        self.critic_opt.zero_grad();
        twin.zero_grad();
        let e = encode(&self.net.layers, &self.target.layers, b);
        let y = tch::no_grad(|| {
            let a_next = twin.smoothed(&self.target.layers.act(&e.z_next));
            let q_next = self.target.layers.q(&e.z_next, &a_next).minimum(&twin.target_q(&e.z_next, &a_next));
            &b.reward + (1.0 - &b.terminated) * q_next * gamma
        });
        let td = |q: Tensor| masked_means(&(q - &y).square(), &b.both_live);
        let lc = td(self.net.layers.q(&e.z, &b.action));
        let lc2 = td(twin.q(&e.detached, &b.action));
        weighted(&(&lc + &lc2)).backward();
        self.critic_opt.step();
        twin.step();
        if twin.actor_due() {
            twin.soft_update(tau);
            self.actor_opt.zero_grad();
            let la = actor_losses(&self.net.layers, b, &e, self.pre_tanh_penalty);
            weighted(&la).backward();
            self.actor_opt.step();
            twin.last_actor_losses = la.detach();
            self.soft_update(tau);
        }
        let twin = self.td3.as_ref().expect("TD3 on");
        losses_of(&lc, &twin.last_actor_losses)
    }

    /// Fold a batch's observations into the running input statistics (`net.input_norm`) of
    /// the networks and their targets alike: the target applies the same standardisation
    /// as the network it follows (and the soft update then leaves the statistics as they are).
    pub fn observe_inputs(&self, obs: &[Tensor], weight: Option<&Tensor>) {
        self.net.observe_inputs(obs, weight);
        if let (Some(t), Some(n)) = (&self.target.layers.encoder.input_norm, &self.net.layers.encoder.input_norm) {
            t.copy_from(n);
        }
    }

    pub fn soft_update(&mut self, tau: f64) {
        soft_update(&self.target.critic_flat, &self.net.critic_flat, tau);
        soft_update(&self.target.actor_flat, &self.net.actor_flat, tau);
    }

    /// `Diagnostics` of every worker on a group batch with returns `mc` [N, B, 1].
    pub fn diagnose(&self, b: &GroupBatch, mc: &Tensor) -> Vec<Diagnostics> {
        tch::no_grad(|| {
            let z = self.net.features(&b.obs);
            let q = self.net.q(&z, &b.action);
            let pre = self.net.layers.actor.forward(&z);
            (0..self.members() as i64).map(|m| Diagnostics::of(&q.get(m), &mc.get(m), &pre.get(m))).collect()
        })
    }

    /// Worker `m`'s parameter blob (what an actor running it loads).
    pub fn params_of(&self, m: usize) -> Vec<f32> {
        self.net.member_params(m)
    }

    /// Networks, targets and both Adam states under `prefix` (checkpoints), and TD3's
    /// second critic under `<prefix>.td3`.
    pub fn named_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = self.own_named_tensors(prefix);
        out.extend(self.td3.iter().flat_map(|t| t.named_tensors(&format!("{prefix}.td3"))));
        out
    }

    /// `named_tensors` without TD3's second critic.
    fn own_named_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        checkpoint_names(
            prefix,
            self.net.named_variables(),
            self.target.named_variables(),
            [&self.critic_opt, &self.actor_opt],
        )
    }

    pub fn load_named(&mut self, prefix: &str, saved: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        copy_saved(self.own_named_tensors(prefix), saved)?;
        load_optimisers(prefix, [&mut self.critic_opt, &mut self.actor_opt], saved)?;
        match &mut self.td3 {
            Some(t) => t.load_named(&format!("{prefix}.td3"), saved),
            None => Ok(()),
        }
    }
}

/// `f` on every item, each on a thread with one libtorch thread: the first on the calling
/// thread, every other on a scoped thread of its own; then `also` on the calling thread,
/// while the others may still run. The results in the items' order, and `also`'s.
pub(crate) fn on_member_threads<T: Send, R: Send, A>(
    items: Vec<T>,
    f: impl Fn(T) -> R + Sync,
    also: impl FnOnce() -> A,
) -> (Vec<R>, A) {
    let outer_threads = tch::get_num_threads();
    let run = |item: T| {
        tch::set_num_threads(1);
        f(item)
    };
    let out = std::thread::scope(|scope| {
        let mut items = items;
        let own = items.remove(0);
        let others: Vec<_> = items
            .into_iter()
            .map(|item| {
                scope.spawn(|| {
                    adrl_common::nets::flush_denormals();
                    run(item)
                })
            })
            .collect();
        let mut out = vec![run(own)];
        let also = also();
        out.extend(others.into_iter().map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))));
        (out, also)
    });
    tch::set_num_threads(outer_threads);
    out
}

/// One of the two passes of `Workers::update_actor_beside_critic`: the network's slice
/// (leaves) it trains and, for the critic's pass, the target's slice.
struct PassPart {
    net: MemberSlice,
    critic_target: Option<MemberSlice>,
}

/// One Adam step of a group's variables (`MemberSlice`), each with its own gradient.
///
/// # Safety
/// As `AdamSlices::step`: the variables are this group's own part of the step's store, and
/// no other thread steps, reads or writes them meanwhile.
unsafe fn step_slices(vars: &[Tensor], step: AdamSlices) {
    // SAFETY: the caller's guarantee, variable by variable.
    vars.iter().for_each(|v| unsafe { step.step(v) });
}

/// The soft target update of one group: its target slices a step of `tau` toward its own.
fn soft_update_slices(target: &MemberSlice, net: &MemberSlice, tau: f64) {
    tch::no_grad(|| {
        let pairs = target.critic_vars.iter().zip(&net.critic_vars);
        for (t, s) in pairs.chain(target.actor_vars.iter().zip(&net.actor_vars)) {
            let _ = t.shallow_clone().lerp_(s, tau);
        }
    });
}

/// `Workers::encode` on any layers (all members, or a `MemberSlice`'s).
pub(crate) fn encode(net: &WorkerLayers, target: &WorkerLayers, b: &GroupBatch) -> Encoded {
    let z = net.features(&b.obs);
    let z_next = tch::no_grad(|| target.features(&b.next_obs));
    Encoded { detached: z.detach(), z, z_next }
}

/// `Workers::critic_losses` on any layers.
fn critic_losses(net: &WorkerLayers, target: &WorkerLayers, b: &GroupBatch, e: &Encoded, gamma: f64) -> Tensor {
    let qn = tch::no_grad(|| target.q(&e.z_next, &target.act(&e.z_next)));
    critic_losses_to(net, b, e, &qn, gamma)
}

/// The workers' critic losses against the targets' Q'(s', mu'(s')) = `qn` [N, B, 1].
pub(crate) fn critic_losses_to(net: &WorkerLayers, b: &GroupBatch, e: &Encoded, qn: &Tensor, gamma: f64) -> Tensor {
    let q = net.q(&e.z, &b.action);
    let y: Tensor = tch::no_grad(|| &b.reward + (1.0 - &b.terminated) * qn * gamma);
    masked_means(&(q - y).square(), &b.both_live)
}

/// What the target workers make of s' (no gradient): x'^(w), what eq:pool takes at s' as
/// `stage` routes it (their actors' hidden layers h'^(w) on z', or z' itself), and
/// Q'^(w)(z', mu'^(w)(z')) [N, B, 1]. The workers' TD targets and eq:pool at s' (the global
/// critic's target) both need them: computed once per update, the routing's choice made
/// here so that no update can pool the other one.
pub(crate) struct NextView {
    pub pooled: Tensor,
    pub q: Tensor,
}

impl NextView {
    pub fn of(target: &WorkerLayers, z_next: &Tensor, stage: GlobalStage) -> NextView {
        tch::no_grad(|| {
            let hidden = target.actor.hidden(z_next);
            let q = target.q(z_next, &target.actor.head(&hidden).tanh());
            let pooled = if stage.pools_actor_hidden() { hidden } else { z_next.shallow_clone() };
            NextView { pooled, q }
        })
    }
}

/// A critic's variables made constants for the passes built while this lives. An actor
/// loss needs dQ/da, never the critic's own gradient there (the critic has taken its step,
/// and its gradient is cleared before the next one), so libtorch leaves out the critic's
/// weight-gradient products: about a tenth of a DDPG update's multiply-adds. Autograd fixes
/// what a backward computes when the pass is built, so the scope may end before `backward`.
pub(crate) struct FrozenCritic(Vec<Tensor>);

impl FrozenCritic {
    pub(crate) fn new(variables: Vec<Tensor>) -> FrozenCritic {
        FrozenCritic(variables.into_iter().map(|v| v.set_requires_grad(false)).collect())
    }
}

impl Drop for FrozenCritic {
    fn drop(&mut self) {
        for v in &self.0 {
            let _ = v.set_requires_grad(true);
        }
    }
}

/// `Workers::actor_losses` on any layers.
fn actor_losses(net: &WorkerLayers, b: &GroupBatch, e: &Encoded, pre_tanh_penalty: f64) -> Tensor {
    actor_losses_on(net, b, &e.detached, pre_tanh_penalty)
}

/// `actor_losses` on features `z` [N, B, F] without a gradient.
fn actor_losses_on(net: &WorkerLayers, b: &GroupBatch, z: &Tensor, pre_tanh_penalty: f64) -> Tensor {
    let pre = net.actor.forward(z);
    let q = {
        let _frozen = FrozenCritic::new(net.critic.variables());
        net.q(z, &pre.tanh())
    };
    let loss = -masked_means(&q, &b.live);
    if pre_tanh_penalty > 0.0 { loss + masked_means(&pre_tanh_term(&pre, pre_tanh_penalty), &b.live) } else { loss }
}

/// `ddpg.pre_tanh_penalty`'s term per row: lambda * mean(u^2) over the action components
/// of pre-tanh outputs u [.., A] -> [.., 1].
fn pre_tanh_term(pre: &Tensor, lambda: f64) -> Tensor {
    pre.square().mean_dim(-1, true, Kind::Float) * lambda
}

/// A deterministic actor's loss on features x: -mean Q(x, tanh(u)) with u = mu(x), plus
/// `ddpg.pre_tanh_penalty`'s term (mu^c, FT-COMB's actor).
pub(crate) fn deterministic_actor_loss(critic: &Mlp, actor: &Mlp, x: &Tensor, pre_tanh_penalty: f64) -> Tensor {
    let pre = actor.forward(x);
    let q = {
        let _frozen = FrozenCritic::new(critic.variables());
        value(critic, x, &pre.tanh())
    };
    let loss = -q.mean(Kind::Float);
    if pre_tanh_penalty > 0.0 { loss + pre_tanh_term(&pre, pre_tanh_penalty).mean(Kind::Float) } else { loss }
}

/// The sum of per-member losses [N], each weighted where `weight` [N] is given.
fn weighted_sum(losses: &Tensor, weight: Option<&Tensor>) -> Tensor {
    match weight {
        Some(w) => (losses * w).sum(Kind::Float),
        None => losses.sum(Kind::Float),
    }
}

/// Members `first..first + count` of a `Workers`, for a thread of their own: owned views
/// of their parameters and their part of a batch (`Workers::member_groups`).
pub(crate) struct MemberGroup {
    pub net: MemberSlice,
    pub target: MemberSlice,
    pub batch: GroupBatch,
    pub pre_tanh_penalty: f64,
    pub first: usize,
    pub count: usize,
}

impl Workers {
    /// The members split into `member_threads` contiguous groups, with their parts of `b`.
    pub(crate) fn member_groups(&self, b: &GroupBatch) -> Vec<MemberGroup> {
        let (n, groups) = (self.members(), self.member_threads);
        (0..groups)
            .map(|g| {
                let (first, count) = (g * n / groups, (g + 1) * n / groups - g * n / groups);
                MemberGroup {
                    net: self.net.member_slice(first, count, true),
                    target: self.target.member_slice(first, count, false),
                    batch: b.members(first, count),
                    pre_tanh_penalty: self.pre_tanh_penalty,
                    first,
                    count,
                }
            })
            .collect()
    }
}

impl MemberGroup {
    /// `Workers::update`'s steps on this group: critic loss, then `step_actor` (each
    /// member's losses weighted by `weight`). Returns the losses ([k], [k]).
    fn update(
        self,
        weight: Option<&Tensor>,
        gamma: f64,
        tau: f64,
        critic_step: AdamSlices,
        actor_step: AdamSlices,
    ) -> (Tensor, Tensor) {
        let (net, target, b) = (&self.net.layers, &self.target.layers, &self.batch);
        let e = encode(net, target, b);
        let lc = critic_losses(net, target, b, &e, gamma);
        weighted_sum(&lc, weight).backward();
        let la = self.step_actor(&e, weight, tau, critic_step, actor_step);
        (lc.detach(), la)
    }

    /// What follows the backward of the group's critic losses: the critic's Adam step, the
    /// actor loss on the stepped critic (weighted by `weight`) and its step, the target
    /// update. Returns the actor losses [k].
    pub(crate) fn step_actor(
        &self,
        e: &Encoded,
        weight: Option<&Tensor>,
        tau: f64,
        critic_step: AdamSlices,
        actor_step: AdamSlices,
    ) -> Tensor {
        // SAFETY: each group's slices are its own members' parts of the stores, disjoint from
        // every other group's; the stores' `Adam`s outlive the scope these groups run in,
        // and nothing else uses the stores until every group is done.
        unsafe { step_slices(&self.net.critic_vars, critic_step) };
        let la = actor_losses(&self.net.layers, &self.batch, e, self.pre_tanh_penalty);
        weighted_sum(&la, weight).backward();
        // SAFETY: as for the critic's step.
        unsafe { step_slices(&self.net.actor_vars, actor_step) };
        soft_update_slices(&self.target, &self.net, tau);
        la.detach()
    }
}

/// Per-member losses [N] as numbers.
pub(crate) fn losses_of(critic: &Tensor, actor: &Tensor) -> Vec<Losses> {
    let (c, a) = (adrl_common::nets::to_vec(critic), adrl_common::nets::to_vec(actor));
    c.into_iter().zip(a).map(|(critic, actor)| Losses { critic: critic as f64, actor: actor as f64 }).collect()
}

pub use crate::records::Diagnostics;

/// Copy saved tensors into named live ones (weights, targets, Adam moments); the `.steps`
/// counters of Adam are loaded by the optimisers themselves.
pub fn copy_saved(named: Vec<(String, Tensor)>, saved: &HashMap<String, Tensor>) -> anyhow::Result<()> {
    tch::no_grad(|| -> anyhow::Result<()> {
        for (n, mut t) in named {
            if n.ends_with(".steps") {
                continue;
            }
            let src = saved.get(&n).ok_or_else(|| anyhow::anyhow!("the checkpoint lacks '{n}'"))?;
            if src.size() != t.size() {
                anyhow::bail!("the checkpoint's '{n}' has shape {:?}, the network {:?}", src.size(), t.size());
            }
            t.copy_(src);
        }
        Ok(())
    })
}

/// The |pre-tanh| beyond which tanh'(u) is exactly 0 in f32 (libtorch: 1.2e-7 at 9.0, 0 at
/// 9.1), so the actor loss passes no gradient to that component.
pub const DEAD_TANH: f64 = 9.1;

impl Diagnostics {
    fn of(q: &Tensor, mc: &Tensor, pre_tanh: &Tensor) -> Diagnostics {
        let mean = |t: &Tensor| t.mean(Kind::Float).double_value(&[]);
        let magnitude = pre_tanh.abs();
        Diagnostics {
            q: mean(q),
            mc_return: mean(mc),
            saturated: mean(&pre_tanh.tanh().abs().gt(0.99).to_kind(Kind::Float)),
            pre_tanh: mean(&magnitude),
            dead: mean(&magnitude.gt(DEAD_TANH).to_kind(Kind::Float)),
        }
    }
}

/// `ddpg.updates_per_tick` as a budget carried from tick to tick (0.5: one update every
/// other tick). Part of a method's checkpointed state.
#[derive(Debug, Clone, Copy, Default, serde::Serialize, serde::Deserialize)]
pub struct UpdateClock {
    pub budget: f64,
}

impl UpdateClock {
    /// Updates due over `ticks` ticks (more than one where the runtime went on ticking while
    /// an update ran); the same arithmetic as one call per tick.
    pub fn tick(&mut self, per_tick: f64, ticks: u64) -> u64 {
        let mut n = 0;
        for _ in 0..ticks {
            self.budget += per_tick;
            while self.budget >= 1.0 {
                self.budget -= 1.0;
                n += 1;
            }
        }
        n
    }
}

/// The checkpoint names of an actor-critic: `<prefix>.net.*`, `<prefix>.target.*` and the
/// critic's and actor's Adam states.
fn checkpoint_names(
    prefix: &str,
    net: Vec<(String, Tensor)>,
    target: Vec<(String, Tensor)>,
    [critic_opt, actor_opt]: [&Adam; 2],
) -> Vec<(String, Tensor)> {
    let mut out: Vec<(String, Tensor)> = net.into_iter().map(|(n, t)| (format!("{prefix}.net.{n}"), t)).collect();
    out.extend(target.into_iter().map(|(n, t)| (format!("{prefix}.target.{n}"), t)));
    out.extend(critic_opt.state(&format!("{prefix}.critic_opt")));
    out.extend(actor_opt.state(&format!("{prefix}.actor_opt")));
    out
}

fn load_optimisers(
    prefix: &str,
    [critic_opt, actor_opt]: [&mut Adam; 2],
    saved: &HashMap<String, Tensor>,
) -> anyhow::Result<()> {
    critic_opt.load_state(&format!("{prefix}.critic_opt"), saved)?;
    actor_opt.load_state(&format!("{prefix}.actor_opt"), saved)
}

/// A global network: actor mu^c and critic Q^c on a state `feat` wide that the method
/// builds from its views (ADRL: eq:pool's x_k, `algorithms::adrl::global`; FT-COMB: the
/// views' features side by side, `algorithms::ft_comb`), and the attention parameters g
/// (one per view), which live with the critic (its loss trains them; FT-COMB never uses
/// them, and keeps them so that both methods' checkpoints have one layout).
pub struct GlobalNet {
    pub critic_vs: nn::VarStore,
    pub actor_vs: nn::VarStore,
    pub critic_flat: Tensor,
    pub actor_flat: Tensor,
    pub critic: Mlp,
    pub actor: Mlp,
    pub g: Tensor,
}

impl GlobalNet {
    pub fn new(spec: &NetSpec, feat: i64, views: usize, attention_init: f64, device: Device) -> GlobalNet {
        let critic_vs = nn::VarStore::new(device);
        let actor_vs = nn::VarStore::new(device);
        let critic = Mlp::new(&(critic_vs.root() / "qc"), feat + spec.action_dim, &spec.fc, 1);
        let actor = Mlp::new(&(actor_vs.root() / "muc"), feat, &spec.fc, spec.action_dim);
        let g = critic_vs.root().var("attention_g", &[views as i64], nn::Init::Const(attention_init));
        let (critic_flat, actor_flat) = (flatten_variables(&critic_vs), flatten_variables(&actor_vs));
        GlobalNet { critic_vs, actor_vs, critic_flat, actor_flat, critic, actor, g }
    }

    pub fn g_values(&self) -> Vec<f64> {
        Vec::<f32>::try_from(self.g.detach().to_device(Device::Cpu)).unwrap().into_iter().map(f64::from).collect()
    }

    fn named_variables(&self) -> Vec<(String, Tensor)> {
        let mut v = sorted_variables(&self.critic_vs, "critic/");
        v.extend(sorted_variables(&self.actor_vs, "actor/"));
        v
    }
}

/// A global network with its target and optimisers: what ADRL's and FT-COMB's global
/// updates share. How the state is pooled, and which losses reach the workers, is each
/// method's own.
pub struct GlobalLearner {
    pub net: GlobalNet,
    pub target: GlobalNet,
    pub critic_opt: Adam,
    pub actor_opt: Adam,
    /// `ddpg.pre_tanh_penalty` of the global actor's loss.
    pub pre_tanh_penalty: f64,
    /// libtorch's intra-op threads for this learner's updates (0: the caller's;
    /// `net.lockstep_update_threads`). Its updates run in the lockstep stages, while the
    /// actors wait for the next global action.
    pub update_threads: i32,
}

/// libtorch's intra-op threads of this thread set for a scope (0: left as they are), and
/// set back when the scope ends.
pub struct IntraOpThreads(i32);

impl IntraOpThreads {
    pub fn set(threads: i32) -> IntraOpThreads {
        let before = tch::get_num_threads();
        if threads > 0 && threads != before {
            tch::set_num_threads(threads);
        }
        IntraOpThreads(before)
    }
}

impl Drop for IntraOpThreads {
    fn drop(&mut self) {
        if tch::get_num_threads() != self.0 {
            tch::set_num_threads(self.0);
        }
    }
}

impl GlobalLearner {
    /// A global network on a `feat`-wide state, its target a copy of it.
    pub fn new(
        spec: &NetSpec,
        feat: i64,
        views: usize,
        attention_init: f64,
        device: Device,
        (actor_lr, critic_lr): (f64, f64),
    ) -> GlobalLearner {
        let net = GlobalNet::new(spec, feat, views, attention_init, device);
        let target = GlobalNet::new(spec, feat, views, attention_init, device);
        soft_update(&target.critic_flat, &net.critic_flat, 1.0);
        soft_update(&target.actor_flat, &net.actor_flat, 1.0);
        let critic_opt = Adam::new(&net.critic_flat, sorted_variables(&net.critic_vs, ""), critic_lr);
        let actor_opt = Adam::new(&net.actor_flat, sorted_variables(&net.actor_vs, ""), actor_lr);
        GlobalLearner { net, target, critic_opt, actor_opt, pre_tanh_penalty: 0.0, update_threads: 0 }
    }

    /// Its updates on `threads` intra-op threads (`update_threads`).
    pub fn with_update_threads(mut self, threads: i32) -> GlobalLearner {
        self.update_threads = threads;
        self
    }

    /// The global actor's loss with `ddpg.pre_tanh_penalty` = `lambda` (default 0).
    pub fn with_pre_tanh_penalty(mut self, lambda: f64) -> GlobalLearner {
        self.pre_tanh_penalty = lambda;
        self
    }

    /// Networks, targets and Adam states under `prefix` (checkpoints).
    pub fn named_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        checkpoint_names(
            prefix,
            self.net.named_variables(),
            self.target.named_variables(),
            [&self.critic_opt, &self.actor_opt],
        )
    }

    pub fn load_named(&mut self, prefix: &str, saved: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        copy_saved(self.named_tensors(prefix), saved)?;
        load_optimisers(prefix, [&mut self.critic_opt, &mut self.actor_opt], saved)
    }

    /// mu^c's loss on the state `x` (detached by the caller where it must train mu^c only).
    pub fn actor_loss(&self, x: &Tensor) -> Tensor {
        deterministic_actor_loss(&self.net.critic, &self.net.actor, x, self.pre_tanh_penalty)
    }

    /// The critic's and actor's targets a step of `tau` toward the networks.
    pub fn soft_update_targets(&self, tau: f64) {
        soft_update(&self.target.critic_flat, &self.net.critic_flat, tau);
        soft_update(&self.target.actor_flat, &self.net.actor_flat, tau);
    }

    /// `Diagnostics` of the network on the state `x` of a batch with these actions.
    pub fn diagnose_at(&self, x: &Tensor, action: &Tensor, mc: &Tensor) -> Diagnostics {
        Diagnostics::of(&value(&self.net.critic, x, action), mc, &self.net.actor.forward(x))
    }

    /// a^c = mu^c(x) for one pooled state.
    pub fn act_on(&self, x: &[f32]) -> Vec<f32> {
        tch::no_grad(|| {
            let x = Tensor::from_slice(x).view([1, x.len() as i64]).to_device(self.net.g.device());
            adrl_common::nets::to_vec(&policy(&self.net.actor, &x))
        })
    }
}

/// What the tests of the learners (here, ADRL's and FT-COMB's) build their cases from.
#[cfg(test)]
pub(crate) mod test_support {
    use super::*;
    use crate::replay::{Arrival, Replay};
    use adrl_common::protocol::flags;
    use rand::SeedableRng;

    pub fn spec() -> NetSpec {
        NetSpec {
            input: adrl_common::nets::NetInput::Pixels { channels: 3, side: 12 },
            conv_strides: vec![2, 2],
            conv_filters: 4,
            conv_kernel: 3,
            bottleneck: 8,
            vector_encoder: vec![],
            fc: vec![16],
            action_dim: 2,
            input_norm: false,
        }
    }

    pub fn lockstep_replay(views: usize) -> Replay {
        let mut r = Replay::new(views, adrl_common::envs::ObsShape::Pixels { side: 12 }, 1, 2, 64);
        let mut rng = rand::rngs::StdRng::seed_from_u64(4);
        for k in 0..40 {
            let frames: Vec<u8> = (0..views * 12 * 12 * 3).map(|_| rand::RngExt::random::<u8>(&mut rng)).collect();
            let f = if k % 10 == 0 { flags::FIRST } else { 0 };
            r.push(Arrival {
                frames: &frames,
                live_mask: 0b1111,
                flags: f,
                action: &[0.3, -0.2],
                reward: 1.0,
                reward_c: 0.9,
            });
        }
        r
    }

    /// Three batches of 8 lockstep steps of `views` views.
    pub fn lockstep_batches(views: usize, seed: u64) -> Vec<Batch> {
        let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
        let replay = lockstep_replay(views);
        (0..3).map(|_| replay.sample(8, None, &mut rng, Device::Cpu).unwrap()).collect()
    }

    /// Sum of |grad| over the variables whose name contains `part`.
    pub fn grad_sum(net: &WorkerNet, part: &str) -> f64 {
        net.named_variables()
            .iter()
            .filter(|(n, _)| n.contains(part))
            .map(|(_, t)| if t.grad().defined() { t.grad().abs().sum(Kind::Float).double_value(&[]) } else { 0.0 })
            .sum()
    }

    /// A copy of every member's networks and targets.
    pub fn copy(of: &Workers) -> Workers {
        let mut c = Workers::new(&spec(), of.members(), Device::Cpu, 1e-3, 1e-3);
        c.net.copy_from(&of.net);
        c.target.copy_from(&of.target);
        c
    }

    /// Adam's first moments (after one step: 0.1 * the gradient) of variables named `part`.
    pub fn moments(w: &Workers, part: &str) -> Vec<f32> {
        let mut m = w.critic_opt.state("c");
        m.extend(w.actor_opt.state("a"));
        m.iter()
            .filter(|(k, _)| k.contains(".m.") && k.contains(part))
            .flat_map(|(_, t)| adrl_common::nets::to_vec(t))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::test_support::*;
    use super::*;
    use crate::replay::{Arrival, Replay};
    use adrl_common::protocol::flags;
    use rand::SeedableRng;

    #[test]
    fn a_group_update_equals_each_worker_updated_alone() {
        // Batching the workers into one update must not couple them: two workers updated
        // together end where each ends when updated as a one-member group on its own view.
        let views = 2;
        let mut together = Workers::new(&spec(), views, Device::Cpu, 1e-3, 1e-3);
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let b = lockstep_replay(views).sample(8, None, &mut rng, Device::Cpu).unwrap();
        let singles: Vec<Workers> = (0..views)
            .map(|m| {
                let mut one = Workers::new(&spec(), 1, Device::Cpu, 1e-3, 1e-3);
                one.net.load_member_params(0, &together.net.member_params(m)).unwrap();
                one.target.load_member_params(0, &together.target.member_params(m)).unwrap();
                one
            })
            .collect();
        together.update(&GroupBatch::of_views(&b, &b.reward), 0.99, 0.01, None);
        for (m, mut one) in singles.into_iter().enumerate() {
            one.update(&GroupBatch::of_views(&b, &b.reward).member(m), 0.99, 0.01, None);
            let (a, b) = (together.net.member_params(m), one.net.member_params(0));
            let diff = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
            assert!(diff < 1e-5, "worker {m} differs by {diff} when updated in a group");
        }
    }

    #[test]
    fn spreading_the_members_over_threads_computes_the_batched_update() {
        // `net.learner_parallelism = "members"`: the same networks, targets and Adam
        // moments after a few updates (one worker left out of one of them) as the batched
        // update on one thread, with the members split evenly and unevenly.
        let views = 3;
        let batches = lockstep_batches(views, 11);
        let train = |threads: usize| {
            tch::manual_seed(5);
            let mut w = Workers::new(&spec(), views, Device::Cpu, 1e-3, 1e-3).with_member_threads(threads);
            let mut losses = Vec::new();
            for (i, b) in batches.iter().enumerate() {
                let active = [true, i != 1, true];
                losses.extend(w.update(&GroupBatch::of_views(b, &b.reward), 0.99, 0.01, Some(&active)));
            }
            (w, losses)
        };
        let (serial, serial_losses) = train(1);
        assert_eq!(serial.member_threads, 1);
        for threads in [2, 3] {
            let (spread, losses) = train(threads);
            assert_eq!(spread.member_threads, threads);
            for ((name, a), (_, b)) in serial.named_tensors("w").iter().zip(spread.named_tensors("w")) {
                let diff = (a - &b).abs().max().double_value(&[]);
                assert!(diff < 1e-6, "{name} differs by {diff} with the members on {threads} threads");
            }
            for (a, b) in serial_losses.iter().zip(&losses) {
                assert!((a.critic - b.critic).abs() < 1e-6 && (a.actor - b.actor).abs() < 1e-6, "{a:?} / {b:?}");
            }
        }
    }

    #[test]
    fn the_actor_beside_the_critic_computes_both_losses_on_the_parameters_before_the_step() {
        // `ddpg.actor_beside_critic`: the same networks, targets and Adam moments after a
        // few updates as the plain update reordered by hand (the actor's loss and backward
        // before the critic's step), and not those of the plain update: the staleness is
        // the one difference.
        for members in [1, 2] {
            let batches = lockstep_batches(members, 13);
            let beside = Workers::new(&spec(), members, Device::Cpu, 1e-3, 1e-3).with_pre_tanh_penalty(1e-3);
            let (mut by_hand, mut plain) = (copy(&beside), copy(&beside));
            by_hand.pre_tanh_penalty = 1e-3;
            plain.pre_tanh_penalty = 1e-3;
            let mut beside = beside.with_actor_beside_critic(true);
            for b in &batches {
                let gb = GroupBatch::of_views(b, &b.reward);
                let l = beside.update(&gb, 0.99, 0.01, None);
                by_hand.critic_opt.zero_grad();
                by_hand.actor_opt.zero_grad();
                let e = by_hand.encode(&gb);
                let lc = by_hand.critic_losses(&gb, &e, 0.99);
                lc.sum(Kind::Float).backward();
                let la = by_hand.actor_losses(&gb, &e);
                la.sum(Kind::Float).backward();
                by_hand.critic_opt.step();
                by_hand.actor_opt.step();
                by_hand.soft_update(0.01);
                for (got, want) in l.iter().zip(losses_of(&lc, &la)) {
                    assert!((got.critic - want.critic).abs() < 1e-6 && (got.actor - want.actor).abs() < 1e-6);
                }
                plain.update(&gb, 0.99, 0.01, None);
            }
            let max_diff = |other: &Workers| {
                beside
                    .named_tensors("w")
                    .iter()
                    .zip(other.named_tensors("w"))
                    .map(|((_, a), (_, b))| (a - &b).abs().max().double_value(&[]))
                    .fold(0f64, f64::max)
            };
            assert!(max_diff(&by_hand) < 1e-6, "{members} members: {} from the reordered update", max_diff(&by_hand));
            assert!(max_diff(&plain) > 1e-6, "{members} members: the actor must follow the critic before its step");
        }
    }

    #[test]
    fn the_critic_converges_to_the_discounted_return_of_a_constant_reward() {
        // Reward 1 on every step of one endless episode: whatever the state and action,
        // Q = 1 / (1 - gamma) = 10 at gamma 0.9. The actor is frozen (lr 0) so that its
        // search for the critic's maximum (DDPG's overestimation) does not enter: this
        // checks the Bellman backup, the target network and Adam alone.
        let spec = NetSpec {
            input: adrl_common::nets::NetInput::Vector { dim: 3 },
            conv_strides: vec![],
            conv_filters: 0,
            conv_kernel: 0,
            bottleneck: 0,
            vector_encoder: vec![],
            fc: vec![32, 32],
            action_dim: 2,
            input_norm: false,
        };
        let mut r = Replay::new(1, adrl_common::envs::ObsShape::Vector { dim: 3 }, 1, 2, 512);
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        for k in 0..400 {
            let t = k as f32 * 0.1;
            let state = adrl_common::envs::f32_bytes(&[t.sin(), t.cos(), (0.3 * t).sin()]);
            let a: Vec<f32> = (0..2).map(|_| rand::RngExt::random_range(&mut rng, -1.0..1.0)).collect();
            let f = if k == 0 { flags::FIRST } else { 0 };
            r.push(Arrival { frames: &state, live_mask: 1, flags: f, action: &a, reward: 1.0, reward_c: 1.0 });
        }
        let mut w = Workers::new(&spec, 1, Device::Cpu, 0.0, 1e-3);
        for _ in 0..4000 {
            let b = GroupBatch::of_own(&[r.sample(64, None, &mut rng, Device::Cpu).unwrap()]);
            w.update(&b, 0.9, 0.05, None);
        }
        let b = GroupBatch::of_own(&[r.sample(256, None, &mut rng, Device::Cpu).unwrap()]);
        let q = tch::no_grad(|| w.net.q(&w.net.features(&b.obs), &b.action)).mean(Kind::Float).double_value(&[]);
        assert!((q - 10.0).abs() < 0.5, "Q = {q}, the discounted return is 10");
    }

    #[test]
    fn intra_op_threads_are_set_for_a_scope_and_set_back() {
        let before = tch::get_num_threads();
        {
            let _threads = IntraOpThreads::set(before + 1);
            assert_eq!(tch::get_num_threads(), before + 1);
            let _unchanged = IntraOpThreads::set(0);
            assert_eq!(tch::get_num_threads(), before + 1, "0 leaves them as they are");
        }
        assert_eq!(tch::get_num_threads(), before);
    }

    #[test]
    fn the_pre_tanh_penalty_adds_lambda_times_the_mean_square_of_u_to_every_actor_loss() {
        let lambda = 0.3;
        let workers = Workers::new(&spec(), 2, Device::Cpu, 1e-3, 1e-3);
        let mut rng = rand::rngs::StdRng::seed_from_u64(8);
        let b = lockstep_replay(2).sample(8, None, &mut rng, Device::Cpu).unwrap();
        let gb = GroupBatch::of_views(&b, &b.reward);
        let e = workers.encode(&gb);
        let plain = adrl_common::nets::to_vec(&workers.actor_losses(&gb, &e));
        let penalised = adrl_common::nets::to_vec(&actor_losses(&workers.net.layers, &gb, &e, lambda));
        let u = workers.net.layers.actor.forward(&e.detached);
        for m in 0..2 {
            let term = lambda * u.get(m).square().mean(Kind::Float).double_value(&[]);
            let added = (penalised[m as usize] - plain[m as usize]) as f64;
            assert!((added - term).abs() < 1e-5, "worker {m}: added {added}, lambda mean u^2 = {term}");
        }
        let global = GlobalLearner::new(&spec(), 2 * spec().feature_dim(), 2, 0.1, Device::Cpu, (1e-3, 1e-3));
        let x = crate::algorithms::ft_comb::concat(&workers.net, &views_of(&b.obs), &b.live).detach();
        let (c, a) = (&global.net.critic, &global.net.actor);
        let added =
            (deterministic_actor_loss(c, a, &x, lambda) - deterministic_actor_loss(c, a, &x, 0.0)).double_value(&[]);
        let term = lambda * a.forward(&x).square().mean(Kind::Float).double_value(&[]);
        assert!((added - term).abs() < 1e-5, "mu^c: added {added}, lambda mean u^2 = {term}");
    }

    #[test]
    fn an_actor_loss_trains_the_actor_as_before_and_gives_its_critic_no_gradient() {
        let mut workers = Workers::new(&spec(), 2, Device::Cpu, 1e-3, 1e-3);
        let mut rng = rand::rngs::StdRng::seed_from_u64(10);
        let b = lockstep_replay(2).sample(8, None, &mut rng, Device::Cpu).unwrap();
        let gb = GroupBatch::of_views(&b, &b.reward);
        let e = workers.encode(&gb);
        let actor_grads = |w: &Workers| -> Vec<Vec<f32>> {
            w.net.layers.actor.variables().iter().map(|v| adrl_common::nets::to_vec(&v.grad())).collect()
        };
        // The loss as it was written before the critic was frozen, for the reference.
        let pre = workers.net.layers.actor.forward(&e.detached);
        (-masked_means(&workers.net.q(&e.detached, &pre.tanh()), &gb.live)).sum(Kind::Float).backward();
        let reference = actor_grads(&workers);
        assert!(grad_sum(&workers.net, "critic/q.") > 0.0, "the unfrozen pass reaches the critic");
        workers.critic_opt.zero_grad();
        workers.actor_opt.zero_grad();
        workers.actor_losses(&gb, &e).sum(Kind::Float).backward();
        assert_eq!(actor_grads(&workers), reference, "the actor's gradient is unchanged");
        assert_eq!(grad_sum(&workers.net, "critic/q."), 0.0, "the critic's weight gradients were computed");
        assert!(
            workers.net.layers.critic.variables().iter().all(|v| v.requires_grad()),
            "the critic trains again after the actor's pass"
        );
        // mu^c's loss alike.
        let global = GlobalLearner::new(&spec(), spec().feature_dim(), 2, 0.1, Device::Cpu, (1e-3, 1e-3));
        global.actor_loss(&e.detached.get(0)).backward();
        let critic_grad: f64 = global.net.critic.variables().iter().map(|v| v.grad().defined() as u8 as f64).sum();
        assert_eq!(critic_grad, 0.0, "Q^c got a gradient from mu^c's loss");
        assert!(global.net.actor.variables().iter().all(|v| v.grad().defined()), "mu^c got no gradient");
    }

    /// The reason for the penalty: past |u| ~ 9, tanh'(u) is 0 in f32, so a saturated actor
    /// gets no gradient from its critic and stays at the bounds for good (here: exactly);
    /// the penalty's gradient brings it back towards the interior.
    #[test]
    fn the_pre_tanh_penalty_brings_a_saturated_actor_back_from_the_bounds() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        let b = GroupBatch::of_own(&[lockstep_replay(1).sample(16, None, &mut rng, Device::Cpu).unwrap()]);
        let mut saturated = Workers::new(&spec(), 1, Device::Cpu, 1e-2, 0.0);
        tch::no_grad(|| {
            // The output layer's bias deep in both bounds, as a long-trained saturated actor.
            for (name, t) in saturated.net.named_variables() {
                if name.starts_with("actor/") && name.ends_with("out.bias") {
                    t.shallow_clone().copy_(&Tensor::from_slice(&[20f32, -20.0]).view([1, 1, 2]));
                }
            }
        });
        let mean_u = |w: &Workers| {
            tch::no_grad(|| {
                w.net.layers.actor.forward(&w.net.features(&b.obs)).abs().mean(Kind::Float).double_value(&[])
            })
        };
        let start = mean_u(&saturated);
        let mut penalised = Workers::new(&spec(), 1, Device::Cpu, 1e-2, 0.0).with_pre_tanh_penalty(1e-2);
        penalised.net.copy_from(&saturated.net);
        penalised.target.copy_from(&saturated.target);
        for _ in 0..200 {
            saturated.update(&b, 0.9, 0.0, None);
            penalised.update(&b, 0.9, 0.0, None);
        }
        let (plain, pulled) = (mean_u(&saturated), mean_u(&penalised));
        assert!(start > 5.0, "the scaled actor starts saturated: mean |u| = {start}");
        assert!(plain > 0.99 * start, "without the penalty a dead tanh stays: mean |u| {start} -> {plain}");
        assert!(pulled < 0.5 * start, "mean |u|: {start} -> {pulled} penalised");
    }

    #[test]
    fn diagnostics_count_a_component_past_the_dead_tanh_as_saturated_and_dead() {
        let u = Tensor::from_slice(&[0.0f32, 3.0, -10.0, 9.0]);
        let q = Tensor::from_slice(&[1.0f32]);
        let d = Diagnostics::of(&q, &q, &u);
        assert_eq!((d.saturated, d.dead), (0.75, 0.25), "{d:?}");
        // The threshold is where the gradient really vanishes.
        let at = |x: f32| {
            let v = Tensor::from_slice(&[x]).set_requires_grad(true);
            v.tanh().sum(Kind::Float).backward();
            v.grad().double_value(&[0])
        };
        assert!(at(9.0) > 0.0 && at(DEAD_TANH as f32) == 0.0, "{} {}", at(9.0), at(DEAD_TANH as f32));
    }

    #[test]
    fn worker_ddpg_update_reduces_the_critic_loss_on_a_fixed_batch() {
        let mut w = Workers::new(&spec(), 1, Device::Cpu, 1e-3, 1e-3);
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let b = GroupBatch::of_own(&[lockstep_replay(1).sample(16, None, &mut rng, Device::Cpu).unwrap()]);
        let first = w.update(&b, 0.9, 0.0, None)[0].critic;
        let mut last = first;
        for _ in 0..60 {
            last = w.update(&b, 0.9, 0.0, None)[0].critic;
        }
        assert!(last < first * 0.5, "{first} -> {last}");
    }
}
