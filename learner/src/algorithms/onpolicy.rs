//! The on-policy baselines, PPO and A3C, with a Gaussian policy on the front view.
//!
//! The learner does the inference (SEED RL style): each tick it stacks the frame every actor
//! sent, runs the policy on all of them in one batch, samples a ~ N(mu(s), sigma) and sends
//! each actor its action (`Stage::Directed`). The rollout therefore holds exactly the
//! behaviour policy's log-probabilities. When every actor has `rollout` steps, one update:
//! - PPO: GAE(lambda) advantages, `epochs` passes of clipped-surrogate minibatch steps;
//! - A3C: n-step returns (lambda = 1) and one gradient step on the whole rollout. A central
//!   learner applies the actors' experience synchronously, so this is A3C's A2C form.

use adrl_common::config::Config;
use adrl_common::envs::frames::FrameStack;
use adrl_common::nets::{Adam, Encoder, Mlp, NetSpec, sorted_variables};
use adrl_common::protocol::flags;
use rand::seq::SliceRandom;
use rand_distr::StandardNormal;
use tch::{Device, Kind, Tensor, nn};

use crate::records::{LossKey, LossTerm};
use crate::replay::obs_to_tensor;
use adrl_common::envs::ObsShape;

/// One update rule for both algorithms: `algorithms::ppo::params` and `algorithms::a3c::params`
/// fill it in (A3C is PPO without clipping, one epoch, one batch, lambda = 1).
#[derive(Debug, Clone, PartialEq)]
pub struct OnPolicyParams {
    pub rollout: usize,
    pub epochs: usize,
    /// None: the whole rollout in one step.
    pub minibatch: Option<usize>,
    pub lr: f64,
    /// None: the plain policy gradient (A3C); Some(c): PPO's clipped ratio.
    pub clip: Option<f64>,
    pub gamma: f64,
    pub gae_lambda: f64,
    pub value_coef: f64,
    pub entropy_coef: f64,
    pub init_log_std: f64,
    pub max_grad_norm: f64,
    pub normalize_advantages: bool,
}

/// Encoder + Gaussian policy head (mean tanh(mlp), state-independent learned log sigma) +
/// state-value head V(s), one variable store, one optimiser.
pub struct GaussianPolicy {
    pub spec: NetSpec,
    pub vs: nn::VarStore,
    /// Every variable in one buffer (`flatten_variables`), for the optimiser.
    pub flat: Tensor,
    encoder: Encoder,
    mean: Mlp,
    value: Mlp,
    pub log_std: Tensor,
}

const LOG_SQRT_2PI: f64 = 0.918_938_533_204_672_7;

impl GaussianPolicy {
    pub fn new(spec: &NetSpec, init_log_std: f64, device: Device) -> GaussianPolicy {
        let vs = nn::VarStore::new(device);
        let root = vs.root();
        let encoder = Encoder::new(&(&root / "enc"), spec);
        let feat = spec.feature_dim();
        let mean = Mlp::new(&(&root / "pi"), feat, &spec.fc, spec.action_dim);
        let value = Mlp::new(&(&root / "v"), feat, &spec.fc, 1);
        let log_std = root.var("log_std", &[spec.action_dim], nn::Init::Const(init_log_std));
        let flat = adrl_common::nets::flatten_variables(&vs);
        GaussianPolicy { spec: spec.clone(), vs, flat, encoder, mean, value, log_std }
    }

    /// obs [B, 3*stack, H, W] -> (mean [B, A], V(s) [B])
    pub fn forward(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let x = self.encoder.forward(obs);
        (self.mean.forward(&x).tanh(), self.value.forward(&x).squeeze_dim(1))
    }

    /// Fold a batch of inputs [B, D] into the encoder's running statistics (`net.input_norm`).
    pub fn observe_inputs(&self, obs: &Tensor) {
        if let Some(norm) = &self.encoder.input_norm {
            norm.observe(&obs.unsqueeze(0), None);
        }
    }

    /// log N(action; mean, sigma), summed over action dimensions: [B].
    pub fn log_prob(&self, mean: &Tensor, action: &Tensor) -> Tensor {
        let z = (action - mean) / self.log_std.exp();
        (z.square() * -0.5 - &self.log_std - LOG_SQRT_2PI).sum_dim_intlist(1, false, Kind::Float)
    }

