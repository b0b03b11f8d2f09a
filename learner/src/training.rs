//! DDPG for the workers and the global network, and the joint update of the global stage.
//!
//! Workers' stage: each worker w trains on its own view's replay (critic trains encoder + Q,
//! actor trains mu on detached features). Global stage: one mini-batch of lockstep steps
//! trains, in one backward pass per loss kind,
//! - every worker's critic and actor on its own view (so only its own loss reaches its
//!   conv layers: the global path sees detached features x^(w)), and
//! - the global critic Q^c on x_k (eq:pool) with the modified reward r^c (eq:r_c); its
//!   gradient also reaches the attention parameters g and, through f_w (eq:critic), the
//!   workers' critic FC layers;
//! - the global actor mu^c on detached x_k.

use std::collections::HashMap;

use adrl_common::config::GlobalStage;
use adrl_common::nets::{
    Adam, Mlp, NetSpec, WorkerNet, flatten_variables, policy, soft_update, sorted_variables, value,
};
use tch::{Device, Kind, Tensor, nn};

use crate::attention::{attention_weights, pooled_state};
use crate::replay::Batch;

pub struct WorkerLearner {
    pub net: WorkerNet,
    pub target: WorkerNet,
    pub critic_opt: Adam,
    pub actor_opt: Adam,
}

#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Losses {
    pub critic: f64,
    pub actor: f64,
}

impl WorkerLearner {
    pub fn new(spec: &NetSpec, device: Device, actor_lr: f64, critic_lr: f64) -> WorkerLearner {
        let net = WorkerNet::new(spec, device);
        let mut target = WorkerNet::new(spec, device);
        target.load_flat_params(&net.flat_params()).expect("same spec");
        let critic_opt = Adam::new(&net.critic_flat, sorted_variables(&net.critic_vs, ""), critic_lr);
        let actor_opt = Adam::new(&net.actor_flat, sorted_variables(&net.actor_vs, ""), actor_lr);
        WorkerLearner { net, target, critic_opt, actor_opt }
    }

    /// The encoder's passes over one view of a batch: online (with gradient, for the
    /// critic loss) and the target network's on the next states. Every loss of an update
    /// reuses them, so the encoder runs once per batch and network.
    fn encode(&self, v: &ViewBatch) -> EncodedView {
        let z = self.net.features(&v.obs);
        let z_next = tch::no_grad(|| self.target.features(&v.next_obs));
        EncodedView { detached: z.detach(), z, z_next }
    }

    /// Masked mean of squared TD errors: y = r + gamma (1 - terminated) Q'(s', mu'(s')).
    fn critic_loss(&self, v: &ViewBatch, e: &EncodedView, gamma: f64) -> Tensor {
        let q = self.net.q(&e.z, v.action);
        let y: Tensor = tch::no_grad(|| {
            let qn = self.target.q(&e.z_next, &self.target.act(&e.z_next));
            v.reward + (1.0 - v.terminated) * qn * gamma
        });
        masked_mean(&(q - y).square(), &v.both_live)
    }

    /// -Q(s, mu(s)) on the detached features of the critic's pass: the actor loss trains mu
    /// only (the encoder belongs to the critic).
    fn actor_loss(&self, v: &ViewBatch, e: &EncodedView) -> Tensor {
        let q = self.net.q(&e.detached, &self.net.act(&e.detached));
        -masked_mean(&q, &v.live)
    }

    /// One DDPG update on a batch of this worker's view (the batch's only view, index 0).
    pub fn update(&mut self, b: &Batch, gamma: f64, tau: f64) -> Losses {
        self.update_view(b, 0, gamma, tau)
    }

