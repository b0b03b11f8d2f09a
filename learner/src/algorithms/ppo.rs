//! PPO (Schulman et al. 2017): a Gaussian policy and V(s) on the front camera, one world
//! per actor, the learner choosing every action (central inference, `Stage::Directed`),
//! so each rollout holds the behaviour policy's exact log-probabilities. When every actor
//! has `ppo.rollout_steps` steps: GAE(lambda) advantages, normalised per minibatch, then
//! `ppo.epochs` passes of clipped-surrogate minibatch steps (`super::onpolicy`).

use adrl_common::config::Config;

use super::onpolicy::{OnPolicyMethod, OnPolicyParams, UpdateRule};

pub struct ClippedSurrogate;

impl UpdateRule for ClippedSurrogate {
    fn params(cfg: &Config) -> OnPolicyParams {
        let p = &cfg.ppo;
        OnPolicyParams {
            rollout: p.rollout_steps,
            epochs: p.epochs,
            minibatch: Some(p.minibatch_size),
            lr: p.lr,
            clip: Some(p.clip),
            gamma: cfg.returns.gamma,
            gae_lambda: p.gae_lambda,
            value_coef: p.value_coef,
            entropy_coef: p.entropy_coef,
            init_log_std: p.init_log_std,
            max_grad_norm: p.max_grad_norm,
            normalize_advantages: true,
        }
    }
}

pub type Ppo = OnPolicyMethod<ClippedSurrogate>;
