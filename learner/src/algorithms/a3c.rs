//! A3C (Mnih et al. 2016): advantage actor-critic with n-step returns, a Gaussian policy
//! and V(s) on the front camera, one world per actor. A central learner receives every
//! actor's experience and applies it synchronously, which is A3C's A2C form: when every
//! actor has `a3c.n_steps` steps, one gradient step on the whole rollout. In terms of the
//! shared on-policy update (`super::onpolicy`): lambda = 1 (n-step returns), one epoch,
//! one batch, no clipping, so the surrogate ratio * A has exactly A3C's gradient
//! A * grad log pi.

use adrl_common::config::Config;

use super::onpolicy::{OnPolicyMethod, OnPolicyParams, UpdateRule};

pub struct NStepPolicyGradient;

impl UpdateRule for NStepPolicyGradient {
    fn params(cfg: &Config) -> OnPolicyParams {
        let a = &cfg.a3c;
        OnPolicyParams {
            rollout: a.n_steps,
            epochs: 1,
            minibatch: None,
            lr: a.lr,
            clip: None,
            gamma: cfg.returns.gamma,
            gae_lambda: 1.0,
            value_coef: a.value_coef,
            entropy_coef: a.entropy_coef,
            init_log_std: a.init_log_std,
            max_grad_norm: a.max_grad_norm,
            normalize_advantages: false,
        }
    }
}

pub type A3c = OnPolicyMethod<NStepPolicyGradient>;
