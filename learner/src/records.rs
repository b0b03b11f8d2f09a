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

/// serde_json writes a NaN or infinite f64 as null: read such a null back as NaN, so that a
/// diverged critic's numbers never make its run's metrics unreadable.
pub fn f64_or_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// `f64_or_nan` for every element of a list.
pub fn vec_f64_or_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    Ok(Vec::<Option<f64>>::deserialize(d)?.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect())
}

/// `f64_or_nan` for every value of a map.
pub fn map_f64_or_nan<'de, D, K>(d: D) -> Result<BTreeMap<K, f64>, D::Error>
where
    D: serde::Deserializer<'de>,
    K: Deserialize<'de> + Ord,
{
    Ok(BTreeMap::<K, Option<f64>>::deserialize(d)?.into_iter().map(|(k, v)| (k, v.unwrap_or(f64::NAN))).collect())
}

/// Whose network a loss belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum LossNet {
    /// The one network of DDPG, D3PG, FT-COMB, PPO and A3C.
    Single,
    /// Worker w of ACT-* and ADRL.
    Worker(usize),
    /// ADRL's global network (attention, mu^c, Q^c).
    Global,
}

/// Which number of an update it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum LossTerm {
    Critic,
    Actor,
    /// PPO's and A3C's update statistics.
    Policy,
    Value,
    Entropy,
    ApproxKl,
    ClipFraction,
}

impl LossTerm {
    const ALL: [LossTerm; 7] = [
        LossTerm::Critic,
        LossTerm::Actor,
        LossTerm::Policy,
        LossTerm::Value,
        LossTerm::Entropy,
        LossTerm::ApproxKl,
        LossTerm::ClipFraction,
    ];

    fn name(self) -> &'static str {
        match self {
            LossTerm::Critic => "critic",
            LossTerm::Actor => "actor",
            LossTerm::Policy => "policy",
            LossTerm::Value => "value",
            LossTerm::Entropy => "entropy",
            LossTerm::ApproxKl => "approx_kl",
            LossTerm::ClipFraction => "clip_fraction",
        }
    }
}

/// A key of `losses` in `train.jsonl` (and a TensorBoard tag under `train/losses/`):
/// "critic", "worker2_actor", "global_critic", "entropy".
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct LossKey {
    pub net: LossNet,
    pub term: LossTerm,
}

impl LossKey {
    pub fn single(term: LossTerm) -> LossKey {
        LossKey { net: LossNet::Single, term }
    }
    pub fn worker(w: usize, term: LossTerm) -> LossKey {
        LossKey { net: LossNet::Worker(w), term }
    }
    pub fn global(term: LossTerm) -> LossKey {
        LossKey { net: LossNet::Global, term }
    }
}

impl std::fmt::Display for LossKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.net {
            LossNet::Single => write!(f, "{}", self.term.name()),
            LossNet::Worker(w) => write!(f, "worker{w}_{}", self.term.name()),
            LossNet::Global => write!(f, "global_{}", self.term.name()),
        }
    }
}

impl std::str::FromStr for LossKey {
    type Err = String;
    fn from_str(s: &str) -> Result<LossKey, String> {
        let term = |t: &str| LossTerm::ALL.into_iter().find(|x| x.name() == t);
        let worker = |rest: &str| {
            let (w, t) = rest.split_once('_')?;
            Some(LossKey::worker(w.parse().ok()?, term(t)?))
        };
        s.strip_prefix("global_")
            .and_then(term)
            .map(LossKey::global)
            .or_else(|| s.strip_prefix("worker").and_then(worker))
            .or_else(|| term(s).map(LossKey::single))
            .ok_or_else(|| format!("'{s}' is not a loss of any method"))
    }
}

impl Serialize for LossKey {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for LossKey {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<LossKey, D::Error> {
        String::deserialize(d)?.parse().map_err(serde::de::Error::custom)
    }
}

/// What makes a myopic critic or a saturated actor visible in any run: on stored
/// transitions of finished episodes, the critic's mean Q(s, a) of the stored action against
/// the mean discounted return that followed, and the policy's actions on those states: the
/// share of components at the bounds (|a| > 0.99), the share past `training::DEAD_TANH` (no gradient
/// at all) and the mean |pre-tanh| value.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
// Archived runs before `dead` (and `pre_tanh`) existed read with those at 0.
#[serde(default)]
pub struct Diagnostics {
    #[serde(deserialize_with = "f64_or_nan")]
    pub q: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub mc_return: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub saturated: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub pre_tanh: f64,
    /// Share of components with |u| > `DEAD_TANH`: an actor's critic cannot move them
    /// (NaN from runs older than the measure).
    #[serde(default = "not_measured", deserialize_with = "f64_or_nan")]
    pub dead: f64,
}

fn not_measured() -> f64 {
    f64::NAN
}

/// What one window used, in CPU seconds per wall second (1.0 = one core all the time).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CpuShares {
    /// The cores `machine_busy` is a share of: those `/proc/stat` counts, not this thread's
    /// affinity (a pinned tick loop would read 1 of 2).
    pub cores: usize,
    /// Busy share of all cores (0..=1), from every process on the machine; the
    /// hypervisor's `steal` included (the guest could not run then either).
    pub machine_busy: Option<f64>,
    /// Share of all cores' time (0..=1) the hypervisor gave to other guests while this
    /// machine had work (`/proc/stat`'s steal): on a shared VM, the part of a slow window
    /// that is not the run's doing. Absent in lines written before it was recorded.
    #[serde(default)]
    pub steal: Option<f64>,
    /// Cores' worth taken by this process.
    pub learner: Option<f64>,
    /// Cores' worth taken by the thread that made the marks (the tick loop).
    pub tick_loop: Option<f64>,
}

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
    #[serde(rename = "return", deserialize_with = "f64_or_nan")]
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
    #[serde(deserialize_with = "f64_or_nan")]
    pub waiting_for_actors: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub waiting_for_updates: f64,
    #[serde(deserialize_with = "f64_or_nan")]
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
    #[serde(deserialize_with = "f64_or_nan")]
    pub ticks_per_s: f64,
    #[serde(deserialize_with = "f64_or_nan")]
    pub updates_per_s: f64,
    #[serde(default)]
    pub live: u32,
    #[serde(default)]
    pub time_shares: TimeShares,
    #[serde(default)]
    pub cpu: Option<CpuShares>,
    /// Mean return of the last 20 episodes.
    #[serde(default, deserialize_with = "f64_or_nan")]
    pub mean_return: f64,
    #[serde(default, deserialize_with = "vec_f64_or_nan")]
    pub eps: Vec<f64>,
    #[serde(default, deserialize_with = "vec_f64_or_nan")]
    pub attention: Vec<f64>,
    #[serde(default, deserialize_with = "vec_f64_or_nan")]
    pub attention_g: Vec<f64>,
    /// Mean delta(A_k) (eq:delta0) over the window's lockstep steps.
    #[serde(default, deserialize_with = "f64_or_nan")]
    pub deviation: f64,
    #[serde(default, deserialize_with = "map_f64_or_nan")]
    pub losses: BTreeMap<LossKey, f64>,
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