    /// Entropy of the Gaussian (the same for every state).
    pub fn entropy(&self) -> Tensor {
        (&self.log_std + 0.5 + LOG_SQRT_2PI).sum(Kind::Float)
    }

    pub fn named_variables(&self) -> Vec<(String, Tensor)> {
        sorted_variables(&self.vs, "")
    }

    /// The deterministic action (the mean) for one observation, CHW floats (evaluation).
    pub fn mean_action(&self, obs_chw: &[f32]) -> Vec<f32> {
        tch::no_grad(|| {
            let obs = self.spec.input_tensor(obs_chw, 1, self.vs.device());
            adrl_common::nets::to_vec(&self.forward(&obs).0)
        })
    }
}

/// A step whose action has been sent, waiting for the reply that says what it did.
struct Pending {
    obs: Vec<u8>,
    action: Vec<f32>,
    log_prob: f32,
    value: f32,
}

/// One transition of the rollout.
struct Step {
    obs: Vec<u8>,
    next_obs: Vec<u8>,
    action: Vec<f32>,
    log_prob: f32,
    value: f32,
    reward: f32,
    terminated: bool,
    truncated: bool,
    /// Consecutive steps of one actor with the same segment continue each other.
    segment: u64,
}

#[derive(Default)]
struct Track {
    /// The actor's current frame stack; None until its episode's first frame.
    stack: Option<FrameStack>,
    pending: Option<Pending>,
    segment: u64,
    steps: Vec<Step>,
}

#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct OnPolicyLosses {
    pub policy: f64,
    pub value: f64,
    pub entropy: f64,
    /// Mean (old - new) log-probability: how far the update moved the policy.
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub steps: usize,
}

pub struct OnPolicyLearner {
    pub net: GaussianPolicy,
    pub opt: Adam,
    pub params: OnPolicyParams,
    tracks: Vec<Track>,
    frame_stack: usize,
    obs: ObsShape,
    pub updates: u64,
}

impl OnPolicyLearner {
    pub fn new(
        spec: &NetSpec,
        obs: ObsShape,
        frame_stack: usize,
        params: OnPolicyParams,
        actors: usize,
        device: Device,
    ) -> OnPolicyLearner {
        let net = GaussianPolicy::new(spec, params.init_log_std, device);
        let opt = Adam::new(&net.flat, net.named_variables(), params.lr);
        OnPolicyLearner {
            net,
            opt,
            params,
            tracks: (0..actors).map(|_| Track::default()).collect(),
            frame_stack,
            obs,
            updates: 0,
        }
    }

    /// The reply of actor `w`: an episode's first frame, or the outcome of its pending action.
    pub fn observe(&mut self, w: usize, step_flags: u32, reward: f64, frame: &[u8]) {
        let stack_depth = self.frame_stack;
        let t = &mut self.tracks[w];
        if step_flags & flags::FIRST != 0 {
            let mut s = FrameStack::new(stack_depth);
            s.reset(frame);
            t.stack = Some(s);
            t.pending = None;
            t.segment += 1;
            return;
        }
        let Some(stack) = t.stack.as_mut() else { return };
        stack.push(frame);
        let terminated = step_flags & flags::TERMINATED != 0;
        let truncated = step_flags & flags::TRUNCATED != 0;
        if let Some(p) = t.pending.take() {
            t.steps.push(Step {
                obs: p.obs,
                next_obs: stack.bytes(),
                action: p.action,
                log_prob: p.log_prob,
                value: p.value,
                reward: reward as f32,
                terminated,
                truncated,
                segment: t.segment,
            });
        }
        if terminated || truncated {
            // The actor resets on its next tick; its first frame starts a new segment.
            t.stack = None;
        }
    }

    /// Actor `w` missed a tick (dead or masked): its episode is gone.
    pub fn forget(&mut self, w: usize) {
        let t = &mut self.tracks[w];
        t.stack = None;
        t.pending = None;
        t.segment += 1;
    }

