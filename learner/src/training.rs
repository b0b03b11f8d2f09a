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

use crate::attention::{attention_weights, pooled_state};
use crate::replay::Batch;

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
        Workers { net, target, critic_opt, actor_opt, member_threads: 1, pre_tanh_penalty: 0.0 }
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
        if self.member_threads > 1 {
            return self.update_member_groups(b, gamma, tau, weight);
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
        let (n, groups) = (self.members(), self.member_threads);
        let (critic_step, actor_step) = (self.critic_opt.slices_for_next_step(), self.actor_opt.slices_for_next_step());
        let jobs: Vec<MemberGroupUpdate> = (0..groups)
            .map(|g| {
                let (first, end) = (g * n / groups, (g + 1) * n / groups);
                MemberGroupUpdate {
                    net: self.net.member_slice(first, end - first, true),
                    target: self.target.member_slice(first, end - first, false),
                    batch: b.members(first, end - first),
                    weight: weight.as_ref().map(|w| w.narrow(0, first as i64, (end - first) as i64)),
                    pre_tanh_penalty: self.pre_tanh_penalty,
                }
            })
            .collect();
        let outer_threads = tch::get_num_threads();
        let run = move |job: MemberGroupUpdate| {
            tch::set_num_threads(1);
            job.run(gamma, tau, critic_step, actor_step)
        };
        let results: Vec<(Tensor, Tensor)> = std::thread::scope(|scope| {
            let mut jobs = jobs;
            let own = jobs.remove(0);
            let others: Vec<_> = jobs
                .into_iter()
                .map(|job| {
                    scope.spawn(move || {
                        adrl_common::nets::flush_denormals();
                        run(job)
                    })
                })
                .collect();
            let mut out = vec![run(own)];
            out.extend(others.into_iter().map(|h| h.join().unwrap_or_else(|p| std::panic::resume_unwind(p))));
            out
        });
        tch::set_num_threads(outer_threads);
        let (lc, la): (Vec<Tensor>, Vec<Tensor>) = results.into_iter().unzip();
        losses_of(&Tensor::cat(&lc, 0), &Tensor::cat(&la, 0))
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

    /// Networks, targets and both Adam states under `prefix` (checkpoints).
    pub fn named_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        checkpoint_names(
            prefix,
            self.net.named_variables(),
            self.target.named_variables(),
            [&self.critic_opt, &self.actor_opt],
        )
    }

    pub fn load_named(&mut self, prefix: &str, saved: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        crate::algorithms::copy_saved(self.named_tensors(prefix), saved)?;
        load_optimisers(prefix, [&mut self.critic_opt, &mut self.actor_opt], saved)
    }
}

