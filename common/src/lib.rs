//! What the ADRL actor and learner processes share, one crate per layer below them,
//! re-exported here so that both import one name:
//!
//! - `config` (`adrl-config`, serde and TOML only): typed hyper-parameters, the one source
//!   of truth (TOML under `configs/`).
//! - `protocol` (`adrl-protocol`, iceoryx2 and zenoh): every message layout and service, and
//!   the transport traits both ends use.
//! - `envs` (`adrl-envs`, MuJoCo): the multi-view tasks and frame processing; `profile`,
//!   what a thread's work costs, phase by phase (CPU and wall).
//! - `nets` (`adrl-nets`, tch): the workers' networks.
//! - `exploration` (here): how every off-policy method explores, in the actor and the
//!   learner.
pub use adrl_config as config;
pub use adrl_envs as envs;
pub use adrl_envs::profile;
pub use adrl_nets as nets;
pub use adrl_protocol as protocol;
pub mod exploration;