    /// One DDPG update on view `view` of a (lockstep) batch: the ACT baselines train each
    /// worker on its own camera's frames with the combined action that was applied.
    pub fn update_view(&mut self, b: &Batch, view: usize, gamma: f64, tau: f64) -> Losses {
        let v = ViewBatch::of(b, view, &b.reward);
        self.critic_opt.zero_grad();
        let e = self.encode(&v);
        let lc = self.critic_loss(&v, &e, gamma);
        lc.backward();
        self.critic_opt.step();
        self.actor_opt.zero_grad();
        let la = self.actor_loss(&v, &e);
        la.backward();
        self.actor_opt.step();
        self.soft_update(tau);
        Losses { critic: lc.double_value(&[]), actor: la.double_value(&[]) }
    }

    pub fn soft_update(&mut self, tau: f64) {
        soft_update(&self.target.critic_flat, &self.net.critic_flat, tau);
        soft_update(&self.target.actor_flat, &self.net.actor_flat, tau);
    }

    /// `Diagnostics` of this worker on view `view` of a batch with returns `mc`.
    pub fn diagnose(&self, b: &Batch, view: usize, mc: &Tensor) -> Diagnostics {
        tch::no_grad(|| {
            let z = self.net.features(&b.obs.select(1, view as i64));
            Diagnostics::of(&self.net.q(&z, &b.action), mc, &self.net.actor.forward(&z))
        })
    }

    /// Network, target network and both Adam states under `prefix` (checkpoints).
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

/// What makes a myopic critic or a saturated actor visible in any run: on stored
/// transitions of finished episodes, the critic's mean Q(s, a) of the stored action against
/// the mean discounted return that followed, and the policy's actions on those states: the
/// share of components at the bounds (|a| > 0.99) and the mean |pre-tanh| value.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct Diagnostics {
    pub q: f64,
    pub mc_return: f64,
    pub saturated: f64,
    pub pre_tanh: f64,
}

