//! A trained run's deterministic policy, loaded from its checkpoint, for `adrl eval`: the
//! same networks the learner trained, acting without exploration noise on the views the
//! algorithm uses.

use std::path::Path;

use adrl_common::config::{Algo, Config};
use adrl_common::envs::MultiViewEnv;
use anyhow::{Context, Result};
use tch::Device;

use crate::checkpoint::{self, Compatibility};
use crate::combine;
use crate::networks::Networks;

pub struct TrainedPolicy {
    pub cfg: Config,
    nets: Networks,
}

impl TrainedPolicy {
    /// Load `run_dir/config.toml` and the run's checkpoint.
    pub fn load(run_dir: &Path) -> Result<TrainedPolicy> {
        let cfg_path = run_dir.join("config.toml");
        if !cfg_path.exists() {
            anyhow::bail!(
                "{} is not a run folder (no config.toml); pass the folder `adrl train` wrote",
                run_dir.display()
            );
        }
        let cfg = Config::load(Some(&cfg_path), &[])?;
        tch::set_num_threads(1);
        let action_dim = MultiViewEnv::new(&cfg, &[])?.action_dim();
        let mut nets = Networks::new(&cfg, action_dim, Device::Cpu);
        let compat = Compatibility::of(&cfg, action_dim);
        checkpoint::load::<serde_json::Value>(run_dir, &compat, &mut nets)
            .with_context(|| format!("loading the trained networks of {}", run_dir.display()))?;
        Ok(TrainedPolicy { cfg, nets })
    }

    /// Cameras the policy looks at, in the order `act` expects their observations.
    pub fn cameras(&self) -> Vec<usize> {
        if self.cfg.run.algo.single_view() { vec![0] } else { (0..self.cfg.run.actors).collect() }
    }

    /// The deterministic action for one observation per camera (CHW floats), and the
    /// attention weights where the algorithm has them (ADRL).
    pub fn act(&self, obs: &[Vec<f32>]) -> (Vec<f32>, Vec<f64>) {
        let algo = self.cfg.run.algo;
        let (a, p) = match algo {
            Algo::Ppo | Algo::A3c => {
                (self.nets.onpolicy.as_ref().expect("on-policy net").net.mean_action(&obs[0]), vec![])
            }
            Algo::Ddpg | Algo::D3pg => (self.nets.workers[0].net.evaluate(&obs[0]).1, vec![]),
            _ => {
                let evals: Vec<(Vec<f32>, Vec<f32>, f32)> =
                    self.nets.workers.iter().zip(obs).map(|(w, o)| w.net.evaluate(o)).collect();
                let live = vec![true; evals.len()];
                match (combine::rule_of(algo), &self.nets.global) {
                    (Some(rule), _) => {
                        let actions: Vec<Vec<f32>> = evals.iter().map(|e| e.1.clone()).collect();
                        (rule(&actions, &live), vec![])
                    }
                    (None, Some(global)) => {
                        let features: Vec<Vec<f32>> = evals.iter().map(|e| e.0.clone()).collect();
                        let f: Vec<f64> = evals.iter().map(|e| e.2 as f64).collect();
                        let (a, p) = global.act(&features, &f, &live);
                        (a, if algo == Algo::Adrl { p } else { vec![] })
                    }
                    (None, None) => unreachable!("multi-view algorithm without a way to combine the views"),
                }
            }
        };
        (a.into_iter().map(|x| x.clamp(-1.0, 1.0)).collect(), p)
    }
}
