//! The ADRL learner: replay, DDPG for the workers and the global network, the attention
//! (eq:pool) and deviation penalty (eq:r_c, eq:delta0), the two-stage schedule, the
//! baselines (combination rules, FT-COMB, PPO/A3C), the trained policies `adrl eval` runs,
//! and the runtime that drives the actors over iceoryx2.
pub mod algorithms;
pub mod attention;
pub mod checkpoint;
pub mod combine;
pub mod device;
pub mod evaluation;
pub mod policy;
pub mod records;
pub mod replay;
pub mod runtime;
pub mod schedule;
pub mod td3;
pub mod tensorboard;
pub mod training;
