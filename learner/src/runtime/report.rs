//! What the learner tells people and tests: counters per actor, `summary.json`, the
//! progress line, `metrics/episodes.jsonl` and `metrics/train.jsonl`, latency percentiles.

use std::io::Write;
use std::time::{Duration, Instant};

use adrl_common::protocol::{StepHeader, flags};
use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::Learner;
use super::cpu::CpuMark;
use crate::records::{EpisodeLine, ProgressLine, TimeShares};

/// What the learner knows of each actor; the counters go into `summary.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ActorStats {
    /// Step messages expected from this actor (it was addressed on that tick).
    pub expected: u64,
    /// Step messages received for the tick they answered.
    pub received: u64,
    /// Arrivals stored by the method (every received step is stored).
    pub stored: u64,
    /// Ticks on which it was addressed but did not answer before the deadline.
    pub missed: u64,
    /// Answers that came after their tick (a hung actor waking up): counted, not used.
    pub stale: u64,
    pub deaths: u64,
    pub joins: u64,
    /// Newest parameter version the actor reported using.
    pub param_version_seen: u64,
    pub episodes: u64,
    /// Seconds from the last answer to the moment the actor was declared dead (last death).
    pub last_detection_s: f64,
    /// Seconds from the last answer before a death to the tick it took part in again.
    pub last_rejoin_s: f64,
    /// Steps of its own episodes that did not continue the episode its worker's replay
    /// stored last (a transition across two episodes): never expected, checked by tests.
    #[serde(default)]
    pub episode_breaks: u64,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RejectCounts {
    pub wrong_version: u64,
    pub unknown_actor: u64,
    pub wrong_size: u64,
    /// Remote (zenoh) messages that do not decode as a step message at all.
    #[serde(default)]
    pub malformed: u64,
    /// Messages for a view their transport was not granted (`runtime.remote_views`).
    #[serde(default)]
    pub not_granted: u64,
    /// Hellos of a second remote claimant of a view whose actor is alive.
    #[serde(default)]
    pub view_taken: u64,
}

impl RejectCounts {
    pub fn total(&self) -> u64 {
        self.wrong_version + self.unknown_actor + self.wrong_size + self.malformed + self.not_granted + self.view_taken
    }
}

/// Where the run is and what it has seen; in checkpoints and in `summary.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunCounters {
    pub tick: u64,
    /// Environment steps taken (the budget's unit; see `run.total_steps`).
    #[serde(default)]
    pub env_steps: u64,
    pub updates: u64,
    pub param_version: u64,
    pub lockstep_episodes: u64,
    pub lockstep_steps: u64,
    pub lockstep_divergences: u64,
    pub actors: Vec<ActorStats>,
    pub rejected: RejectCounts,
    pub resumed_from_tick: Option<u64>,
}

impl RunCounters {
    pub fn new(actors: usize) -> RunCounters {
        RunCounters {
            tick: 0,
            env_steps: 0,
            updates: 0,
            param_version: 1,
            lockstep_episodes: 0,
            lockstep_steps: 0,
            lockstep_divergences: 0,
            actors: vec![ActorStats::default(); actors],
            rejected: RejectCounts::default(),
            resumed_from_tick: None,
        }
    }
}

/// Everything of the learner that survives a checkpoint besides tensors.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LearnerState {
    #[serde(flatten)]
    pub counters: RunCounters,
    /// The method's own state (schedule position, exploration levels, update budget).
    pub method: serde_json::Value,
}

/// Written at the end of a run (and with each checkpoint) for people and tests.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Summary {
    pub run_id: String,
    pub algo: String,
    /// Actor -> learner step message (frame + header), send to receive, for messages that
    /// found the learner waiting (microseconds); with the pipelined loop most replies arrive
    /// while it trains, so this can have few samples.
    pub transport_latency_us: LatencySummary,
    /// Learner -> actor control message, send to receive, measured by the idle actors.
    pub control_latency_us: LatencySummary,
    pub finished: bool,
    #[serde(flatten)]
    pub counters: RunCounters,
    /// The method's fields (replay sizes, exploration, schedule position, attention g).
    #[serde(flatten)]
    pub method: serde_json::Map<String, serde_json::Value>,
    pub wall_seconds: f64,
}