    /// Sample actions for the given actors that are inside an episode: (actor, action in
    /// [-1, 1]). Actors without an episode get none (they reset on this tick).
    pub fn act(&mut self, actors: &[usize], rng: &mut impl rand::Rng) -> Vec<(usize, Vec<f32>)> {
        let ready: Vec<usize> = actors.iter().copied().filter(|&w| self.tracks[w].stack.is_some()).collect();
        if ready.is_empty() {
            return Vec::new();
        }
        let obs: Vec<Vec<u8>> = ready.iter().map(|&w| self.tracks[w].stack.as_ref().expect("ready").bytes()).collect();
        let dim = self.net.spec.action_dim as usize;
        let n = ready.len();
        // a = mu(s) + sigma * N(0, 1), drawn from our seeded generator; then the behaviour
        // log-probabilities of the whole batch in one call.
        let noise: Vec<f32> = (0..n * dim).map(|_| rand::RngExt::sample::<f32, _>(rng, StandardNormal)).collect();
        let (actions, log_probs, values) = tch::no_grad(|| {
            let x = self.obs_tensor(&obs.iter().map(|o| o.as_slice()).collect::<Vec<_>>());
            let (mean, value) = self.net.forward(&x);
            let eps = Tensor::from_slice(&noise).view([n as i64, dim as i64]).to_device(self.net.vs.device());
            let action = &mean + eps * self.net.log_std.exp();
            let log_prob = self.net.log_prob(&mean, &action);
            (
                adrl_common::nets::to_vec(&action),
                adrl_common::nets::to_vec(&log_prob),
                adrl_common::nets::to_vec(&value),
            )
        });
        let mut out = Vec::with_capacity(n);
        for (i, (&w, o)) in ready.iter().zip(obs).enumerate() {
            let action = actions[i * dim..(i + 1) * dim].to_vec();
            out.push((w, action.iter().map(|a| a.clamp(-1.0, 1.0)).collect()));
            self.tracks[w].pending = Some(Pending { obs: o, action, log_prob: log_probs[i], value: values[i] });
        }
        out
    }

    fn obs_tensor(&self, stacks: &[&[u8]]) -> Tensor {
        let bytes: Vec<u8> = stacks.iter().flat_map(|s| s.iter().copied()).collect();
        obs_to_tensor(&bytes, stacks.len(), 1, self.frame_stack, self.obs, self.net.vs.device()).squeeze_dim(1)
    }

    pub fn collected(&self) -> usize {
        self.tracks.iter().map(|t| t.steps.len()).sum()
    }

    /// Enough steps for an update: `rollout` per actor.
    pub fn ready(&self) -> bool {
        self.collected() >= self.params.rollout * self.tracks.len()
    }

    /// Advantages and returns of every collected step (GAE; lambda = 1 gives n-step
    /// returns), bootstrapping from V(s') where a segment stops without terminating.
    fn advantages(&self) -> (Vec<f32>, Vec<f32>) {
        let p = &self.params;
        let mut adv = Vec::new();
        let mut ret = Vec::new();
        for t in &self.tracks {
            let n = t.steps.len();
            let cont: Vec<bool> = (0..n)
                .map(|i| {
                    let s = &t.steps[i];
                    i + 1 < n && t.steps[i + 1].segment == s.segment && !s.terminated && !s.truncated
                })
                .collect();
            // V(s') where the next step is not in the rollout: truncation, end of rollout.
            let need: Vec<usize> = (0..n).filter(|&i| !cont[i] && !t.steps[i].terminated).collect();
            let mut boot = vec![0f32; n];
            if !need.is_empty() {
                let v = tch::no_grad(|| {
                    let x = self.obs_tensor(&need.iter().map(|&i| t.steps[i].next_obs.as_slice()).collect::<Vec<_>>());
                    adrl_common::nets::to_vec(&self.net.forward(&x).1)
                });
                for (k, &i) in need.iter().enumerate() {
                    boot[i] = v[k];
                }
            }
            let mut a = vec![0f32; n];
            let mut gae = 0f32;
            for i in (0..n).rev() {
                let s = &t.steps[i];
                let next_v = if s.terminated {
                    0.0
                } else if cont[i] {
                    t.steps[i + 1].value
                } else {
                    boot[i]
                };
                let delta = s.reward + p.gamma as f32 * next_v - s.value;
                gae = delta + if cont[i] { (p.gamma * p.gae_lambda) as f32 * gae } else { 0.0 };
                a[i] = gae;
            }
            for (i, s) in t.steps.iter().enumerate() {
                ret.push(a[i] + s.value);
            }
            adv.extend(a);
        }
        (adv, ret)
    }