/// `Workers::encode` on any layers (all members, or a `MemberSlice`'s).
fn encode(net: &WorkerLayers, target: &WorkerLayers, b: &GroupBatch) -> Encoded {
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
fn critic_losses_to(net: &WorkerLayers, b: &GroupBatch, e: &Encoded, qn: &Tensor, gamma: f64) -> Tensor {
    let q = net.q(&e.z, &b.action);
    let y: Tensor = tch::no_grad(|| &b.reward + (1.0 - &b.terminated) * qn * gamma);
    masked_means(&(q - y).square(), &b.both_live)
}

/// What the target workers make of s' (no gradient): their actors' hidden layers h'^(w) on
/// z', and Q'^(w)(z', mu'^(w)(z')) [N, B, 1]. The workers' TD targets and eq:pool at s'
/// (the global critic's target) both need them: computed once per joint update.
struct NextView {
    hidden: Tensor,
    q: Tensor,
}

impl NextView {
    fn of(target: &WorkerLayers, z_next: &Tensor) -> NextView {
        tch::no_grad(|| {
            let hidden = target.actor.hidden(z_next);
            let q = target.q(z_next, &target.actor.head(&hidden).tanh());
            NextView { hidden, q }
        })
    }
}

/// `Workers::actor_losses` on any layers.
fn actor_losses(net: &WorkerLayers, b: &GroupBatch, e: &Encoded, pre_tanh_penalty: f64) -> Tensor {
    let pre = net.actor.forward(&e.detached);
    let q = net.q(&e.detached, &pre.tanh());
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
fn deterministic_actor_loss(critic: &Mlp, actor: &Mlp, x: &Tensor, pre_tanh_penalty: f64) -> Tensor {
    let pre = actor.forward(x);
    let loss = -value(critic, x, &pre.tanh()).mean(Kind::Float);
    if pre_tanh_penalty > 0.0 { loss + pre_tanh_term(&pre, pre_tanh_penalty).mean(Kind::Float) } else { loss }
}

/// The sum of per-member losses [N], each weighted where `weight` [N] is given.
fn weighted_sum(losses: &Tensor, weight: Option<&Tensor>) -> Tensor {
    match weight {
        Some(w) => (losses * w).sum(Kind::Float),
        None => losses.sum(Kind::Float),
    }
}

/// One group's share of `Workers::update_member_groups`: owned views of its members'
/// parameters and batch, so that it can run on a thread of its own.
struct MemberGroupUpdate {
    net: MemberSlice,
    target: MemberSlice,
    batch: GroupBatch,
    weight: Option<Tensor>,
    pre_tanh_penalty: f64,
}

impl MemberGroupUpdate {
    /// `Workers::update`'s steps on this group: critic loss, its Adam step, actor loss on
    /// the stepped critic, its Adam step, target update. Returns the losses ([k], [k]).
    fn run(self, gamma: f64, tau: f64, critic_step: AdamSlices, actor_step: AdamSlices) -> (Tensor, Tensor) {
        let (net, target, b) = (&self.net.layers, &self.target.layers, &self.batch);
        let e = encode(net, target, b);
        let lc = critic_losses(net, target, b, &e, gamma);
        weighted_sum(&lc, self.weight.as_ref()).backward();
        // SAFETY: each group's slices are its own members' parts of the stores, disjoint from
        // every other group's; the stores' `Adam`s outlive the scope these groups run in,
        // and nothing else uses the stores until every group is done.
        unsafe { self.net.critic_vars.iter().for_each(|v| critic_step.step(v)) };
        let la = actor_losses(net, b, &e, self.pre_tanh_penalty);
        weighted_sum(&la, self.weight.as_ref()).backward();
        // SAFETY: as for the critic's step.
        unsafe { self.net.actor_vars.iter().for_each(|v| actor_step.step(v)) };
        tch::no_grad(|| {
            let pairs = self.target.critic_vars.iter().zip(&self.net.critic_vars);
            for (t, s) in pairs.chain(self.target.actor_vars.iter().zip(&self.net.actor_vars)) {
                let _ = t.shallow_clone().lerp_(s, tau);
            }
        });
        (lc.detach(), la.detach())
    }
}

/// Per-member losses [N] as numbers.
fn losses_of(critic: &Tensor, actor: &Tensor) -> Vec<Losses> {
    let (c, a) = (adrl_common::nets::to_vec(critic), adrl_common::nets::to_vec(actor));
    c.into_iter().zip(a).map(|(critic, actor)| Losses { critic: critic as f64, actor: actor as f64 }).collect()
}

/// What makes a myopic critic or a saturated actor visible in any run: on stored
/// transitions of finished episodes, the critic's mean Q(s, a) of the stored action against
/// the mean discounted return that followed, and the policy's actions on those states: the
/// share of components at the bounds (|a| > 0.99), the share past `DEAD_TANH` (no gradient
/// at all) and the mean |pre-tanh| value.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
// Archived runs before `dead` (and `pre_tanh`) existed read with those at 0.
#[serde(default)]
pub struct Diagnostics {
    #[serde(deserialize_with = "crate::records::f64_or_nan")]
    pub q: f64,
    #[serde(deserialize_with = "crate::records::f64_or_nan")]
    pub mc_return: f64,
    #[serde(deserialize_with = "crate::records::f64_or_nan")]
    pub saturated: f64,
    #[serde(deserialize_with = "crate::records::f64_or_nan")]
    pub pre_tanh: f64,
    /// Share of components with |u| > `DEAD_TANH`: an actor's critic cannot move them.
    #[serde(deserialize_with = "crate::records::f64_or_nan")]
    pub dead: f64,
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

/// How the global network sees the views.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pooling {
    /// ADRL: x_k = attention-weighted sum of the workers' features x^(w) (eq:pool); which
    /// layers x^(w) comes from, and where the global losses reach, is `GlobalStage`'s.
    Attention(GlobalStage),
    /// FT-COMB: the concatenation of all views' features (dead views: zeros); the encoders
    /// are trained by this network's critic loss.
    Concat,
}

/// The global network: actor mu^c and critic Q^c on the pooled state, and the attention
/// parameters g (one per view), which live with the critic (its loss trains them).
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
    pub fn new(spec: &NetSpec, views: usize, attention_init: f64, pooling: Pooling, device: Device) -> GlobalNet {
        let critic_vs = nn::VarStore::new(device);
        let actor_vs = nn::VarStore::new(device);
        let feat = match pooling {
            // x^(w) = the worker actor's last hidden layer (its width is the last of net.fc).
            Pooling::Attention(stage) if stage.pools_actor_hidden() => *spec.fc.last().expect("net.fc has a layer"),
            Pooling::Attention(_) => spec.feature_dim(),
            Pooling::Concat => spec.feature_dim() * views as i64,
        };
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

pub struct GlobalLearner {
    pub net: GlobalNet,
    pub target: GlobalNet,
    pub critic_opt: Adam,
    pub actor_opt: Adam,
    pub pooling: Pooling,
    /// `ddpg.pre_tanh_penalty` of the global actor's loss.
    pub pre_tanh_penalty: f64,
    /// libtorch's intra-op threads for this learner's updates (0: the caller's;
    /// `net.lockstep_update_threads`). Its updates run in the lockstep stages, while the
    /// actors wait for the next global action.
    pub update_threads: i32,
    /// `adrl.attention = "uniform"`: p = 1/N over the live views (g is multiplied by 0,
    /// so softmax(0 * f) is uniform and g gets no gradient).
    pub uniform_attention: bool,
}

/// libtorch's intra-op threads of this thread set for a scope (0: left as they are), and
/// set back when the scope ends.
struct IntraOpThreads(i32);

impl IntraOpThreads {
    fn set(threads: i32) -> IntraOpThreads {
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

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct GlobalLosses {
    pub critic: f64,
    pub actor: f64,
    pub workers: Vec<Losses>,
    /// Mean attention weight of each view over the batch.
    pub attention: Vec<f64>,
}

impl GlobalLearner {
    pub fn new(
        spec: &NetSpec,
        views: usize,
        attention_init: f64,
        pooling: Pooling,
        device: Device,
        (actor_lr, critic_lr): (f64, f64),
    ) -> GlobalLearner {
        let net = GlobalNet::new(spec, views, attention_init, pooling, device);
        let target = GlobalNet::new(spec, views, attention_init, pooling, device);
        soft_update(&target.critic_flat, &net.critic_flat, 1.0);
        soft_update(&target.actor_flat, &net.actor_flat, 1.0);
        let critic_opt = Adam::new(&net.critic_flat, sorted_variables(&net.critic_vs, ""), critic_lr);
        let actor_opt = Adam::new(&net.actor_flat, sorted_variables(&net.actor_vs, ""), actor_lr);
        GlobalLearner {
            net,
            target,
            critic_opt,
            actor_opt,
            pooling,
            pre_tanh_penalty: 0.0,
            update_threads: 0,
            uniform_attention: false,
        }
    }

    /// p = 1/N instead of eq:pool's learnt weights (`uniform_attention`).
    pub fn with_uniform_attention(mut self, uniform: bool) -> GlobalLearner {
        self.uniform_attention = uniform;
        self
    }

    /// g of eq:pool as the pooling uses it (the network's, or with `target` the target
    /// network's): zeros under uniform attention.
    fn attention_g(&self) -> Tensor {
        self.as_pooled(&self.net.g)
    }

    fn as_pooled(&self, g: &Tensor) -> Tensor {
        if self.uniform_attention { g.zeros_like() } else { g.shallow_clone() }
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
        crate::algorithms::copy_saved(self.named_tensors(prefix), saved)?;
        load_optimisers(prefix, [&mut self.critic_opt, &mut self.actor_opt], saved)
    }

    /// The routing of ADRL's global stage (None for FT-COMB).
    fn stage(&self) -> Option<GlobalStage> {
        match self.pooling {
            Pooling::Attention(stage) => Some(stage),
            Pooling::Concat => None,
        }
    }

    /// eq:pool over the workers' encoder outputs z [N, B, F] (detached): x_k = sum_w
    /// p^(w) x^(w) with p = softmax(g_w f_w) over the views `live` ([B, N]) marks, f_w =
    /// Q^(w)(z, a^(w)) (eq:critic) with a^(w) detached. Paper routing: x^(w) = the actors'
    /// hidden FC layers on z; encoder routing: x^(w) = z. With `grad`, x^(w) and f_w keep
    /// their gradients to the workers' FC layers; the encoders never get one here.
    /// Returns (x_k [B, D], p [B, N]).
    pub fn pool(
        net: &WorkerNet,
        z: &Tensor,
        live: &Tensor,
        g: &Tensor,
        stage: GlobalStage,
        grad: bool,
    ) -> (Tensor, Tensor) {
        let run = || {
            let h = net.layers.actor.hidden(z);
            let a = net.layers.actor.head(&h).tanh().detach();
            let f = net.q(z, &a);
            let x = if stage.pools_actor_hidden() { h } else { z.shallow_clone() };
            (x, f)
        };
        let (x, f) = if grad { run() } else { tch::no_grad(run) };
        Self::pool_of(&x, &f, live, g)
    }

    /// eq:pool on the workers' x^(w) [N, B, D] and f_w [N, B, 1]: (x_k [B, D], p [B, N]).
    fn pool_of(x: &Tensor, f: &Tensor, live: &Tensor, g: &Tensor) -> (Tensor, Tensor) {
        let p = attention_weights(g, &f.squeeze_dim(2).transpose(0, 1), live);
        (pooled_state(&p, &x.transpose(0, 1)), p)
    }

    /// mu^c's input in the global actor loss: x_k detached, so that the loss trains mu^c
    /// only (the paper's policy gradient with respect to theta^{mu^c}); under
    /// `PaperActorThroughX` x_k recomputed with its gradient to the workers' actor FC layers.
    fn actor_input(workers: &Workers, e: &Encoded, b: &Batch, g: &Tensor, stage: GlobalStage, x: &Tensor) -> Tensor {
        match stage {
            GlobalStage::PaperActorThroughX => Self::pool(&workers.net, &e.detached, &b.live, g, stage, true).0,
            GlobalStage::Paper | GlobalStage::Encoder => x.detach(),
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
    pub fn update(&mut self, workers: &mut Workers, b: &Batch, gamma: f64, tau: f64) -> GlobalLosses {
        let _threads = IntraOpThreads::set(self.update_threads);
        let stage = self.stage().expect("the joint update pools with attention");
        let views = workers.members();
        let worker_reward = if stage.pools_actor_hidden() { &b.reward_c } else { &b.reward };
        let gb = GroupBatch::of_views(b, worker_reward);
        workers.observe_inputs(&gb.obs, None);
        workers.critic_opt.zero_grad();
        workers.actor_opt.zero_grad();
        self.critic_opt.zero_grad();
        self.actor_opt.zero_grad();
        let e = workers.encode(&gb);
        let next = NextView::of(&workers.target.layers, &e.z_next);

        // Phase 1: critics.
        let lc = critic_losses_to(&workers.net.layers, &gb, &e, &next.q, gamma);
        let g = self.attention_g();
        let (x, p) = Self::pool(&workers.net, &e.detached, &b.live, &g, stage, true);
        let qc = value(&self.net.critic, &x, &b.action);
        let y: Tensor = tch::no_grad(|| {
            let xn_w = if stage.pools_actor_hidden() { &next.hidden } else { &e.z_next };
            let (xn, _) = Self::pool_of(xn_w, &next.q, &b.next_live, &self.as_pooled(&self.target.g));
            let an = policy(&self.target.actor, &xn);
            &b.reward_c + (1.0 - &b.terminated) * value(&self.target.critic, &xn, &an) * gamma
        });
        let lgc = (qc - y).square().mean(Kind::Float);
        (lc.sum(Kind::Float) + &lgc).backward();
        workers.critic_opt.step();
        self.critic_opt.step();

        // Phase 2: actors. The workers' actor gradients of phase 1 stay and add up.
        let la = workers.actor_losses(&gb, &e);
        let xa = Self::actor_input(workers, &e, b, &g, stage, &x);
        let lga = deterministic_actor_loss(&self.net.critic, &self.net.actor, &xa, self.pre_tanh_penalty);
        (la.sum(Kind::Float) + &lga).backward();
        workers.actor_opt.step();
        workers.soft_update(tau);
        self.actor_opt.step();
        soft_update(&self.target.critic_flat, &self.net.critic_flat, tau);
        soft_update(&self.target.actor_flat, &self.net.actor_flat, tau);
        let attention = adrl_common::nets::to_vec(&p.mean_dim(0, false, Kind::Float));
        GlobalLosses {
            critic: lgc.double_value(&[]),
            actor: lga.double_value(&[]),
            workers: losses_of(&lc, &la),
            attention: attention.into_iter().take(views).map(f64::from).collect(),
        }
    }

    /// `Diagnostics` of the global network (ADRL's pooled state, FT-COMB's concatenation).
    pub fn diagnose(&self, workers: &Workers, b: &Batch, mc: &Tensor) -> Diagnostics {
        tch::no_grad(|| {
            let x = match self.stage() {
                Some(stage) => {
                    let z = workers.net.features(&views_of(&b.obs));
                    Self::pool(&workers.net, &z, &b.live, &self.attention_g(), stage, false).0
                }
                None => Self::concat(&workers.net, &views_of(&b.obs), &b.live),
            };
            Diagnostics::of(&value(&self.net.critic, &x, &b.action), mc, &self.net.actor.forward(&x))
        })
    }

    /// FT-COMB's state: the views' features side by side ([B, N * F]), zeros for dead
    /// views (`live` [B, N]). The features keep their gradient: this network's critic loss
    /// trains the encoders. `obs`: [N, B, ...].
    pub fn concat(net: &WorkerNet, obs: &[Tensor], live: &Tensor) -> Tensor {
        let z = net.features(obs);
        let mask = live.transpose(0, 1).unsqueeze(2).to_kind(Kind::Float);
        let b = z.size()[1];
        (z * mask).transpose(0, 1).reshape([b, -1])
    }

    /// FT-COMB: one DDPG update of the network on the concatenated features; the critic
    /// loss trains Q, and through the features every view's encoder.
    pub fn update_concat(&mut self, workers: &mut Workers, b: &Batch, gamma: f64, tau: f64) -> Losses {
        let _threads = IntraOpThreads::set(self.update_threads);
        workers.observe_inputs(&views_of(&b.obs), None);
        workers.critic_opt.zero_grad();
        self.critic_opt.zero_grad();
        let x = Self::concat(&workers.net, &views_of(&b.obs), &b.live);
        let q = value(&self.net.critic, &x, &b.action);
        let y: Tensor = tch::no_grad(|| {
            let xn = Self::concat(&workers.target, &views_of(&b.next_obs), &b.next_live);
            let an = policy(&self.target.actor, &xn);
            &b.reward + (1.0 - &b.terminated) * value(&self.target.critic, &xn, &an) * gamma
        });
        let lc = (q - y).square().mean(Kind::Float);
        lc.backward();
        // Only the encoders have gradients in the workers' critic store (their own Q heads
        // are unused and never move: their gradients, hence Adam's moments, stay zero).
        workers.critic_opt.step();
        self.critic_opt.step();
        self.actor_opt.zero_grad();
        let xd = x.detach();
        let la = deterministic_actor_loss(&self.net.critic, &self.net.actor, &xd, self.pre_tanh_penalty);
        la.backward();
        self.actor_opt.step();
        soft_update(&workers.target.critic_flat, &workers.net.critic_flat, tau);
        soft_update(&self.target.critic_flat, &self.net.critic_flat, tau);
        soft_update(&self.target.actor_flat, &self.net.actor_flat, tau);
        Losses { critic: lc.double_value(&[]), actor: la.double_value(&[]) }
    }

    /// The global action for one lockstep step from the actors' reports. Attention:
    /// p = softmax(g_w f_w) over live views (eq:pool), x_k = sum p x^(w), a^c = mu^c(x_k).
    /// Concat (FT-COMB): a = mu([x^(1) .. x^(N)]), p = 1/N for the record.
    pub fn act(&self, features: &[Vec<f32>], f: &[f64], live: &[bool]) -> (Vec<f32>, Vec<f64>) {
        let dim = features.iter().find(|x| !x.is_empty()).map(|x| x.len()).unwrap_or(0);
        let (xk, p) = match self.pooling {
            Pooling::Attention(_) => {
                let g = if self.uniform_attention { vec![0.0; f.len()] } else { self.net.g_values() };
                let p = crate::attention::attention_weights_plain(&g, f, live);
                let mut xk = vec![0f32; dim];
                for (w, x) in features.iter().enumerate() {
                    if live[w] && x.len() == dim {
                        for (acc, v) in xk.iter_mut().zip(x) {
                            *acc += p[w] as f32 * v;
                        }
                    }
                }
                (xk, p)
            }
            Pooling::Concat => {
                let mut xk = vec![0f32; dim * features.len()];
                for (w, x) in features.iter().enumerate() {
                    if live[w] && x.len() == dim {
                        xk[w * dim..(w + 1) * dim].copy_from_slice(x);
                    }
                }
                (xk, vec![1.0 / features.len().max(1) as f64; features.len()])
            }
        };
        let dim = xk.len();
        let a = tch::no_grad(|| {
            let x = Tensor::from_slice(&xk).view([1, dim as i64]).to_device(self.net.g.device());
            adrl_common::nets::to_vec(&policy(&self.net.actor, &x))
        });
        (a, p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::{Arrival, Replay};
    use adrl_common::protocol::flags;
    use rand::SeedableRng;

    fn spec() -> NetSpec {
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

    fn lockstep_replay(views: usize) -> Replay {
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

    /// Sum of |grad| over the variables whose name contains `part`.
    fn grad_sum(net: &WorkerNet, part: &str) -> f64 {
        net.named_variables()
            .iter()
            .filter(|(n, _)| n.contains(part))
            .map(|(_, t)| if t.grad().defined() { t.grad().abs().sum(Kind::Float).double_value(&[]) } else { 0.0 })
            .sum()
    }

    #[test]
    fn the_global_losses_never_reach_the_encoders_and_reach_the_workers_fc_layers_as_routed() {
        for stage in [GlobalStage::Paper, GlobalStage::PaperActorThroughX, GlobalStage::Encoder] {
            let views = 3;
            let workers = Workers::new(&spec(), views, Device::Cpu, 1e-3, 1e-3);
            let global = GlobalLearner::new(&spec(), views, 0.1, Pooling::Attention(stage), Device::Cpu, (1e-3, 1e-3));
            let mut rng = rand::rngs::StdRng::seed_from_u64(5);
            let b = lockstep_replay(views).sample(8, None, &mut rng, Device::Cpu).unwrap();
            // The encoders' output as the joint update gets it: detached.
            let z = workers.net.features(&views_of(&b.obs)).detach();
            let (x, _) = GlobalLearner::pool(&workers.net, &z, &b.live, &global.net.g, stage, true);
            let critic = value(&global.net.critic, &x, &b.action).mean(Kind::Float);
            let actor = value(&global.net.critic, &x, &policy(&global.net.actor, &x)).mean(Kind::Float);
            (critic + actor).backward();
            assert_eq!(grad_sum(&workers.net, "enc."), 0.0, "{stage:?}: an encoder got a global gradient");
            assert!(grad_sum(&workers.net, "critic/q.") > 0.0, "{stage:?}: f_w must carry the gradient to Q^(w)'s FC");
            let actor_fc = grad_sum(&workers.net, "actor/mu.");
            if stage.pools_actor_hidden() {
                assert!(actor_fc > 0.0, "{stage:?}: x^(w) must carry the gradient to mu^(w)'s FC");
            } else {
                assert_eq!(actor_fc, 0.0, "x^(w) is the detached encoder output");
            }
            assert!(global.net.g.grad().abs().sum(Kind::Float).double_value(&[]) > 0.0, "g must be trained");
        }
    }

    #[test]
    fn uniform_attention_weighs_every_live_view_alike_and_leaves_g_alone() {
        let views = 3;
        let mut workers = Workers::new(&spec(), views, Device::Cpu, 1e-3, 1e-3);
        let mut global =
            GlobalLearner::new(&spec(), views, 0.1, Pooling::Attention(GlobalStage::Paper), Device::Cpu, (1e-3, 1e-3))
                .with_uniform_attention(true);
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let b = lockstep_replay(views).sample(8, None, &mut rng, Device::Cpu).unwrap();
        let g_before = global.net.g_values();
        let losses = global.update(&mut workers, &b, 0.99, 0.01);
        for p in &losses.attention {
            assert!((p - 1.0 / 3.0).abs() < 1e-6, "uniform over the live views: {:?}", losses.attention);
        }
        assert_eq!(global.net.g_values(), g_before, "g is not trained under uniform attention");
        // Neither g of the network nor of its target enters the update: two learners that
        // differ only in g compute the same losses.
        let twin = |g: f64| {
            tch::manual_seed(11);
            let mut w = Workers::new(&spec(), views, Device::Cpu, 1e-3, 1e-3);
            let mut l = GlobalLearner::new(
                &spec(),
                views,
                g,
                Pooling::Attention(GlobalStage::Paper),
                Device::Cpu,
                (1e-3, 1e-3),
            )
            .with_uniform_attention(true);
            let _ = tch::no_grad(|| l.target.g.fill_(-g));
            l.update(&mut w, &b, 0.99, 0.01).critic
        };
        assert_eq!(twin(0.1), twin(3.0));
        let features = vec![vec![1.0f32; 16]; views];
        let (_, p) = global.act(&features, &[5.0, -3.0, 0.5], &[true, false, true]);
        assert_eq!(p, vec![0.5, 0.0, 0.5], "the acting path: 1/N over the live views only");
    }

    /// A copy of every member's networks and targets.
    fn copy(of: &Workers) -> Workers {
        let mut c = Workers::new(&spec(), of.members(), Device::Cpu, 1e-3, 1e-3);
        c.net.copy_from(&of.net);
        c.target.copy_from(&of.target);
        c
    }

    /// Adam's first moments (after one step: 0.1 * the gradient) of variables named `part`.
    fn moments(w: &Workers, part: &str) -> Vec<f32> {
        let mut m = w.critic_opt.state("c");
        m.extend(w.actor_opt.state("a"));
        m.iter()
            .filter(|(k, _)| k.contains(".m.") && k.contains(part))
            .flat_map(|(_, t)| adrl_common::nets::to_vec(t))
            .collect()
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
            let mut g = GlobalLearner::new(&spec(), views, 0.1, Pooling::Attention(stage), Device::Cpu, (1e-3, 1e-3));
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
    fn the_global_actor_loss_trains_mu_c_alone_except_under_the_through_x_routing() {
        for stage in [GlobalStage::Paper, GlobalStage::PaperActorThroughX, GlobalStage::Encoder] {
            let views = 2;
            let workers = Workers::new(&spec(), views, Device::Cpu, 1e-3, 1e-3);
            let global = GlobalLearner::new(&spec(), views, 0.1, Pooling::Attention(stage), Device::Cpu, (1e-3, 1e-3));
            let mut rng = rand::rngs::StdRng::seed_from_u64(7);
            let b = lockstep_replay(views).sample(8, None, &mut rng, Device::Cpu).unwrap();
            let e = workers.encode(&GroupBatch::of_views(&b, &b.reward_c));
            let (x, _) = GlobalLearner::pool(&workers.net, &e.detached, &b.live, &global.net.g, stage, true);
            let xa = GlobalLearner::actor_input(&workers, &e, &b, &global.net.g, stage, &x);
            deterministic_actor_loss(&global.net.critic, &global.net.actor, &xa, 0.0).backward();
            let actor_fc = grad_sum(&workers.net, "actor/mu.");
            let mu_c: f64 = sorted_variables(&global.net.actor_vs, "")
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
        let mut rng = rand::rngs::StdRng::seed_from_u64(11);
        let replay = lockstep_replay(views);
        let batches: Vec<Batch> = (0..3).map(|_| replay.sample(8, None, &mut rng, Device::Cpu).unwrap()).collect();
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
    fn ft_comb_concatenates_every_views_features_and_trains_the_encoders() {
        let views = 3;
        let mut workers = Workers::new(&spec(), views, Device::Cpu, 1e-3, 1e-3);
        let mut ft = GlobalLearner::new(&spec(), views, 0.0, Pooling::Concat, Device::Cpu, (1e-3, 1e-3));
        let mut rng = rand::rngs::StdRng::seed_from_u64(8);
        let b = lockstep_replay(views).sample(8, None, &mut rng, Device::Cpu).unwrap();
        let obs = views_of(&b.obs);
        let x = GlobalLearner::concat(&workers.net, &obs, &b.live);
        let f = spec().feature_dim();
        assert_eq!(x.size(), vec![8, views as i64 * f]);
        // View 1's block is worker 1's features of view 1.
        let own = workers.net.features(&obs).get(1);
        assert!((x.narrow(1, f, f) - own).abs().max().double_value(&[]) < 1e-6);
        // A dead view contributes zeros.
        let dead = b.live.copy();
        let _ = dead.select(1, 2).fill_(0);
        let xd = GlobalLearner::concat(&workers.net, &obs, &dead);
        assert_eq!(xd.narrow(1, 2 * f, f).abs().sum(Kind::Float).double_value(&[]), 0.0);
        // The acting path gives the same layout: features side by side.
        let feats: Vec<Vec<f32>> = (0..views).map(|v| vec![0.1 * v as f32; f as usize]).collect();
        let (a, p) = ft.act(&feats, &[0.0; 3], &[true; 3]);
        assert_eq!((a.len(), p.len()), (2, 3));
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
        ft.update_concat(&mut workers, &b, 0.99, 0.01);
        assert_ne!(enc_before, enc(&workers), "FT-COMB's critic loss must train the encoders");
        assert_eq!(heads_before, heads(&workers), "the workers' own Q heads are not FT-COMB's and must not move");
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
        let global = GlobalLearner::new(&spec(), 2, 0.1, Pooling::Concat, Device::Cpu, (1e-3, 1e-3));
        let x = GlobalLearner::concat(&workers.net, &views_of(&b.obs), &b.live).detach();
        let (c, a) = (&global.net.critic, &global.net.actor);
        let added =
            (deterministic_actor_loss(c, a, &x, lambda) - deterministic_actor_loss(c, a, &x, 0.0)).double_value(&[]);
        let term = lambda * a.forward(&x).square().mean(Kind::Float).double_value(&[]);
        assert!((added - term).abs() < 1e-5, "mu^c: added {added}, lambda mean u^2 = {term}");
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
