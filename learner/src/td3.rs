//! TD3 (Fujimoto, van Hoof and Meger 2018, "Addressing Function Approximation Error in
//! Actor-Critic Methods") as an option of DDPG's and D3PG's network (`ddpg.td3`): the three
//! changes it makes to Lillicrap et al.'s update, nothing else.
//! - Clipped double Q: a second critic Q2 with its own target; both critics learn the TD
//!   target y = r + gamma (1 - d) min(Q1'(s', a~), Q2'(s', a~)).
//! - Target policy smoothing: a~ = clip(mu'(s') + clip(N(0, sigma^2), -c, c), -1, 1).
//! - Delayed policy updates: the actor, and every target, once per `policy_delay` critic
//!   updates.
//!
//! Q1 is the worker's own critic (`WorkerNet`, the one the actors and the diagnostics read);
//! Q2 lives here, on the learner only. Q2 reads the encoder's features detached: the
//! encoder belongs to Q1's loss, as in the worker (with state observations there is none).

use std::collections::HashMap;

use adrl_common::nets::{Adam, EnsembleMlp, NetSpec, flatten_variables, soft_update, sorted_variables};
use tch::{Device, Tensor, nn};

/// `ddpg.td3_*`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Td3Settings {
    pub target_noise: f64,
    pub noise_clip: f64,
    pub policy_delay: u64,
}

impl Td3Settings {
    /// The settings of `cfg` when `ddpg.td3` is on.
    pub fn of(d: &adrl_common::config::DdpgConfig) -> Option<Td3Settings> {
        d.td3.then_some(Td3Settings {
            target_noise: d.td3_target_noise,
            noise_clip: d.td3_noise_clip,
            policy_delay: d.td3_policy_delay,
        })
    }
}

/// The second critic of N stacked workers, its target and its optimiser.
pub struct TwinCritic {
    pub settings: Td3Settings,
    vs: nn::VarStore,
    flat: Tensor,
    q: EnsembleMlp,
    target_vs: nn::VarStore,
    target_flat: Tensor,
    target_q: EnsembleMlp,
    opt: Adam,
    /// The actors' losses [N] of the last update that stepped them (zeros before the first).
    pub last_actor_losses: Tensor,
}

impl TwinCritic {
    pub fn new(spec: &NetSpec, members: usize, device: Device, critic_lr: f64, settings: Td3Settings) -> TwinCritic {
        let input = spec.feature_dim() + spec.action_dim;
        let build = |vs: &nn::VarStore| EnsembleMlp::new(&(vs.root() / "q2"), members as i64, input, &spec.fc, 1);
        let (vs, target_vs) = (nn::VarStore::new(device), nn::VarStore::new(device));
        let (q, target_q) = (build(&vs), build(&target_vs));
        let (flat, target_flat) = (flatten_variables(&vs), flatten_variables(&target_vs));
        tch::no_grad(|| target_flat.shallow_clone().copy_(&flat));
        let opt = Adam::new(&flat, sorted_variables(&vs, ""), critic_lr);
        let last_actor_losses = Tensor::zeros([members as i64], (tch::Kind::Float, device));
        TwinCritic { settings, vs, flat, q, target_vs, target_flat, target_q, opt, last_actor_losses }
    }

    /// Q2(z, a): [N, B, 1].
    pub fn q(&self, z: &Tensor, action: &Tensor) -> Tensor {
        self.q.forward(&Tensor::cat(&[z, action], 2))
    }

    /// Q2'(z', a'): [N, B, 1].
    pub fn target_q(&self, z_next: &Tensor, action: &Tensor) -> Tensor {
        self.target_q.forward(&Tensor::cat(&[z_next, action], 2))
    }

    /// TD3's target action from the target actor's a' = mu'(s') [N, B, A].
    pub fn smoothed(&self, target_action: &Tensor) -> Tensor {
        let s = self.settings;
        let noise = (target_action.randn_like() * s.target_noise).clamp(-s.noise_clip, s.noise_clip);
        (target_action + noise).clamp(-1.0, 1.0)
    }

    /// Critic updates so far (Adam's step count, which checkpoints keep).
    pub fn critic_updates(&self) -> i64 {
        self.opt.steps
    }

    /// Whether the update after `critic_updates` critic steps also steps the actor.
    pub fn actor_due(&self) -> bool {
        self.critic_updates() % self.settings.policy_delay as i64 == 0
    }

    pub fn zero_grad(&mut self) {
        self.opt.zero_grad();
    }

    pub fn step(&mut self) {
        self.opt.step();
    }

    pub fn soft_update(&self, tau: f64) {
        soft_update(&self.target_flat, &self.flat, tau);
    }

