//! The lines of a run's metrics files, one serde struct per kind: the learner writes them,
//! and the report, the plots, the benchmark and the tests read them through the same
//! structs (fields added later read as their defaults from older runs).
//! - `metrics/episodes.jsonl`: `EpisodeLine`, one per finished episode;
//! - `metrics/train.jsonl`: `ProgressLine`, one per `run.log_every` ticks;
//! - `metrics/eval.jsonl`: `EvaluationLine` (`crate::evaluation`), one per in-training
//!   evaluation.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

pub use crate::evaluation::EvaluationLine;
pub use crate::runtime::CpuShares;
use crate::training::Diagnostics;

/// One finished episode: a worker's own (workers' stage) or the global policy's (lockstep).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeLine {
    pub tick: u64,
    /// Environment steps of the run when the episode ended (older runs logged ticks only).
    #[serde(default)]
    pub env_steps: Option<u64>,
    /// "worker<w>" or "global".
    pub who: String,
    /// "workers" or "global".
    #[serde(default)]
    pub stage: String,
    #[serde(default)]
    pub iteration: Option<usize>,
    #[serde(rename = "return")]
    pub ret: f64,
    /// The return of r^c (eq:r_c) for the global policy's episodes.
    #[serde(default)]
    pub return_c: Option<f64>,
    pub length: u64,
    #[serde(default)]
    pub time: f64,
    #[serde(default)]
    pub distance: f64,
    #[serde(default)]
    pub terminated: bool,
}

impl EpisodeLine {
    /// Where the episode ended: its environment step, or its tick in runs before steps.
    pub fn step(&self) -> u64 {
        self.env_steps.unwrap_or(self.tick)
    }
}

/// Where the tick loop's time went in a progress window, as shares of its wall time.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TimeShares {
    pub waiting_for_actors: f64,
    pub waiting_for_updates: f64,
    pub training: f64,
}

/// One progress window (`run.log_every` ticks): counters at its end, rates over it, and the
/// method's own numbers (exploration, attention, losses, replays, critics' diagnostics).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ProgressLine {
    pub tick: u64,
    #[serde(default)]
    pub env_steps: u64,
    pub updates: u64,
    /// The schedule's iteration and stage at the window's end (methods with a schedule).
    #[serde(default)]
    pub iteration: Option<usize>,
    #[serde(default)]
    pub lockstep: Option<bool>,
    pub ticks_per_s: f64,
    pub updates_per_s: f64,
    #[serde(default)]
    pub live: u32,
    #[serde(default)]
    pub time_shares: TimeShares,
    #[serde(default)]
    pub cpu: Option<CpuShares>,
    /// Mean return of the last 20 episodes.
    #[serde(default)]
    pub mean_return: f64,
    #[serde(default)]
    pub eps: Vec<f64>,
    #[serde(default)]
    pub attention: Vec<f64>,
    #[serde(default)]
    pub attention_g: Vec<f64>,
    /// Mean delta(A_k) (eq:delta0) over the window's lockstep steps.
    #[serde(default)]
    pub deviation: f64,
    #[serde(default)]
    pub losses: BTreeMap<String, f64>,
    #[serde(default)]
    pub worker_replay: Vec<usize>,
    #[serde(default)]
    pub global_replay: usize,
    #[serde(default)]
    pub param_version: u64,
    /// Per network ("net", "global", "worker<w>"): Q against the return that followed, and
    /// the actor's saturation.
    #[serde(default)]
    pub diagnostics: BTreeMap<String, Diagnostics>,
}

/// Every line of a JSON-lines file as `T`. A last line without its newline is being written
/// by a running learner: it is left for the next read. A broken line elsewhere is an error
/// naming the file, the line and the fix.
pub fn read_lines<T: for<'de> Deserialize<'de>>(path: &std::path::Path) -> anyhow::Result<Vec<T>> {
    use anyhow::Context;
    let text = std::fs::read_to_string(path).with_context(|| {
        format!("cannot read {}; is this a run folder that has trained for a while?", path.display())
    })?;
    let lines: Vec<&str> = text.lines().collect();
    let being_written = (!text.ends_with('\n')).then(|| lines.len().saturating_sub(1));
    lines
        .iter()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .filter_map(|(i, l)| match serde_json::from_str(l) {
            Ok(v) => Some(Ok(v)),
            Err(_) if Some(i) == being_written => None,
            Err(e) => {
                let what = if serde_json::from_str::<serde_json::Value>(l).is_err() {
                    "not JSON"
                } else {
                    "not a line of this file"
                };
                Some(Err(anyhow::anyhow!("{} line {}: {what} ({e}); delete or mend that line", path.display(), i + 1)))
            }
        })
        .collect()
}