    /// One update on the collected rollout, which is then discarded (on-policy).
    pub fn update(&mut self, rng: &mut impl rand::Rng) -> OnPolicyLosses {
        let (adv, ret) = self.advantages();
        let steps: Vec<&Step> = self.tracks.iter().flat_map(|t| t.steps.iter()).collect();
        let n = steps.len();
        let mut losses = OnPolicyLosses { steps: n, ..Default::default() };
        if n == 0 {
            return losses;
        }
        let device = self.net.vs.device();
        let dim = self.net.spec.action_dim;
        let mb = self.params.minibatch.unwrap_or(n).clamp(1, n);
        let mut order: Vec<usize> = (0..n).collect();
        let mut count = 0.0;
        for _ in 0..self.params.epochs {
            order.shuffle(rng);
            for chunk in order.chunks(mb) {
                let obs = self.obs_tensor(&chunk.iter().map(|&i| steps[i].obs.as_slice()).collect::<Vec<_>>());
                let col = |f: &dyn Fn(usize) -> f32| {
                    Tensor::from_slice(&chunk.iter().map(|&i| f(i)).collect::<Vec<f32>>()).to_device(device)
                };
                let action =
                    Tensor::from_slice(&chunk.iter().flat_map(|&i| steps[i].action.clone()).collect::<Vec<_>>())
                        .view([chunk.len() as i64, dim])
                        .to_device(device);
                let old_lp = col(&|i| steps[i].log_prob);
                let mut a = col(&|i| adv[i]);
                if self.params.normalize_advantages && chunk.len() > 1 {
                    a = (&a - a.mean(Kind::Float)) / (a.std(true) + 1e-8);
                }
                let r = col(&|i| ret[i]);
                let (mean, v) = self.net.forward(&obs);
                let lp = self.net.log_prob(&mean, &action);
                let ratio = (&lp - &old_lp).exp();
                let surrogate = &ratio * &a;
                let policy_loss = match self.params.clip {
                    Some(c) => -surrogate.minimum(&(ratio.clamp(1.0 - c, 1.0 + c) * &a)).mean(Kind::Float),
                    None => -surrogate.mean(Kind::Float),
                };
                let value_loss = (&r - &v).square().mean(Kind::Float);
                let entropy = self.net.entropy();
                let loss = &policy_loss + &value_loss * self.params.value_coef - &entropy * self.params.entropy_coef;
                self.opt.zero_grad();
                loss.backward();
                self.opt.clip_grad_norm(self.params.max_grad_norm);
                self.opt.step();
                losses.policy += policy_loss.double_value(&[]);
                losses.value += value_loss.double_value(&[]);
                losses.entropy += entropy.double_value(&[]);
                losses.approx_kl += (&old_lp - &lp).mean(Kind::Float).double_value(&[]);
                if let Some(c) = self.params.clip {
                    let clipped = (&ratio - 1.0).abs().gt(c).to_kind(Kind::Float).mean(Kind::Float);
                    losses.clip_fraction += clipped.double_value(&[]);
                }
                count += 1.0;
            }
        }
        for l in [&mut losses.policy, &mut losses.value, &mut losses.entropy, &mut losses.approx_kl] {
            *l /= count;
        }
        losses.clip_fraction /= count;
        // The rollout's inputs join the running statistics (`net.input_norm`) after the
        // update, whose ratios compare with the log-probabilities they were collected with.
        if self.net.encoder.input_norm.is_some() {
            let obs = self.obs_tensor(&steps.iter().map(|s| s.obs.as_slice()).collect::<Vec<_>>());
            self.net.observe_inputs(&obs);
        }
        for t in self.tracks.iter_mut() {
            t.steps.clear();
        }
        self.updates += 1;
        losses
    }