/// Latencies kept for percentiles: the first 200k samples (a few hours of ticks).
#[derive(Default)]
pub struct LatencyStats {
    samples_ns: Vec<u64>,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct LatencySummary {
    pub samples: usize,
    pub median: f64,
    pub p99: f64,
    pub max: f64,
}

impl LatencyStats {
    pub fn record(&mut self, ns: u64) {
        if self.samples_ns.len() < 200_000 {
            self.samples_ns.push(ns);
        }
    }

    pub fn summary(&self) -> LatencySummary {
        let mut v = self.samples_ns.clone();
        if v.is_empty() {
            return LatencySummary::default();
        }
        v.sort_unstable();
        let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize] as f64 / 1e3;
        LatencySummary { samples: v.len(), median: at(0.5), p99: at(0.99), max: at(1.0) }
    }
}

/// Running figures between two progress lines.
pub struct ProgressWindow {
    pub since: Instant,
    pub tick: u64,
    pub updates: u64,
    /// Sum over lockstep steps of the mean delta^(w) over live views (eq:delta0).
    pub deviation_sum: f64,
    pub lockstep_steps: u64,
    /// Where the tick loop's time went: waiting for the actors' replies, waiting for the
    /// training thread; and how long that thread trained.
    pub waiting_for_actors: Duration,
    pub waiting_for_updates: Duration,
    pub training: Duration,
    /// CPU counters at the window's start (machine, this process, the tick loop's thread).
    pub cpu: CpuMark,
}

impl ProgressWindow {
    pub fn new(tick: u64, updates: u64) -> ProgressWindow {
        ProgressWindow {
            since: Instant::now(),
            tick,
            updates,
            deviation_sum: 0.0,
            lockstep_steps: 0,
            waiting_for_actors: Duration::ZERO,
            waiting_for_updates: Duration::ZERO,
            training: Duration::ZERO,
            cpu: CpuMark::now(),
        }
    }
}

fn fmt_vec(v: &[f64]) -> String {
    format!("[{}]", v.iter().map(|x| format!("{x:.2}")).collect::<Vec<_>>().join(" "))
}

impl Learner {
    pub(super) fn episode_done(
        &mut self,
        who: &str,
        ret: f64,
        ret_c: Option<f64>,
        len: u64,
        h: &StepHeader,
    ) -> Result<()> {
        if self.recent_returns.len() == 20 {
            self.recent_returns.pop_front();
        }
        self.recent_returns.push_back(ret);
        let kind = if who == "global" { "global" } else { "workers" };
        let line = EpisodeLine {
            tick: self.counters.tick,
            env_steps: Some(self.counters.env_steps),
            who: who.to_string(),
            stage: kind.to_string(),
            iteration: self.position.map(|p| p.iteration),
            ret,
            return_c: ret_c,
            length: len,
            time: h.time,
            distance: h.distance,
            terminated: h.flags & flags::TERMINATED != 0,
        };
        writeln!(self.episodes_log, "{}", serde_json::to_string(&line)?)?;
        self.tensorboard.scalar(&format!("episode/return_{kind}"), self.counters.env_steps, ret)?;
        self.tensorboard.scalar(&format!("episode/length_{kind}"), self.counters.env_steps, len as f64)?;
        Ok(())
    }

