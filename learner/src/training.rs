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

use adrl_common::nets::{Adam, Mlp, NetSpec, WorkerNet, policy, soft_update, sorted_variables, value};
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
        let critic_opt = Adam::new(sorted_variables(&net.critic_vs, ""), critic_lr);
        let actor_opt = Adam::new(sorted_variables(&net.actor_vs, ""), actor_lr);
        WorkerLearner { net, target, critic_opt, actor_opt }
    }

    /// Masked mean of squared TD errors: y = r + gamma (1 - terminated) Q'(s', mu'(s')).
    fn critic_loss(&self, v: &ViewBatch, gamma: f64) -> Tensor {
        let q = self.net.q(&self.net.features(&v.obs), v.action);
        let y: Tensor = tch::no_grad(|| {
            let xn = self.target.features(&v.next_obs);
            let qn = self.target.q(&xn, &self.target.act(&xn));
            v.reward + (1.0 - v.terminated) * qn * gamma
        });
        masked_mean(&(q - y).square(), &v.both_live)
    }

    fn actor_loss(&self, v: &ViewBatch) -> Tensor {
        let x = self.net.features(&v.obs).detach();
        let q = self.net.q(&x, &self.net.act(&x));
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
        let lc = self.critic_loss(&v, gamma);
        lc.backward();
        self.critic_opt.step();
        self.actor_opt.zero_grad();
        let la = self.actor_loss(&v);
        la.backward();
        self.actor_opt.step();
        self.soft_update(tau);
        Losses { critic: lc.double_value(&[]), actor: la.double_value(&[]) }
    }

    pub fn soft_update(&mut self, tau: f64) {
        soft_update(&self.target.critic_vs, &self.net.critic_vs, tau);
        soft_update(&self.target.actor_vs, &self.net.actor_vs, tau);
    }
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
    /// ADRL: x_k = attention-weighted sum of the workers' features (eq:pool).
    Attention,
    /// FT-COMB: the concatenation of all views' features (dead views: zeros); the encoders
    /// are trained by this network's critic loss.
    Concat,
}

/// The global network: actor mu^c and critic Q^c on the pooled state, and the attention
/// parameters g (one per view), which live with the critic (its loss trains them).
pub struct GlobalNet {
    pub critic_vs: nn::VarStore,
    pub actor_vs: nn::VarStore,
    pub critic: Mlp,
    pub actor: Mlp,
    pub g: Tensor,
}

impl GlobalNet {
    pub fn new(spec: &NetSpec, views: usize, attention_init: f64, pooling: Pooling, device: Device) -> GlobalNet {
        let critic_vs = nn::VarStore::new(device);
        let actor_vs = nn::VarStore::new(device);
        let feat = match pooling {
            Pooling::Attention => spec.feature_dim(),
            Pooling::Concat => spec.feature_dim() * views as i64,
        };
        let critic = Mlp::new(&(critic_vs.root() / "qc"), feat + spec.action_dim, &spec.fc, 1);
        let actor = Mlp::new(&(actor_vs.root() / "muc"), feat, &spec.fc, spec.action_dim);
        let g = critic_vs.root().var("attention_g", &[views as i64], nn::Init::Const(attention_init));
        GlobalNet { critic_vs, actor_vs, critic, actor, g }
    }

    pub fn g_values(&self) -> Vec<f64> {
        Vec::<f32>::try_from(self.g.detach().to_device(Device::Cpu)).unwrap().into_iter().map(f64::from).collect()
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
        tch::no_grad(|| {
            for (src, dst) in [(&net.critic_vs, &target.critic_vs), (&net.actor_vs, &target.actor_vs)] {
                let s = src.variables();
                for (n, mut t) in dst.variables() {
                    t.copy_(&s[&n]);
                }
            }
        });
        let critic_opt = Adam::new(sorted_variables(&net.critic_vs, ""), critic_lr);
        let actor_opt = Adam::new(sorted_variables(&net.actor_vs, ""), actor_lr);
        GlobalLearner { net, target, critic_opt, actor_opt, pooling }
    }