    /// Network and optimiser tensors for a checkpoint.
    pub fn checkpoint_tensors(&self) -> Vec<(String, Tensor)> {
        let mut v: Vec<(String, Tensor)> =
            self.net.named_variables().into_iter().map(|(n, t)| (format!("op.net.{n}"), t)).collect();
        v.extend(self.opt.state("op.opt"));
        v
    }

    pub fn load_checkpoint(&mut self, saved: &std::collections::HashMap<String, Tensor>) -> anyhow::Result<()> {
        tch::no_grad(|| -> anyhow::Result<()> {
            for (n, mut t) in self.net.named_variables() {
                let key = format!("op.net.{n}");
                let src = saved.get(&key).ok_or_else(|| anyhow::anyhow!("checkpoint lacks '{key}'"))?;
                anyhow::ensure!(src.size() == t.size(), "checkpoint '{key}' has shape {:?}", src.size());
                t.copy_(src);
            }
            Ok(())
        })?;
        self.opt.load_state("op.opt", saved)
    }
}

/// An on-policy baseline under central inference: the learner acts for every actor (front
/// camera, own world) and updates once per full rollout. `R` is the update rule.
pub struct OnPolicyMethod<R> {
    cfg: Config,
    learner: OnPolicyLearner,
    losses: std::collections::BTreeMap<LossKey, f64>,
    _rule: std::marker::PhantomData<fn() -> R>,
}

/// PPO's or A3C's setting of the shared update (`algorithms::ppo`, `algorithms::a3c`).
pub trait UpdateRule: 'static {
    fn params(cfg: &Config) -> OnPolicyParams;
}

impl<R: UpdateRule> crate::algorithms::MethodKind for OnPolicyMethod<R> {
    fn actor_plan(cfg: &Config, actor: usize) -> crate::algorithms::ActorPlan {
        crate::algorithms::plans::front_central_inference(cfg, actor)
    }

    fn build(ctx: &crate::algorithms::BuildContext) -> anyhow::Result<Self> {
        Ok(OnPolicyMethod {
            cfg: ctx.cfg.clone(),
            learner: OnPolicyLearner::new(
                &ctx.spec(),
                ctx.task.obs,
                ctx.cfg.env.frame_stack,
                R::params(ctx.cfg),
                ctx.views(),
                ctx.device,
            ),
            losses: Default::default(),
            _rule: std::marker::PhantomData,
        })
    }
}

impl<R: UpdateRule> crate::algorithms::Method for OnPolicyMethod<R> {
    fn own_episodes(&mut self) -> Option<&mut dyn crate::algorithms::OwnEpisodes> {
        Some(self)
    }

    fn central_inference(&mut self) -> Option<&mut dyn crate::algorithms::CentralInference> {
        Some(self)
    }
}

impl<R: UpdateRule> crate::algorithms::Stages for OnPolicyMethod<R> {
    fn stage(&self) -> adrl_common::protocol::Stage {
        adrl_common::protocol::Stage::Directed
    }

    fn progress_label(&self) -> String {
        self.cfg.run.algo.label().to_string()
    }
}

impl<R: UpdateRule> crate::algorithms::OwnEpisodes for OnPolicyMethod<R> {
    /// Each step joins the rollout of the policy that chose its action.
    fn store_own_episodes(
        &mut self,
        _stage: adrl_common::protocol::Stage,
        replies: &crate::algorithms::Replies,
    ) -> anyhow::Result<()> {
        for (&w, r) in replies {
            self.learner.observe(w, r.header.flags, r.header.reward, &r.frame);
        }
        Ok(())
    }

    fn actor_lost(&mut self, actor: usize) {
        self.learner.forget(actor);
    }
}

impl<R: UpdateRule> crate::algorithms::CentralInference for OnPolicyMethod<R> {
    fn directed_actions(&mut self, addressed: &[usize], rng: &mut rand::rngs::StdRng) -> Vec<(usize, Vec<f32>)> {
        self.learner.act(addressed, rng)
    }
}

