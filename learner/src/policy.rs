//! A trained run's deterministic policy, loaded from its checkpoint, for `adrl eval`: the
//! same method the learner trained (built by the registry), acting without exploration
//! noise on the cameras its actors used.

use std::path::Path;

use adrl_common::config::Config;
use adrl_common::envs::MultiViewEnv;
use anyhow::{Context, Result};
use tch::Device;

use crate::algorithms::{self, Method};
use crate::checkpoint::{self, Compatibility, Snapshot};

pub struct TrainedPolicy {
    pub cfg: Config,
    /// Which of the run's saved networks these are.
    pub snapshot: Snapshot,
    method: Box<dyn Method>,
}

impl TrainedPolicy {
    /// Load `run_dir/config.toml` and the networks of `snapshot` (the final or best policy).
    pub fn load(run_dir: &Path, snapshot: Snapshot) -> Result<TrainedPolicy> {
        let cfg_path = run_dir.join("config.toml");
        if !cfg_path.exists() {
            anyhow::bail!(
                "{} is not a run folder (no config.toml); pass the folder `adrl train` wrote",
                run_dir.display()
            );
        }
        let cfg = Config::load_run(run_dir)?;
        tch::set_num_threads(1);
        let task = MultiViewEnv::new(&cfg, &[])?.shape();
        // Evaluation needs no replay: keep the allocations small.
        let mut build_cfg = cfg.clone();
        build_cfg.ddpg.replay_capacity = build_cfg.ddpg.batch_size.max(2);
        let mut method = algorithms::build(&build_cfg, task, Device::Cpu)?;
        let compat = Compatibility::of(&cfg, task.action_dim);
        checkpoint::load::<serde_json::Value>(snapshot, run_dir, &compat, method.as_mut())
            .with_context(|| format!("loading the trained networks of {}", run_dir.display()))?;
        Ok(TrainedPolicy { cfg, snapshot, method })
    }

    /// Cameras the policy looks at, in the order `act` expects their observations.
    pub fn cameras(&self) -> Vec<usize> {
        algorithms::distinct_cameras(&self.cfg)
    }

    /// The deterministic action for one observation per camera (CHW floats), and the
    /// attention weights where the algorithm has them (ADRL).
    pub fn act(&self, obs: &[Vec<f32>]) -> (Vec<f32>, Vec<f64>) {
        let (a, p) = self.method.act_deterministic(obs);
        (a.into_iter().map(|x| x.clamp(-1.0, 1.0)).collect(), p)
    }
}