impl Diagnostics {
    fn of(q: &Tensor, mc: &Tensor, pre_tanh: &Tensor) -> Diagnostics {
        let mean = |t: &Tensor| t.mean(Kind::Float).double_value(&[]);
        Diagnostics {
            q: mean(q),
            mc_return: mean(mc),
            saturated: mean(&pre_tanh.tanh().abs().gt(0.99).to_kind(Kind::Float)),
            pre_tanh: mean(&pre_tanh.abs()),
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
    /// Updates due on this tick.
    pub fn tick(&mut self, per_tick: f64) -> u64 {
        self.budget += per_tick;
        let mut n = 0;
        while self.budget >= 1.0 {
            self.budget -= 1.0;
            n += 1;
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

/// Encoder outputs of one view of a batch (see `WorkerLearner::encode`).
pub struct EncodedView {
    /// z(s) with the gradient to the encoder.
    pub z: Tensor,
    pub detached: Tensor,
    /// The target network's z(s'), no gradient.
    pub z_next: Tensor,
}

/// One view's slice of a batch, with the masks of where that view was live.
pub struct ViewBatch<'a> {
    pub obs: Tensor,
    pub next_obs: Tensor,
    pub action: &'a Tensor,
    pub reward: &'a Tensor,
    pub terminated: &'a Tensor,
    /// [B, 1]: view live in s (actor loss) and in both s and s' (critic loss).
    pub live: Tensor,
    pub both_live: Tensor,
}

impl<'a> ViewBatch<'a> {
    pub fn of(b: &'a Batch, view: usize, reward: &'a Tensor) -> ViewBatch<'a> {
        let v = view as i64;
        let live = b.live.select(1, v).to_kind(Kind::Float).unsqueeze(1);
        let both_live = &live * b.next_live.select(1, v).to_kind(Kind::Float).unsqueeze(1);
        ViewBatch {
            obs: b.obs.select(1, v),
            next_obs: b.next_obs.select(1, v),
            action: &b.action,
            reward,
            terminated: &b.terminated,
            live,
            both_live,
        }
    }
}

fn masked_mean(values: &Tensor, mask: &Tensor) -> Tensor {
    (values * mask).sum(Kind::Float) / mask.sum(Kind::Float).clamp_min(1.0)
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
            Pooling::Attention(GlobalStage::Paper) => *spec.fc.last().expect("net.fc has a layer"),
            Pooling::Attention(GlobalStage::Encoder) => spec.feature_dim(),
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
        GlobalLearner { net, target, critic_opt, actor_opt, pooling }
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

    /// x^(w) of worker `net` from its encoder output `z` (detached), and f_w (eq:critic).
    /// Paper routing: x^(w) = the actor's hidden FC layers on z, with their gradient;
    /// encoder routing: x^(w) = z. f_w = Q^(w)(z, a^(w)) keeps the gradient to the critic's
    /// FC layers when `grad`, with a^(w) detached. The encoder never gets a gradient here.
    fn worker_view(net: &WorkerNet, z: &Tensor, stage: GlobalStage, grad: bool) -> (Tensor, Tensor) {
        let run = || {
            let h = net.actor.hidden(z);
            let a = net.actor.head(&h).tanh().detach();
            let f = net.q(z, &a);
            let x = match stage {
                GlobalStage::Paper => h,
                GlobalStage::Encoder => z.shallow_clone(),
            };
            (x, f)
        };
        if grad { run() } else { tch::no_grad(run) }
    }

    /// eq:pool over per-view encoder outputs: x_k = sum_w p^(w) x^(w) with
    /// p = softmax(g_w f_w) over the live views. Returns (x_k, p).
    pub fn pool(
        workers: &[&WorkerNet],
        z: &[Tensor],
        live: &Tensor,
        g: &Tensor,
        stage: GlobalStage,
        grad: bool,
    ) -> (Tensor, Tensor) {
        let (xs, fs): (Vec<Tensor>, Vec<Tensor>) =
            workers.iter().zip(z).map(|(net, z)| Self::worker_view(net, z, stage, grad)).unzip();
        let x = Tensor::stack(&xs, 1);
        let f = Tensor::cat(&fs, 1);
        let p = attention_weights(g, &f, live);
        (pooled_state(&p, &x), p)
    }

    /// The joint update of the global stage on one batch of lockstep steps (all views),
    /// in two phases:
    /// 1. critics: every worker's critic on its own view (its encoder's only gradient) and
    ///    Q^c on x_k with r^c (eq:r_c); the latter trains g and, through f_w, the workers'
    ///    critic FC layers, and (paper routing) through x^(w) their actor FC layers;
    /// 2. actors: every worker's actor on its own view and mu^c on x_k (paper routing:
    ///    recomputed with the gradient to the workers' actor FC layers, which then take one
    ///    Adam step on both phases' gradients; encoder routing: detached).
    ///
    /// The workers' own losses use r^c under the paper routing and r under the encoder one.
    pub fn update(&mut self, workers: &mut [WorkerLearner], b: &Batch, gamma: f64, tau: f64) -> GlobalLosses {
        let stage = self.stage().expect("the joint update pools with attention");
        let views = workers.len();
        let worker_reward = match stage {
            GlobalStage::Paper => &b.reward_c,
            GlobalStage::Encoder => &b.reward,
        };
        let per_view: Vec<ViewBatch> = (0..views).map(|v| ViewBatch::of(b, v, worker_reward)).collect();
        for w in workers.iter_mut() {
            w.critic_opt.zero_grad();
            w.actor_opt.zero_grad();
        }
        self.critic_opt.zero_grad();
        self.actor_opt.zero_grad();
        let encoded: Vec<EncodedView> = workers.iter().zip(&per_view).map(|(w, v)| w.encode(v)).collect();
        let z: Vec<Tensor> = encoded.iter().map(|e| e.detached.shallow_clone()).collect();
        let z_next: Vec<Tensor> = encoded.iter().map(|e| e.z_next.shallow_clone()).collect();

        // Phase 1: critics.
        let mut worker_critic = Vec::new();
        let mut total = Tensor::zeros([], (Kind::Float, b.obs.device()));
        for ((w, vb), e) in workers.iter().zip(&per_view).zip(&encoded) {
            let l = w.critic_loss(vb, e, gamma);
            worker_critic.push(l.double_value(&[]));
            total += l;
        }
        let online: Vec<&WorkerNet> = workers.iter().map(|w| &w.net).collect();
        let (x, p) = Self::pool(&online, &z, &b.live, &self.net.g, stage, true);
        let qc = value(&self.net.critic, &x, &b.action);
        let y: Tensor = tch::no_grad(|| {
            let targets: Vec<&WorkerNet> = workers.iter().map(|w| &w.target).collect();
            let (xn, _) = Self::pool(&targets, &z_next, &b.next_live, &self.target.g, stage, false);
            let an = policy(&self.target.actor, &xn);
            &b.reward_c + (1.0 - &b.terminated) * value(&self.target.critic, &xn, &an) * gamma
        });
        let lgc = (qc - y).square().mean(Kind::Float);
        let global_critic = lgc.double_value(&[]);
        (total + lgc).backward();
        for w in workers.iter_mut() {
            w.critic_opt.step();
        }
        self.critic_opt.step();

        // Phase 2: actors. The workers' actor gradients of phase 1 stay and add up.
        let mut worker_actor = Vec::new();
        let mut total = Tensor::zeros([], (Kind::Float, b.obs.device()));
        for ((w, vb), e) in workers.iter().zip(&per_view).zip(&encoded) {
            let l = w.actor_loss(vb, e);
            worker_actor.push(l.double_value(&[]));
            total += l;
        }
        let xa = match stage {
            GlobalStage::Paper => {
                let online: Vec<&WorkerNet> = workers.iter().map(|w| &w.net).collect();
                Self::pool(&online, &z, &b.live, &self.net.g, stage, true).0
            }
            GlobalStage::Encoder => x.detach(),
        };
        let lga = -value(&self.net.critic, &xa, &policy(&self.net.actor, &xa)).mean(Kind::Float);
        let global_actor = lga.double_value(&[]);
        (total + lga).backward();
        for w in workers.iter_mut() {
            w.actor_opt.step();
            w.soft_update(tau);
        }
        self.actor_opt.step();
        soft_update(&self.target.critic_flat, &self.net.critic_flat, tau);
        soft_update(&self.target.actor_flat, &self.net.actor_flat, tau);
        let attention: Vec<f64> =
            (0..views).map(|v| p.select(1, v as i64).mean(Kind::Float).double_value(&[])).collect();
        GlobalLosses {
            critic: global_critic,
            actor: global_actor,
            workers: worker_critic
                .into_iter()
                .zip(worker_actor)
                .map(|(critic, actor)| Losses { critic, actor })
                .collect(),
            attention,
        }
    }

    /// `Diagnostics` of the global network (ADRL's pooled state, FT-COMB's concatenation).
    pub fn diagnose(&self, workers: &[WorkerLearner], b: &Batch, mc: &Tensor) -> Diagnostics {
        tch::no_grad(|| {
            let nets: Vec<&WorkerNet> = workers.iter().map(|w| &w.net).collect();
            let x = match self.stage() {
                Some(stage) => {
                    let z: Vec<Tensor> =
                        nets.iter().enumerate().map(|(v, n)| n.features(&b.obs.select(1, v as i64))).collect();
                    Self::pool(&nets, &z, &b.live, &self.net.g, stage, false).0
                }
                None => Self::concat(&nets, &b.obs, &b.live),
            };
            Diagnostics::of(&value(&self.net.critic, &x, &b.action), mc, &self.net.actor.forward(&x))
        })
    }

    /// FT-COMB's state: the views' features side by side, zeros for dead views. The
    /// features keep their gradient: this network's critic loss trains the encoders.
    pub fn concat(workers: &[&WorkerNet], obs: &Tensor, live: &Tensor) -> Tensor {
        let xs: Vec<Tensor> = workers
            .iter()
            .enumerate()
            .map(|(w, net)| {
                let m = live.select(1, w as i64).to_kind(Kind::Float).unsqueeze(1);
                net.features(&obs.select(1, w as i64)) * m
            })
            .collect();
        Tensor::cat(&xs, 1)
    }

    /// FT-COMB: one DDPG update of the network on the concatenated features; the critic
    /// loss trains Q, and through the features every view's encoder.
    pub fn update_concat(&mut self, workers: &mut [WorkerLearner], b: &Batch, gamma: f64, tau: f64) -> Losses {
        for w in workers.iter_mut() {
            w.critic_opt.zero_grad();
        }
        self.critic_opt.zero_grad();
        let online: Vec<&WorkerNet> = workers.iter().map(|w| &w.net).collect();
        let x = Self::concat(&online, &b.obs, &b.live);
        let q = value(&self.net.critic, &x, &b.action);
        let y: Tensor = tch::no_grad(|| {
            let targets: Vec<&WorkerNet> = workers.iter().map(|w| &w.target).collect();
            let xn = Self::concat(&targets, &b.next_obs, &b.next_live);
            let an = policy(&self.target.actor, &xn);
            &b.reward + (1.0 - &b.terminated) * value(&self.target.critic, &xn, &an) * gamma
        });
        let lc = (q - y).square().mean(Kind::Float);
        lc.backward();
        // Only the encoders have gradients in the workers' critic stores (their own Q heads
        // are unused: Adam leaves parameters without gradient in place).
        for w in workers.iter_mut() {
            w.critic_opt.step();
        }
        self.critic_opt.step();
        self.actor_opt.zero_grad();
        let xd = x.detach();
        let la = -value(&self.net.critic, &xd, &policy(&self.net.actor, &xd)).mean(Kind::Float);
        la.backward();
        self.actor_opt.step();
        for w in workers.iter_mut() {
            soft_update(&w.target.critic_flat, &w.net.critic_flat, tau);
        }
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
                let p = crate::attention::attention_weights_plain(&self.net.g_values(), f, live);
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

    /// Sum of |grad| over a worker's variables whose name contains `part`.
    fn grad_sum(net: &WorkerNet, part: &str) -> f64 {
        net.named_variables()
            .iter()
            .filter(|(n, _)| n.contains(part))
            .map(|(_, t)| if t.grad().defined() { t.grad().abs().sum(Kind::Float).double_value(&[]) } else { 0.0 })
            .sum()
    }

    /// Backward of the global critic's and actor's objectives alone, from fresh networks;
    /// returns the workers (with their gradients) and the global learner.
    fn global_gradients(stage: GlobalStage) -> (Vec<WorkerLearner>, GlobalLearner) {
        let views = 3;
        let workers: Vec<WorkerLearner> =
            (0..views).map(|_| WorkerLearner::new(&spec(), Device::Cpu, 1e-3, 1e-3)).collect();
        let global = GlobalLearner::new(&spec(), views, 0.1, Pooling::Attention(stage), Device::Cpu, (1e-3, 1e-3));
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let b = lockstep_replay(views).sample(8, None, &mut rng, Device::Cpu).unwrap();
        for w in &workers {
            for (_, mut t) in w.net.named_variables() {
                t.zero_grad();
            }
        }
        let online: Vec<&WorkerNet> = workers.iter().map(|w| &w.net).collect();
        // The encoder's output as the joint update gets it: detached.
        let z: Vec<Tensor> = (0..views).map(|v| online[v].features(&b.obs.select(1, v as i64)).detach()).collect();
        let (x, _) = GlobalLearner::pool(&online, &z, &b.live, &global.net.g, stage, true);
        let critic = value(&global.net.critic, &x, &b.action).mean(Kind::Float);
        let actor = value(&global.net.critic, &x, &policy(&global.net.actor, &x)).mean(Kind::Float);
        (critic + actor).backward();
        (workers, global)
    }

    #[test]
    fn the_global_losses_never_reach_the_encoders_and_reach_the_workers_fc_layers_as_routed() {
        for stage in [GlobalStage::Paper, GlobalStage::Encoder] {
            let (workers, global) = global_gradients(stage);
            for w in &workers {
                assert_eq!(grad_sum(&w.net, "enc."), 0.0, "{stage:?}: an encoder got a global gradient");
                assert!(grad_sum(&w.net, "critic/q.") > 0.0, "{stage:?}: f_w must carry the gradient to Q^(w)'s FC");
                let actor_fc = grad_sum(&w.net, "actor/mu.");
                match stage {
                    GlobalStage::Paper => assert!(actor_fc > 0.0, "x^(w) must carry the gradient to mu^(w)'s FC"),
                    GlobalStage::Encoder => assert_eq!(actor_fc, 0.0, "x^(w) is the detached encoder output"),
                }
            }
            assert!(global.net.g.grad().abs().sum(Kind::Float).double_value(&[]) > 0.0, "g must be trained");
        }
    }

    fn copies(of: &[WorkerLearner]) -> Vec<WorkerLearner> {
        of.iter()
            .map(|a| {
                let mut c = WorkerLearner::new(&spec(), Device::Cpu, 1e-3, 1e-3);
                c.net.load_flat_params(&a.net.flat_params()).unwrap();
                c.target.load_flat_params(&a.target.flat_params()).unwrap();
                c
            })
            .collect()
    }

    /// Variables of a worker by name.
    fn weights(w: &WorkerLearner) -> Vec<(String, Vec<f32>)> {
        w.net.named_variables().iter().map(|(n, t)| (n.clone(), adrl_common::nets::to_vec(t))).collect()
    }

    #[test]
    fn a_joint_update_moves_encoders_only_by_their_own_loss_and_fc_layers_by_the_global_one() {
        // Same start, two runs: the joint update, and each worker's own DDPG update on its
        // view alone (with the reward the routing gives the workers). The encoders must end
        // identical: the global losses add nothing to them. The FC layers the global losses
        // reach must differ (paper routing: actor and critic FC; encoder routing: critic FC,
        // through f_w).
        for stage in [GlobalStage::Paper, GlobalStage::Encoder] {
            let views = 2;
            let mut joint: Vec<WorkerLearner> =
                (0..views).map(|_| WorkerLearner::new(&spec(), Device::Cpu, 1e-3, 1e-3)).collect();
            let mut g = GlobalLearner::new(&spec(), views, 0.1, Pooling::Attention(stage), Device::Cpu, (1e-3, 1e-3));
            // Copies, not seeds: other tests draw from libtorch's global generator concurrently.
            let mut alone = copies(&joint);
            let mut rng = rand::rngs::StdRng::seed_from_u64(6);
            let b = lockstep_replay(views).sample(8, None, &mut rng, Device::Cpu).unwrap();
            g.update(&mut joint, &b, 0.99, 0.01);
            let reward = if stage == GlobalStage::Paper { &b.reward_c } else { &b.reward };
            for (v, w) in alone.iter_mut().enumerate() {
                let vb = ViewBatch::of(&b, v, reward);
                w.critic_opt.zero_grad();
                w.actor_opt.zero_grad();
                let e = w.encode(&vb);
                w.critic_loss(&vb, &e, 0.99).backward();
                w.critic_opt.step();
                w.actor_opt.zero_grad();
                w.actor_loss(&vb, &e).backward();
                w.actor_opt.step();
            }
            for (a, b) in joint.iter().zip(&alone) {
                for ((n, x), (_, y)) in weights(a).iter().zip(weights(b)) {
                    let diff = x.iter().zip(&y).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max);
                    if n.contains("enc.") {
                        assert!(diff < 1e-7, "{stage:?}: {n} differs by {diff}");
                    }
                }
                // Adam's first step moves a weight by about lr * sign(gradient) whatever its
                // size, so compare the gradients themselves: the first moments (0.1 g).
                let moments = |w: &WorkerLearner, part: &str| -> Vec<f32> {
                    let mut m = w.critic_opt.state("c");
                    m.extend(w.actor_opt.state("a"));
                    m.iter()
                        .filter(|(k, _)| k.contains(".m.") && k.contains(part))
                        .flat_map(|(_, t)| adrl_common::nets::to_vec(t))
                        .collect()
                };
                let moved = |part: &str| {
                    moments(a, part).iter().zip(moments(b, part)).map(|(p, q)| (p - q).abs()).fold(0f32, f32::max)
                };
                let (critic_fc, actor_fc) = (moved("q.fc"), moved("mu.fc"));
                assert!(critic_fc > 0.0, "{stage:?}: the critic FC layers got no global gradient");
                if stage == GlobalStage::Paper {
                    assert!(actor_fc > 0.0, "{stage:?}: the actor FC layers got no global gradient");
                }
            }
        }
    }

    #[test]
    fn ft_comb_concatenates_every_views_features_and_trains_the_encoders() {
        let views = 3;
        let mut workers: Vec<WorkerLearner> =
            (0..views).map(|_| WorkerLearner::new(&spec(), Device::Cpu, 1e-3, 1e-3)).collect();
        let mut ft = GlobalLearner::new(&spec(), views, 0.0, Pooling::Concat, Device::Cpu, (1e-3, 1e-3));
        let mut rng = rand::rngs::StdRng::seed_from_u64(8);
        let b = lockstep_replay(views).sample(8, None, &mut rng, Device::Cpu).unwrap();
        let online: Vec<&WorkerNet> = workers.iter().map(|w| &w.net).collect();
        let x = GlobalLearner::concat(&online, &b.obs, &b.live);
        let f = spec().feature_dim();
        assert_eq!(x.size(), vec![8, views as i64 * f]);
        // View 1's block is worker 1's features of view 1.
        let own = workers[1].net.features(&b.obs.select(1, 1));
        assert!((x.narrow(1, f, f) - own).abs().max().double_value(&[]) < 1e-6);
        // A dead view contributes zeros.
        let dead = b.live.copy();
        let _ = dead.select(1, 2).fill_(0);
        let xd = GlobalLearner::concat(&online, &b.obs, &dead);
        assert_eq!(xd.narrow(1, 2 * f, f).abs().sum(Kind::Float).double_value(&[]), 0.0);
        // The acting path gives the same layout: features side by side.
        let feats: Vec<Vec<f32>> = (0..views).map(|v| vec![0.1 * v as f32; f as usize]).collect();
        let (a, p) = ft.act(&feats, &[0.0; 3], &[true; 3]);
        assert_eq!((a.len(), p.len()), (2, 3));
        let conv_before: Vec<f32> =
            workers[0].net.conv_variables().iter().flat_map(|(_, t)| adrl_common::nets::to_vec(t)).collect();
        ft.update_concat(&mut workers, &b, 0.99, 0.01);
        let conv_after: Vec<f32> =
            workers[0].net.conv_variables().iter().flat_map(|(_, t)| adrl_common::nets::to_vec(t)).collect();
        assert_ne!(conv_before, conv_after, "FT-COMB's critic loss must train the encoders");
    }

    #[test]
    fn worker_ddpg_update_reduces_the_critic_loss_on_a_fixed_batch() {
        let mut w = WorkerLearner::new(&spec(), Device::Cpu, 1e-3, 1e-3);
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let b = lockstep_replay(1).sample(16, None, &mut rng, Device::Cpu).unwrap();
        let first = w.update(&b, 0.9, 0.0).critic;
        let mut last = first;
        for _ in 0..60 {
            last = w.update(&b, 0.9, 0.0).critic;
        }
        assert!(last < first * 0.5, "{first} -> {last}");
    }
}
