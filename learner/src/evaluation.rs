//! Episodes of a deterministic policy in one process: one MuJoCo world observed through
//! every camera the policy uses. `adrl eval` runs the paper's protocol with it; the learner
//! runs it every `eval.every_steps` environment steps during training.

use adrl_common::envs::MultiViewEnv;
use anyhow::Result;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpisodeResult {
    #[serde(rename = "return")]
    pub ret: f64,
    /// Simulated seconds until termination (or the time limit).
    pub time: f64,
    /// Metres moved forward (Ant-Maze: towards the goal) until then.
    pub distance: f64,
    pub length: u64,
    pub terminated: bool,
}

/// One line of `metrics/eval.jsonl`: an in-training evaluation of the deterministic policy
/// (`eval.during_training_episodes` episodes every `eval.every_steps`). The learner writes
/// it, reports and tests read it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvaluationLine {
    pub env_steps: u64,
    /// The step the evaluation was due at (the first tick at or past it may overshoot by a
    /// few steps); seeds of one experiment share these.
    #[serde(default)]
    pub due_step: u64,
    #[serde(default)]
    pub tick: u64,
    #[serde(default)]
    pub updates: u64,
    pub episodes: usize,
    pub mean_return: f64,
    pub std_return: f64,
    #[serde(default)]
    pub returns: Vec<f64>,
    /// Each episode's distance (m; Car-Track: along the track, laps = distance / length).
    #[serde(default)]
    pub distances: Vec<f64>,
    pub mean_length: f64,
    pub mean_time: f64,
    pub mean_distance: f64,
    /// Share of action components at the bounds (|a| > 0.99).
    #[serde(default)]
    pub saturated_actions: f64,
    /// Mean attention weight of each view (ADRL; empty otherwise).
    #[serde(default)]
    pub attention: Vec<f64>,
    /// Wall time of the episodes (s): what the evaluation added to the run's.
    #[serde(default)]
    pub wall_seconds: f64,
}

/// What a batch of episodes showed besides the episodes themselves.
#[derive(Debug, Clone, Default)]
pub struct PolicyStats {
    /// Mean attention weight of each view over all steps (empty without attention).
    pub attention: Vec<f64>,
    /// Fraction of action components at the bounds (|a| > 0.99).
    pub saturated_actions: f64,
    /// Per action component, over all steps: what the policy does with each control.
    pub per_component: ActionComponents,
}

/// Per action component over a batch of steps: which way each control is held, and how
/// often at each bound (e.g. Car-Track's acceleration, braking, steering).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ActionComponents {
    pub mean: Vec<f64>,
    /// Share of steps with the component at +1 (> 0.99) ...
    pub at_upper: Vec<f64>,
    /// ... and at -1 (< -0.99).
    pub at_lower: Vec<f64>,
}

impl ActionComponents {
    fn add(&mut self, a: &[f32]) {
        if self.mean.is_empty() {
            *self = ActionComponents {
                mean: vec![0.0; a.len()],
                at_upper: vec![0.0; a.len()],
                at_lower: vec![0.0; a.len()],
            };
        }
        for (i, &x) in a.iter().enumerate() {
            self.mean[i] += x as f64;
            self.at_upper[i] += f64::from(u8::from(x > 0.99));
            self.at_lower[i] += f64::from(u8::from(x < -0.99));
        }
    }

    /// Sums over `steps` steps into means and shares.
    fn averaged(mut self, steps: usize) -> ActionComponents {
        for v in [&mut self.mean, &mut self.at_upper, &mut self.at_lower] {
            v.iter_mut().for_each(|x| *x /= steps.max(1) as f64);
        }
        self
    }
}

/// Mean and sample standard deviation (n - 1: over 3 seeds the population form would
/// understate the spread by a fifth); one value has std 0.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1).max(1) as f64;
    (m, var.sqrt())
}

/// A deterministic policy: one observation stack per camera -> (action, attention weights).
pub type PolicyFn<'a> = &'a dyn Fn(&[Vec<f32>]) -> (Vec<f32>, Vec<f64>);

/// Play `episodes` episodes, reset with seeds `seed`, `seed + 1`, ...: each step the policy
/// gets one observation stack per camera of `env` and returns (action, attention weights).
/// `progress` is called after every episode with the results so far.
pub fn play_episodes(
    env: &mut MultiViewEnv,
    episodes: usize,
    seed: u64,
    views: usize,
    policy: PolicyFn,
    mut progress: impl FnMut(&[EpisodeResult]),
) -> Result<(Vec<EpisodeResult>, PolicyStats)> {
    let mut results = Vec::with_capacity(episodes);
    let mut attention_sum = vec![0.0; views];
    let mut attention_n = 0usize;
    let (mut saturated, mut components) = (0usize, 0usize);
    let (mut per_component, mut steps) = (ActionComponents::default(), 0usize);
    for e in 0..episodes {
        env.reset(seed + e as u64)?;
        let mut ret = 0.0;
        let mut length = 0;
        loop {
            let obs: Vec<Vec<f32>> = (0..views).map(|i| env.observation(i)).collect();
            let (a, p) = policy(&obs);
            if !p.is_empty() {
                attention_sum.iter_mut().zip(&p).for_each(|(s, x)| *s += x);
                attention_n += 1;
            }
            saturated += a.iter().filter(|x| x.abs() > 0.99).count();
            components += a.len();
            per_component.add(&a);
            steps += 1;
            let out = env.step(&a)?;
            ret += out.reward;
            length += 1;
            if out.done() {
                results.push(EpisodeResult {
                    ret,
                    time: out.time,
                    distance: out.distance,
                    length,
                    terminated: out.terminated,
                });
                break;
            }
        }
        progress(&results);
    }
    let stats = PolicyStats {
        attention: attention_sum.iter().map(|s| s / attention_n.max(1) as f64).filter(|_| attention_n > 0).collect(),
        saturated_actions: saturated as f64 / components.max(1) as f64,
        per_component: per_component.averaged(steps),
    };
    Ok((results, stats))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_components_are_averaged_per_component() {
        let mut c = ActionComponents::default();
        c.add(&[1.0, -1.0, 0.0]);
        c.add(&[1.0, 0.0, -1.0]);
        let c = c.averaged(2);
        assert_eq!(c.mean, [1.0, -0.5, -0.5]);
        assert_eq!(c.at_upper, [1.0, 0.0, 0.0]);
        assert_eq!(c.at_lower, [0.0, 0.5, 0.5]);
        assert_eq!(ActionComponents::default().averaged(0), ActionComponents::default());
    }
}