impl ProgressLine {
    /// The environment step of the line (runs older than `env_steps` logged ticks only).
    pub fn step(&self) -> u64 {
        if self.env_steps > 0 { self.env_steps } else { self.tick }
    }
}

/// Every line of a JSON-lines file as `T`. A last line without its newline is being written
/// by a running learner: it is left for the next read. A broken line elsewhere is an error
/// naming the file, the line and the fix.
pub fn read_lines<T: for<'de> Deserialize<'de>>(path: &std::path::Path) -> anyhow::Result<Vec<T>> {
    let text = read_metrics_text(path)?;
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

/// An archive keeps `x.jsonl` as `x.jsonl.zst` (zstd): the name a metrics file has in
/// an archive.
pub fn compressed_name(path: &std::path::Path) -> std::path::PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".zst");
    name.into()
}

/// Whether a metrics file is there, as a run writes it or as an archive keeps it.
pub fn metrics_exist(path: &std::path::Path) -> bool {
    path.exists() || compressed_name(path).exists()
}

/// The text of a metrics file: `path` as a run writes it, or else its compressed archive
/// copy (`path.zst`).
pub fn read_metrics_text(path: &std::path::Path) -> anyhow::Result<String> {
    use anyhow::Context;
    let zst = compressed_name(path);
    if !path.exists() && zst.exists() {
        let bytes = std::fs::read(&zst).with_context(|| format!("cannot read {}", zst.display()))?;
        let text = zstd::decode_all(bytes.as_slice())
            .map_err(|e| anyhow::anyhow!("{} is not a whole zstd file ({e}); restore it from git", zst.display()))?;
        return String::from_utf8(text).map_err(|_| anyhow::anyhow!("{} does not hold text", zst.display()));
    }
    std::fs::read_to_string(path)
        .with_context(|| format!("cannot read {}; is this a run folder that has trained for a while?", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_progress_line_of_a_diverged_run_reads_its_nulls_as_nan() {
        // What serde_json writes for a NaN loss, Q and attention weight.
        let line = r#"{"tick":100,"updates":50,"ticks_per_s":20.0,"updates_per_s":null,"losses":{"critic":null,"actor":0.5},
            "attention":[0.5,null],"diagnostics":{"global":{"q":null,"mc_return":3.0,"saturated":1.0,"pre_tanh":null,"dead":0.0}}}"#;
        let l: ProgressLine = serde_json::from_str(&line.replace('\n', "")).unwrap();
        let critic = LossKey::single(LossTerm::Critic);
        assert!(
            l.updates_per_s.is_nan()
                && l.losses[&critic].is_nan()
                && l.losses[&LossKey::single(LossTerm::Actor)] == 0.5
        );
        assert!(l.attention[0] == 0.5 && l.attention[1].is_nan());
        let d = &l.diagnostics["global"];
        assert!(d.q.is_nan() && d.pre_tanh.is_nan() && d.mc_return == 3.0);
        // A line written now reads back as it was.
        let again: ProgressLine = serde_json::from_str(&serde_json::to_string(&l).unwrap()).unwrap();
        assert_eq!(again.tick, 100);
        assert!(again.losses[&critic].is_nan());
    }

    #[test]
    fn loss_keys_read_back_as_they_are_written_and_an_unknown_one_is_named() {
        let keys = [
            LossKey::single(LossTerm::Critic),
            LossKey::worker(3, LossTerm::Actor),
            LossKey::global(LossTerm::Critic),
            LossKey::single(LossTerm::ClipFraction),
        ];
        let names: Vec<String> = keys.iter().map(|k| k.to_string()).collect();
        assert_eq!(names, ["critic", "worker3_actor", "global_critic", "clip_fraction"]);
        for (k, n) in keys.iter().zip(&names) {
            assert_eq!(n.parse::<LossKey>().unwrap(), *k);
        }
        assert!("worker_x_actor".parse::<LossKey>().unwrap_err().contains("'worker_x_actor' is not a loss"));
    }
}
