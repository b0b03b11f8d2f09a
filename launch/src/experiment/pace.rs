//! How long an experiment's remaining training will take, from the wall time of finished
//! runs of the same kind: a file of 24 runs of 5-20 minutes each says when it will be done.

use std::collections::HashMap;
use std::path::Path;

use adrl_common::config::{Algo, Config, Observation, Task};
use serde::Deserialize;

/// What makes two runs take about as long on one machine.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
struct RunKind {
    algo: Algo,
    variant: String,
    actors: usize,
    task: Task,
    observation: Observation,
    total_steps: u64,
}

impl RunKind {
    fn of(c: &Config) -> RunKind {
        RunKind {
            algo: c.run.algo,
            variant: c.run.variant.clone(),
            actors: c.run.actors,
            task: c.env.task,
            observation: c.env.observation,
            total_steps: c.run.total_steps,
        }
    }
}

/// The fields of a run's `summary.json` its pace is read from.
#[derive(Deserialize)]
struct TrainingTime {
    finished: bool,
    wall_seconds: f64,
    resumed_from_tick: Option<u64>,
}

/// Training seconds of the finished runs in some folders, by kind.
#[derive(Default)]
pub struct Pace {
    seconds: HashMap<RunKind, Vec<f64>>,
}

/// The training still to do: its estimated seconds, and how many runs the estimate covers.
pub struct TimeLeft {
    pub seconds: f64,
    pub timed: usize,
    pub untimed: usize,
}

impl Pace {
    /// Every finished run directly under any of `folders` (an experiment's runs, its
    /// archive). A run resumed from a checkpoint is left out: its `wall_seconds` counts
    /// only the part after the resume.
    pub fn measure(folders: &[&Path]) -> Pace {
        let mut pace = Pace::default();
        let runs = folders.iter().filter_map(|f| std::fs::read_dir(f).ok()).flatten().flatten();
        for dir in runs.map(|e| e.path()) {
            let Some(t) = std::fs::read(dir.join("summary.json"))
                .ok()
                .and_then(|b| serde_json::from_slice::<TrainingTime>(&b).ok())
                .filter(|t| t.finished && t.resumed_from_tick.is_none())
            else {
                continue;
            };
            if let Ok(c) = Config::load_run(&dir) {
                pace.seconds.entry(RunKind::of(&c)).or_default().push(t.wall_seconds);
            }
        }
        pace
    }

    /// The median training time of finished runs of `c`'s kind, if there is one.
    fn estimate(&self, c: &Config) -> Option<f64> {
        let mut s = self.seconds.get(&RunKind::of(c))?.clone();
        s.sort_by(f64::total_cmp);
        Some(s[s.len() / 2])
    }

    /// The time the runs of `to_train` will take, those of a kind it has timed.
    pub fn time_left<'a>(&self, to_train: impl Iterator<Item = &'a Config>) -> TimeLeft {
        let mut left = TimeLeft { seconds: 0.0, timed: 0, untimed: 0 };
        for c in to_train {
            match self.estimate(c) {
                Some(s) => {
                    left.seconds += s;
                    left.timed += 1;
                }
                None => left.untimed += 1,
            }
        }
        left
    }
}

impl std::fmt::Display for TimeLeft {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.timed + self.untimed == 0 {
            return write!(f, "nothing left to train");
        }
        if self.timed > 0 {
            let h = self.seconds / 3600.0;
            let (n, unit) = if h >= 1.0 { (h, "h") } else { (self.seconds / 60.0, "min") };
            write!(f, "{} to train, about {n:.1} {unit} at the pace of finished runs like them", runs(self.timed))?;
        }
        if self.untimed > 0 {
            let sep = if self.timed > 0 { "; " } else { "" };
            write!(f, "{sep}{} of a kind not timed yet", runs(self.untimed))?;
        }
        Ok(())
    }
}

fn runs(n: usize) -> String {
    if n == 1 { "1 run".into() } else { format!("{n} runs") }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn finished_run(root: &Path, name: &str, algo: &str, seconds: f64, resumed: Option<u64>) {
        let dir = root.join(name);
        std::fs::create_dir_all(&dir).unwrap();
        let c = Config::from_toml(&format!("[run]\nalgo = \"{algo}\"\nactors = 4\n"), "test").unwrap();
        std::fs::write(dir.join("config.toml"), c.to_toml()).unwrap();
        let summary = serde_json::json!({
            "finished": true, "wall_seconds": seconds, "resumed_from_tick": resumed, "tick": 10,
        });
        std::fs::write(dir.join("summary.json"), summary.to_string()).unwrap();
    }

    #[test]
    fn time_left_is_the_median_of_finished_runs_of_the_same_kind() {
        let root = std::env::temp_dir().join(format!("adrl-pace-test-{}", std::process::id()));
        finished_run(&root, "a", "adrl", 600.0, None);
        finished_run(&root, "b", "adrl", 900.0, None);
        finished_run(&root, "c", "adrl", 1200.0, None);
        // Resumed: its wall time is only the part after the resume.
        finished_run(&root, "d", "adrl", 10.0, Some(5000));
        let pace = Pace::measure(&[&root, &root.join("absent")]);
        std::fs::remove_dir_all(&root).unwrap();
        let adrl = Config::from_toml("[run]\nalgo = \"adrl\"\nactors = 4\n", "test").unwrap();
        let mut ddpg = adrl.clone();
        ddpg.run.algo = Algo::Ddpg;
        let mut other_budget = adrl.clone();
        other_budget.run.total_steps *= 2;
        let left = pace.time_left([&adrl, &adrl, &ddpg, &other_budget].into_iter());
        assert_eq!((left.seconds, left.timed, left.untimed), (1800.0, 2, 2));
        assert_eq!(
            left.to_string(),
            "2 runs to train, about 30.0 min at the pace of finished runs like them; 2 runs of a kind not timed yet"
        );
        assert_eq!(pace.time_left(std::iter::empty()).to_string(), "nothing left to train");
    }
}