impl<R: UpdateRule> crate::algorithms::Learn for OnPolicyMethod<R> {
    /// One update per full rollout, then the rollout is gone.
    fn train(&mut self, ctx: &mut crate::algorithms::TrainContext) -> anyhow::Result<u64> {
        if !self.learner.ready() {
            return Ok(0);
        }
        let l = self.learner.update(ctx.rng);
        for (k, v) in [
            (LossTerm::Policy, l.policy),
            (LossTerm::Value, l.value),
            (LossTerm::Entropy, l.entropy),
            (LossTerm::ApproxKl, l.approx_kl),
            (LossTerm::ClipFraction, l.clip_fraction),
        ] {
            self.losses.insert(LossKey::single(k), v);
        }
        Ok(1)
    }
}

impl<R: UpdateRule> crate::algorithms::ActingPolicy for OnPolicyMethod<R> {
    fn worker_params(&self) -> Vec<(usize, Vec<f32>)> {
        Vec::new()
    }

    fn params_per_worker(&self) -> usize {
        0
    }

    fn act_deterministic(&self, obs: &[Vec<f32>]) -> (Vec<f32>, Vec<f64>) {
        (self.learner.net.mean_action(&obs[0]), Vec::new())
    }
}

impl<R: UpdateRule> crate::algorithms::Checkpointed for OnPolicyMethod<R> {
    /// The network and Adam, not the half-collected rollout: a resume loses at most one.
    fn checkpoint_tensors(&self) -> Vec<(String, Tensor)> {
        self.learner.checkpoint_tensors()
    }

    fn load_checkpoint_tensors(&mut self, saved: &std::collections::HashMap<String, Tensor>) -> anyhow::Result<()> {
        self.learner.load_checkpoint(saved)
    }
}

impl<R: UpdateRule> crate::algorithms::Reporting for OnPolicyMethod<R> {
    fn log_window(&mut self) -> crate::algorithms::LogWindow {
        crate::algorithms::LogWindow { losses: self.losses.clone(), ..Default::default() }
    }