    /// Q2, its target and its Adam state under `prefix` (checkpoints).
    pub fn named_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = self.named_variables(prefix);
        out.extend(self.opt.state(&format!("{prefix}.opt")));
        out
    }

    /// Q2's and its target's variables under `prefix`.
    fn named_variables(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = sorted_variables(&self.vs, &format!("{prefix}.net."));
        out.extend(sorted_variables(&self.target_vs, &format!("{prefix}.target.")));
        out
    }

    pub fn load_named(&mut self, prefix: &str, saved: &HashMap<String, Tensor>) -> anyhow::Result<()> {
        crate::training::copy_saved(self.named_variables(prefix), saved)?;
        self.opt.load_state(&format!("{prefix}.opt"), saved)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::training::{GroupBatch, Workers};
    use adrl_common::nets::NetInput;
    use tch::Kind;

    fn spec() -> NetSpec {
        NetSpec {
            input: NetInput::Vector { dim: 5 },
            conv_strides: vec![],
            conv_filters: 1,
            conv_kernel: 1,
            bottleneck: 0,
            vector_encoder: vec![],
            fc: vec![16, 16],
            action_dim: 2,
            input_norm: false,
        }
    }

    fn settings(target_noise: f64) -> Td3Settings {
        Td3Settings { target_noise, noise_clip: 0.5, policy_delay: 2 }
    }

    fn td3_workers(target_noise: f64) -> Workers {
        Workers::new(&spec(), 1, Device::Cpu, 1e-3, 1e-3).with_td3(Some(settings(target_noise)), 1e-3)
    }

    /// A one-member batch of 8 random transitions.
    fn batch() -> GroupBatch {
        tch::manual_seed(7);
        let ones = Tensor::ones([1, 8, 1], (Kind::Float, Device::Cpu));
        GroupBatch {
            obs: vec![Tensor::randn([8, 5], (Kind::Float, Device::Cpu))],
            next_obs: vec![Tensor::randn([8, 5], (Kind::Float, Device::Cpu))],
            action: Tensor::rand([1, 8, 2], (Kind::Float, Device::Cpu)) * 2.0 - 1.0,
            reward: Tensor::randn([1, 8, 1], (Kind::Float, Device::Cpu)),
            terminated: ones.zeros_like(),
            live: ones.shallow_clone(),
            both_live: ones,
        }
    }

    fn moved(before: &Tensor, after: &Tensor) -> bool {
        (before - after).abs().max().double_value(&[]) > 0.0
    }

    #[test]
    fn both_critics_step_every_update_and_the_actor_and_the_targets_every_second() {
        let mut w = td3_workers(0.2);
        let b = batch();
        for k in 1..=4 {
            let twin = w.td3.as_ref().unwrap();
            let before = [&w.net.critic_flat, &twin.flat, &w.net.actor_flat, &w.target.actor_flat, &twin.target_flat]
                .map(|t| t.copy());
            w.update(&b, 0.99, 0.01, None);
            let twin = w.td3.as_ref().unwrap();
            let after = [&w.net.critic_flat, &twin.flat, &w.net.actor_flat, &w.target.actor_flat, &twin.target_flat];
            assert!(moved(&before[0], after[0]) && moved(&before[1], after[1]), "update {k}: a critic held still");
            let actor_step = k % 2 == 0;
            for (name, i) in [("the actor", 2), ("the target actor", 3), ("Q2's target", 4)] {
                assert_eq!(moved(&before[i], after[i]), actor_step, "update {k}: {name}");
            }
        }
    }

    #[test]
    fn the_critics_learn_the_smaller_target_critic_at_the_target_action() {
        // Without smoothing noise the target is deterministic: check Q1's loss against it.
        let mut w = td3_workers(0.0);
        let b = batch();
        let expected = tch::no_grad(|| {
            let twin = w.td3.as_ref().unwrap();
            let z_next = w.target.features(&b.next_obs);
            let a_next = w.target.act(&z_next);
            let q_next = w.target.q(&z_next, &a_next).minimum(&twin.target_q(&z_next, &a_next));
            let y = &b.reward + q_next * 0.99;
            (w.net.q(&w.net.features(&b.obs), &b.action) - y).square().mean(Kind::Float).double_value(&[])
        });
        let reported = w.update(&b, 0.99, 0.01, None)[0].critic;
        assert!((reported - expected).abs() < 1e-5, "{reported} against {expected}");
    }

    #[test]
    fn the_smoothed_target_action_stays_within_the_clip_of_mu_and_the_bounds() {
        let twin = TwinCritic::new(&spec(), 1, Device::Cpu, 1e-3, Td3Settings { target_noise: 5.0, ..settings(0.0) });
        let a = Tensor::rand([1, 1000, 2], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        let s = twin.smoothed(&a);
        assert!((&s - &a).abs().max().double_value(&[]) <= 0.5 + 1e-6);
        assert!(s.abs().max().double_value(&[]) <= 1.0);
        assert!(moved(&s, &a), "no noise at all");
    }

    #[test]
    fn a_checkpoint_holds_the_second_critic_and_restores_it() {
        let mut w = td3_workers(0.2);
        let b = batch();
        w.update(&b, 0.99, 0.01, None);
        let saved: HashMap<String, Tensor> =
            w.named_tensors("workers").into_iter().map(|(n, t)| (n, t.copy())).collect();
        assert!(saved.keys().any(|n| n.starts_with("workers.td3.net.")), "{:?}", saved.keys());
        let mut fresh = td3_workers(0.2);
        fresh.load_named("workers", &saved).unwrap();
        let (a, b) = (w.td3.as_ref().unwrap(), fresh.td3.as_ref().unwrap());
        assert!(!moved(&a.flat, &b.flat) && !moved(&a.target_flat, &b.target_flat));
        assert_eq!(a.critic_updates(), b.critic_updates());
        // A DDPG checkpoint has no second critic: TD3 refuses it in one line.
        let plain: HashMap<String, Tensor> =
            Workers::new(&spec(), 1, Device::Cpu, 1e-3, 1e-3).named_tensors("workers").into_iter().collect();
        let err = td3_workers(0.2).load_named("workers", &plain).unwrap_err().to_string();
        assert!(err.contains("td3"), "{err}");
    }
}