    /// Pooled state x_k (eq:pool) of a batch through the given worker networks and g.
    /// Features are detached (conv layers stay with their own worker's loss); f_w keeps the
    /// gradient to the worker critics' FC layers when `grad_to_workers`.
    pub fn pool(
        workers: &[&WorkerNet],
        obs: &Tensor,
        live: &Tensor,
        g: &Tensor,
        grad_to_workers: bool,
    ) -> (Tensor, Tensor) {
        let mut xs = Vec::new();
        let mut fs = Vec::new();
        for (w, net) in workers.iter().enumerate() {
            let o = obs.select(1, w as i64);
            let (x, a) = tch::no_grad(|| {
                let x = net.features(&o);
                let a = net.act(&x);
                (x, a)
            });
            let f = if grad_to_workers { net.q(&x, &a) } else { tch::no_grad(|| net.q(&x, &a)) };
            xs.push(x);
            fs.push(f);
        }
        let x = Tensor::stack(&xs, 1);
        let f = Tensor::cat(&fs, 1);
        let p = attention_weights(g, &f, live);
        (pooled_state(&p, &x), p)
    }

    /// The joint update of the global stage on one batch of lockstep steps (all views).
    pub fn update(&mut self, workers: &mut [WorkerLearner], b: &Batch, gamma: f64, tau: f64) -> GlobalLosses {
        let views = workers.len();
        let per_view: Vec<ViewBatch> = (0..views).map(|v| ViewBatch::of(b, v, &b.reward)).collect();
        // Critics: workers on their own views + Q^c, one backward.
        for w in workers.iter_mut() {
            w.critic_opt.zero_grad();
        }
        self.critic_opt.zero_grad();
        let mut worker_critic = Vec::new();
        let mut total = Tensor::zeros([], (Kind::Float, b.obs.device()));
        for (w, vb) in workers.iter().zip(&per_view) {
            let l = w.critic_loss(vb, gamma);
            worker_critic.push(l.double_value(&[]));
            total += l;
        }
        let online: Vec<&WorkerNet> = workers.iter().map(|w| &w.net).collect();
        let (x, p) = Self::pool(&online, &b.obs, &b.live, &self.net.g, true);
        let qc = value(&self.net.critic, &x, &b.action);
        let y: Tensor = tch::no_grad(|| {
            let targets: Vec<&WorkerNet> = workers.iter().map(|w| &w.target).collect();
            let (xn, _) = Self::pool(&targets, &b.next_obs, &b.next_live, &self.target.g, false);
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

        // Actors: workers on their own views + mu^c on the detached pooled state.
        for w in workers.iter_mut() {
            w.actor_opt.zero_grad();
        }
        self.actor_opt.zero_grad();
        let mut worker_actor = Vec::new();
        let mut total = Tensor::zeros([], (Kind::Float, b.obs.device()));
        for (w, vb) in workers.iter().zip(&per_view) {
            let l = w.actor_loss(vb);
            worker_actor.push(l.double_value(&[]));
            total += l;
        }
        let xd = x.detach();
        let lga = -value(&self.net.critic, &xd, &policy(&self.net.actor, &xd)).mean(Kind::Float);
        let global_actor = lga.double_value(&[]);
        (total + lga).backward();
        for w in workers.iter_mut() {
            w.actor_opt.step();
            w.soft_update(tau);
        }
        self.actor_opt.step();
        soft_update(&self.target.critic_vs, &self.net.critic_vs, tau);
        soft_update(&self.target.actor_vs, &self.net.actor_vs, tau);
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
            soft_update(&w.target.critic_vs, &w.net.critic_vs, tau);
        }
        soft_update(&self.target.critic_vs, &self.net.critic_vs, tau);
        soft_update(&self.target.actor_vs, &self.net.actor_vs, tau);
        Losses { critic: lc.double_value(&[]), actor: la.double_value(&[]) }
    }

    /// The global action for one lockstep step from the actors' reports. Attention:
    /// p = softmax(g_w f_w) over live views (eq:pool), x_k = sum p x^(w), a^c = mu^c(x_k).
    /// Concat (FT-COMB): a = mu([x^(1) .. x^(N)]), p = 1/N for the record.
    pub fn act(&self, features: &[Vec<f32>], f: &[f64], live: &[bool]) -> (Vec<f32>, Vec<f64>) {
        let dim = features.iter().find(|x| !x.is_empty()).map(|x| x.len()).unwrap_or(0);
        let (xk, p) = match self.pooling {
            Pooling::Attention => {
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
            in_channels: 3,
            frame_size: 12,
            conv_strides: vec![2, 2],
            conv_filters: 4,
            conv_kernel: 3,
            bottleneck: 8,
            fc: vec![16],
            action_dim: 2,
        }
    }

    fn lockstep_replay(views: usize) -> Replay {
        let mut r = Replay::new(views, 12, 1, 2, 64);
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

    #[test]
    fn the_global_loss_leaves_the_conv_weights_alone_but_reaches_worker_fc_and_g() {
        let views = 3;
        let workers: Vec<WorkerLearner> =
            (0..views).map(|_| WorkerLearner::new(&spec(), Device::Cpu, 1e-3, 1e-3)).collect();
        let global = GlobalLearner::new(&spec(), views, 0.1, Pooling::Attention, Device::Cpu, (1e-3, 1e-3));
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let b = lockstep_replay(views).sample(8, None, &mut rng, Device::Cpu).unwrap();
        for w in &workers {
            for (_, mut t) in w.net.named_variables() {
                t.zero_grad();
            }
        }
        let online: Vec<&WorkerNet> = workers.iter().map(|w| &w.net).collect();
        let (x, _) = GlobalLearner::pool(&online, &b.obs, &b.live, &global.net.g, true);
        value(&global.net.critic, &x, &b.action).mean(Kind::Float).backward();
        for w in &workers {
            for (name, t) in w.net.conv_variables() {
                let g = t.grad();
                assert!(
                    !g.defined() || g.abs().sum(Kind::Float).double_value(&[]) == 0.0,
                    "{name} got a global gradient"
                );
            }
            let critic_fc: f64 = w
                .net
                .named_variables()
                .iter()
                .filter(|(n, _)| n.contains("critic/q."))
                .map(|(_, t)| if t.grad().defined() { t.grad().abs().sum(Kind::Float).double_value(&[]) } else { 0.0 })
                .sum();
            assert!(critic_fc > 0.0, "the worker critic FC layers must get the global gradient through f_w");
        }
        assert!(global.net.g.grad().abs().sum(Kind::Float).double_value(&[]) > 0.0, "g must be trained");
    }

    #[test]
    fn a_joint_update_changes_conv_weights_only_through_worker_losses() {
        // Same start, two runs: with and without the global loss. The conv weights after
        // one update must be identical: the global loss adds nothing to them.
        let views = 2;
        let mut w1: Vec<WorkerLearner> =
            (0..views).map(|_| WorkerLearner::new(&spec(), Device::Cpu, 1e-3, 1e-3)).collect();
        let mut g1 = GlobalLearner::new(&spec(), views, 0.1, Pooling::Attention, Device::Cpu, (1e-3, 1e-3));
        // Copies, not seeds: other tests draw from libtorch's global generator concurrently.
        let mut w2: Vec<WorkerLearner> = w1
            .iter()
            .map(|a| {
                let mut c = WorkerLearner::new(&spec(), Device::Cpu, 1e-3, 1e-3);
                c.net.load_flat_params(&a.net.flat_params()).unwrap();
                c.target.load_flat_params(&a.target.flat_params()).unwrap();
                c
            })
            .collect();
        let mut rng = rand::rngs::StdRng::seed_from_u64(6);
        let b = lockstep_replay(views).sample(8, None, &mut rng, Device::Cpu).unwrap();
        for (a, c) in w1.iter().zip(&w2) {
            assert_eq!(a.net.flat_params(), c.net.flat_params(), "same start");
        }
        g1.update(&mut w1, &b, 0.99, 0.01);
        for (v, w) in w2.iter_mut().enumerate() {
            w.critic_opt.zero_grad();
            w.critic_loss(&ViewBatch::of(&b, v, &b.reward), 0.99).backward();
            w.critic_opt.step();
        }
        for (a, b) in w1.iter().zip(&w2) {
            for ((n, x), (_, y)) in a.net.conv_variables().iter().zip(b.net.conv_variables()) {
                let diff = (x - y).abs().max().double_value(&[]);
                assert!(diff < 1e-7, "{n} differs by {diff}");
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