    pub(super) fn log_progress(&mut self) -> Result<()> {
        self.settle()?;
        let mut t = super::training_thread::lock(&self.trainee)?;
        let w = &self.window;
        let wall = w.since.elapsed();
        let dt = wall.as_secs_f64().max(1e-9);
        let cpu = w.cpu.shares_until(&CpuMark::now(), wall);
        let ticks_s = (self.counters.tick - w.tick) as f64 / dt;
        let updates_s = (self.counters.updates - w.updates) as f64 / dt;
        let deviation = w.deviation_sum / w.lockstep_steps.max(1) as f64;
        let share = |d: Duration| d.as_secs_f64() / dt;
        let (wait_actors, wait_updates, training) =
            (share(w.waiting_for_actors), share(w.waiting_for_updates), share(w.training));
        let m = t.method.log_window();
        let diagnostics = t.method.diagnostics(&mut crate::algorithms::TrainContext {
            rng: &mut self.diag_rng,
            device: self.device,
            ticks: 0,
        });
        // The progress line shows the method's main network: the global one where it has one.
        let main = diagnostics.get("global").or_else(|| diagnostics.get("net")).or_else(|| diagnostics.values().next());
        let diag_note = main
            .map(|d| {
                let (q, ret, sat, dead) = (d.q, d.mc_return, 100.0 * d.saturated, 100.0 * d.dead);
                format!(" | Q {q:.1} vs return {ret:.1} | saturated {sat:.0}% (no gradient {dead:.0}%)")
            })
            .unwrap_or_default();
        let mean_ret = self.recent_returns.iter().sum::<f64>() / self.recent_returns.len().max(1) as f64;
        let live = self.live_mask().count_ones();
        // A shared VM's slow window, said where it happens (2% and more of all cores).
        let steal_note = match cpu.steal {
            Some(s) if s >= 0.02 => format!("; {:.0}% of the CPU stolen by the hypervisor", 100.0 * s),
            _ => String::new(),
        };
        eprintln!(
            "learner: step {}/{} (tick {}) | {} | live {live}/{} | return(last {}) {:.2} | {:.1} ticks/s {:.1} updates/s (waiting for actors {:.0}%, for updates {:.0}%; training {:.0}%{steal_note}) | eps {} | attention {}{diag_note}",
            self.counters.env_steps,
            self.cfg.run.total_steps,
            self.counters.tick,
            t.method.progress_label(),
            self.views,
            self.recent_returns.len(),
            mean_ret,
            ticks_s,
            updates_s,
            100.0 * wait_actors,
            100.0 * wait_updates,
            100.0 * training,
            fmt_vec(&m.eps),
            if m.attention.is_empty() { "-".into() } else { fmt_vec(&m.attention) },
        );
        let pos = t.method.schedule_position();
        drop(t);
        let line = ProgressLine {
            tick: self.counters.tick,
            env_steps: self.counters.env_steps,
            updates: self.counters.updates,
            iteration: pos.map(|p| p.iteration),
            lockstep: pos.map(|p| p.lockstep),
            ticks_per_s: ticks_s,
            updates_per_s: updates_s,
            live,
            time_shares: TimeShares { waiting_for_actors: wait_actors, waiting_for_updates: wait_updates, training },
            cpu: Some(cpu),
            mean_return: mean_ret,
            eps: m.eps,
            attention: m.attention,
            attention_g: m.attention_g,
            deviation,
            losses: m.losses,
            worker_replay: m.worker_replay,
            global_replay: m.global_replay,
            param_version: self.counters.param_version,
            diagnostics,
        };
        writeln!(self.train_log, "{}", serde_json::to_string(&line)?)?;
        // TensorBoard: the same line's numbers, against environment steps.
        let step = self.counters.env_steps;
        let mut scalars = serde_json::to_value(&line)?;
        if let Some(m) = scalars.as_object_mut() {
            for k in ["tick", "env_steps", "iteration", "lockstep"] {
                m.remove(k);
            }
        }
        self.tensorboard.json("train", step, &scalars)?;
        self.tensorboard.flush()?;
        self.window = ProgressWindow::new(self.counters.tick, self.counters.updates);
        Ok(())
    }

    pub(super) fn summary(&self, finished: bool) -> Summary {
        Summary {
            run_id: self.run_id.clone(),
            algo: self.cfg.run.algo.name().to_string(),
            transport_latency_us: self.latency.summary(),
            control_latency_us: self.control_latency.summary(),
            finished,
            counters: self.counters.clone(),
            method: super::training_thread::lock(&self.trainee).map(|t| t.method.summary_fields()).unwrap_or_default(),
            wall_seconds: self.started.elapsed().as_secs_f64(),
        }
    }
}