    fn memory_note(&self) -> String {
        "on-policy: no replay".into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn spec() -> NetSpec {
        NetSpec {
            input: adrl_common::nets::NetInput::Pixels { channels: 3, side: 8 },
            conv_strides: vec![2],
            conv_filters: 4,
            conv_kernel: 3,
            bottleneck: 8,
            vector_encoder: vec![],
            fc: vec![16],
            action_dim: 2,
            input_norm: false,
        }
    }

    fn params(lambda: f64) -> OnPolicyParams {
        OnPolicyParams {
            rollout: 3,
            epochs: 1,
            minibatch: None,
            lr: 1e-3,
            clip: None,
            gamma: 0.5,
            gae_lambda: lambda,
            value_coef: 0.5,
            entropy_coef: 0.0,
            init_log_std: -0.5,
            max_grad_norm: 10.0,
            normalize_advantages: false,
        }
    }

    /// Drive one actor through: first frame, 3 steps with rewards 1, 2, 4 (the last
    /// terminates), and return the learner.
    fn three_steps(lambda: f64) -> OnPolicyLearner {
        let mut l = OnPolicyLearner::new(&spec(), ObsShape::Pixels { side: 8 }, 1, params(lambda), 1, Device::Cpu);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let frame = vec![100u8; 8 * 8 * 3];
        l.observe(0, flags::FIRST, 0.0, &frame);
        for (k, r) in [1.0, 2.0, 4.0].into_iter().enumerate() {
            assert_eq!(l.act(&[0], &mut rng).len(), 1);
            let f = if k == 2 { flags::TERMINATED } else { 0 };
            l.observe(0, f, r, &frame);
        }
        assert!(l.act(&[0], &mut rng).is_empty(), "after termination the actor resets: no action");
        l
    }

    #[test]
    fn n_step_returns_and_gae_match_hand_computed_values() {
        let l = three_steps(1.0);
        let v: Vec<f32> = l.tracks[0].steps.iter().map(|s| s.value).collect();
        let (adv, ret) = l.advantages();
        // lambda = 1: returns are the discounted sums 1 + .5*2 + .25*4 = 3, 2 + .5*4 = 4, 4.
        for (i, want) in [3.0f32, 4.0, 4.0].into_iter().enumerate() {
            assert!((ret[i] - want).abs() < 1e-5, "return {i}: {} vs {want}", ret[i]);
            assert!((adv[i] - (want - v[i])).abs() < 1e-5);
        }
        // lambda = 0: one-step TD errors r + gamma V(s') - V(s), V(s') = 0 at the end.
        let l = three_steps(0.0);
        let v: Vec<f32> = l.tracks[0].steps.iter().map(|s| s.value).collect();
        let (adv, _) = l.advantages();
        assert!((adv[0] - (1.0 + 0.5 * v[1] - v[0])).abs() < 1e-5);
        assert!((adv[2] - (4.0 - v[2])).abs() < 1e-5);
    }

    #[test]
    fn stored_log_probabilities_are_the_behaviour_policys_for_the_stored_actions() {
        let l = three_steps(1.0);
        for s in &l.tracks[0].steps {
            let lp = tch::no_grad(|| {
                let (mean, _) = l.net.forward(&l.obs_tensor(&[s.obs.as_slice()]));
                let a = Tensor::from_slice(&s.action).view([1, s.action.len() as i64]);
                l.net.log_prob(&mean, &a).double_value(&[0]) as f32
            });
            assert!((lp - s.log_prob).abs() < 1e-5, "{lp} vs {}", s.log_prob);
        }
    }

    #[test]
    fn truncation_bootstraps_and_a_lost_actor_cuts_the_segment() {
        let mut l = OnPolicyLearner::new(&spec(), ObsShape::Pixels { side: 8 }, 1, params(1.0), 1, Device::Cpu);
        let mut rng = rand::rngs::StdRng::seed_from_u64(2);
        let frame = vec![50u8; 8 * 8 * 3];
        l.observe(0, flags::FIRST, 0.0, &frame);
        l.act(&[0], &mut rng);
        l.observe(0, 0, 1.0, &frame);
        l.act(&[0], &mut rng);
        l.forget(0); // died with an action in flight: that step is lost, the first one stays
        assert_eq!(l.collected(), 1);
        l.observe(0, 0, 5.0, &frame); // a stale reply after the loss is ignored
        assert_eq!(l.collected(), 1);
        l.observe(0, flags::FIRST, 0.0, &frame);
        l.act(&[0], &mut rng);
        l.observe(0, flags::TRUNCATED, 2.0, &frame);
        let (_, ret) = l.advantages();
        let s = &l.tracks[0].steps;
        // Both steps end their segment without terminating: return = r + gamma V(s').
        let boot = tch::no_grad(|| {
            let x = l.obs_tensor(&[s[1].next_obs.as_slice()]);
            l.net.forward(&x).1.double_value(&[0]) as f32
        });
        assert!((ret[1] - (2.0 + 0.5 * boot)).abs() < 1e-5);
        assert_ne!(s[0].segment, s[1].segment);
    }

    #[test]
    fn updates_raise_the_probability_of_advantageous_actions() {
        // Reward = first action dimension: the mean must move up.
        let mut p = params(1.0);
        p.rollout = 32;
        p.lr = 3e-3;
        let mut l = OnPolicyLearner::new(&spec(), ObsShape::Pixels { side: 8 }, 1, p, 2, Device::Cpu);
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let frame = vec![80u8; 8 * 8 * 3];
        let mean0 = l.net.mean_action(&vec![80.0 / 255.0; 3 * 8 * 8])[0];
        for _ in 0..30 {
            for w in 0..2 {
                l.observe(w, flags::FIRST, 0.0, &frame);
            }
            while !l.ready() {
                for (w, a) in l.act(&[0, 1], &mut rng) {
                    l.observe(w, flags::TERMINATED, a[0] as f64, &frame);
                    l.observe(w, flags::FIRST, 0.0, &frame);
                }
            }
            l.update(&mut rng);
        }
        let mean1 = l.net.mean_action(&vec![80.0 / 255.0; 3 * 8 * 8])[0];
        assert!(mean1 > mean0 + 0.3, "{mean0} -> {mean1}");
    }
}
