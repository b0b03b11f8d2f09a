//! D3PG (Barth-Maron et al. 2018, the distributed DDPG the paper compares with): N actors,
//! each stepping its own world through the front camera with its own exploration noise,
//! feed one replay memory that trains one DDPG network, whose parameters every actor runs.
//!
//! That is exactly `Ddpg` run with `run.actors = N`: its replay is one ring per actor,
//! sampled as one memory (a transition comes from a ring in proportion to its size), so
//! frame stacks never mix two actors' episodes. The paper's D3PG uses the same number of
//! workers as ADRL (4).

pub type D3pg = super::ddpg::Ddpg;
