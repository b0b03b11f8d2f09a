//! What the ADRL actor and learner processes share.
//!
//! - `config`: typed hyper-parameters, the one source of truth (TOML under `configs/`):
//!   the `adrl-config` crate (serde and TOML only), re-exported here.
//! - `envs`: the multi-view MuJoCo tasks and frame processing.
//! - `exploration`: how every off-policy method explores, in the actor and the learner.
//! - `profile`: what a thread's work costs, phase by phase (CPU and wall).
pub use adrl_config as config;
pub mod envs;
pub mod exploration;
pub mod nets;
pub mod profile;
pub mod protocol;
