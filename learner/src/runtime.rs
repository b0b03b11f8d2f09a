//! The learner process: drives the actors tick by tick over iceoryx2, stores what they
//! send, trains, broadcasts parameters, follows the two-stage schedule, and keeps metrics,
//! checkpoints and a summary of everything it received.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use adrl_common::config::{Algo, Config};
use adrl_common::envs::MultiViewEnv;
use adrl_common::protocol::{
    self, Control, ControlKind, MAX_ACTION, PROTOCOL_VERSION, ParamPublisher, Rejected, RunChannels, Stage, StepHeader,
    flags,
};
use anyhow::{Context, Result, bail};
use rand::{SeedableRng, rngs::StdRng};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use tch::Device;

use crate::attention::{ExplorationLevels, deviations, modified_reward};
use crate::checkpoint::{self, Compatibility};
use crate::combine;
use crate::networks::Networks;
use crate::replay::{Arrival, Replay};
use crate::schedule::{Schedule, SchedulePosition};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
enum SlotState {
    Absent,
    Joining,
    Live,
}

/// What the learner knows of each actor; the counters go into `summary.json`.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ActorStats {
    /// Step messages expected from this actor (it was addressed on that tick).
    pub expected: u64,
    /// Step messages received for the tick they answered.
    pub received: u64,
    /// Arrivals stored in a replay memory (every received step is stored).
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
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct RejectCounts {
    pub wrong_version: u64,
    pub unknown_actor: u64,
    pub wrong_size: u64,
}

/// Everything that survives a checkpoint besides tensors.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LearnerState {
    #[serde(flatten)]
    pub counters: RunCounters,
    pub exploration: ExplorationLevels,
    pub update_budget: f64,
}

/// Where the run is and what it has seen; in checkpoints and in `summary.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunCounters {
    pub tick: u64,
    pub updates: u64,
    pub param_version: u64,
    pub position: SchedulePosition,
    pub lockstep_episodes: u64,
    pub lockstep_steps: u64,
    pub lockstep_divergences: u64,
    pub actors: Vec<ActorStats>,
    pub rejected: RejectCounts,
    pub resumed_from_tick: Option<u64>,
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
    pub eps: Vec<f64>,
    pub worker_replay_sizes: Vec<usize>,
    pub global_replay_size: usize,
    pub bytes_per_worker_arrival: usize,
    pub bytes_per_global_arrival: usize,
    pub attention_g: Vec<f64>,
    pub wall_seconds: f64,
}

struct Slot {
    state: SlotState,
    incarnation: u32,
    last_seen: Instant,
    /// Last answer of an incarnation that died; cleared when the actor rejoins.
    lost_at: Option<Instant>,
    ep_return: f64,
    ep_len: u64,
}

struct Reply {
    header: StepHeader,
    frame: Vec<u8>,
    features: Vec<f32>,
}

/// The lockstep episode in progress.
struct LockEpisode {
    members: u32,
    seed: u64,
    /// a^c chosen for the current state, applied on the next tick.
    next_action: Vec<f32>,
    /// A_k: the workers' actions at the current state (eq:delta0), and who was live.
    worker_actions: Vec<Vec<f32>>,
    live: Vec<bool>,
    ret: f64,
    ret_c: f64,
    len: u64,
}

pub struct Learner {
    cfg: Config,
    run_id: String,
    run_dir: PathBuf,
    views: usize,
    action_dim: usize,
    frame_len: usize,
    device: Device,
    algo: Algo,
    nets: Networks,
    worker_replays: Vec<Replay>,
    global_replay: Replay,
    schedule: Schedule,
    state: LearnerState,
    slots: Vec<Slot>,
    lock: Option<LockEpisode>,
    /// Views addressed on the previous tick (logged when it changes).
    last_live_count: u32,
    /// When the current collect began (ns since the epoch), and the latencies measured.
    waiting_since_ns: u64,
    latency: LatencyStats,
    control_latency: LatencyStats,
    rng: StdRng,
    compat: Compatibility,
    episodes_log: std::fs::File,
    train_log: std::fs::File,
    recent_returns: std::collections::VecDeque<f64>,
    attention_sum: Vec<f64>,
    attention_count: u64,
    deviation_sum: f64,
    last_losses: BTreeMap<String, f64>,
    started: Instant,
}

fn open_append(path: &Path) -> Result<std::fs::File> {
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("cannot open {}", path.display()))
}

impl Learner {
    pub fn new(cfg: &Config, run_id: &str, run_dir: &Path, resume: bool) -> Result<Learner> {
        let device = match cfg.net.device.as_str() {
            "cuda" if tch::Cuda::is_available() => Device::Cuda(0),
            "cuda" => bail!("net.device = \"cuda\" but libtorch sees no CUDA device; set net.device = \"cpu\""),
            _ => Device::Cpu,
        };
        tch::set_num_threads(cfg.net.learner_threads.max(1));
        let views = cfg.run.actors;
        let action_dim = MultiViewEnv::new(cfg, &[])?.action_dim();
        let algo = cfg.run.algo;
        let d = &cfg.ddpg;
        let mut nets = Networks::new(cfg, action_dim, device);
        let side = cfg.env.frame_size;
        let compat = Compatibility::of(cfg, action_dim);
        // Replays an algorithm never fills get 2 slots instead of the configured capacity
        // (they are allocated up front): per-actor rings for the independent stage (ADRL's
        // workers, DDPG, D3PG's shared replay), the all-views ring for lockstep steps.
        let independent = matches!(algo, Algo::Adrl | Algo::Ddpg | Algo::D3pg);
        let lockstep = algo == Algo::Adrl || algo.lockstep_only();
        let cap = |used: bool| if used { d.replay_capacity } else { 2 };
        let mut worker_replays: Vec<Replay> =
            (0..views).map(|_| Replay::new(1, side, cfg.env.frame_stack, action_dim, cap(independent))).collect();
        let mut global_replay = Replay::new(views, side, cfg.env.frame_stack, action_dim, cap(lockstep));
        let mut state = LearnerState {
            counters: RunCounters {
                tick: 0,
                updates: 0,
                param_version: 1,
                position: Schedule::new(&cfg.adrl).start(),
                lockstep_episodes: 0,
                lockstep_steps: 0,
                lockstep_divergences: 0,
                actors: vec![ActorStats::default(); views],
                rejected: RejectCounts::default(),
                resumed_from_tick: None,
            },
            exploration: ExplorationLevels::new(views, &cfg.adrl),
            update_budget: 0.0,
        };
        if resume {
            let loaded: checkpoint::Loaded<LearnerState> = checkpoint::load(run_dir, &compat, &mut nets)?;
            state = loaded.state;
            state.counters.resumed_from_tick = Some(state.counters.tick);
            if let Some((w, g)) = loaded.replays {
                worker_replays = w;
                global_replay = g;
            }
            eprintln!(
                "learner: resumed {} at tick {} (iteration {}, {} stage, {} updates)",
                run_dir.display(),
                state.counters.tick,
                state.counters.position.iteration + 1,
                if state.counters.position.lockstep { "global" } else { "workers'" },
                state.counters.updates
            );
        }
        let metrics = run_dir.join("metrics");
        std::fs::create_dir_all(&metrics)?;
        let now = Instant::now();
        Ok(Learner {
            cfg: cfg.clone(),
            run_id: run_id.to_string(),
            run_dir: run_dir.to_path_buf(),
            views,
            action_dim,
            frame_len: side * side * 3,
            device,
            algo,
            nets,
            worker_replays,
            global_replay,
            schedule: Schedule::new(&cfg.adrl),
            rng: StdRng::seed_from_u64(cfg.run.seed ^ 0x1ea2_4e12 ^ state.counters.tick),
            state,
            slots: (0..views)
                .map(|_| Slot {
                    state: SlotState::Absent,
                    incarnation: 0,
                    last_seen: now,
                    lost_at: None,
                    ep_return: 0.0,
                    ep_len: 0,
                })
                .collect(),
            lock: None,
            last_live_count: 0,
            waiting_since_ns: u64::MAX,
            latency: LatencyStats::default(),
            control_latency: LatencyStats::default(),
            compat,
            episodes_log: open_append(&metrics.join("episodes.jsonl"))?,
            train_log: open_append(&metrics.join("train.jsonl"))?,
            recent_returns: Default::default(),
            attention_sum: vec![0.0; views],
            attention_count: 0,
            deviation_sum: 0.0,
            last_losses: BTreeMap::new(),
            started: now,
        })
    }

    /// Run until the schedule or `run.total_steps` ends, or `stop` is set (Ctrl-C).
    pub fn run(&mut self, stop: Arc<AtomicBool>) -> Result<Summary> {
        let chans = RunChannels::new(&self.run_id)?;
        let node = chans.node("learner")?;
        let steps = chans.steps_subscriber(&node)?;
        let steps_event = chans.event(&node, "steps")?;
        let listener =
            steps_event.listener_builder().create().map_err(|e| anyhow::anyhow!("iceoryx2: listener: {e:?}"))?;
        let control = chans.control_publisher(&node)?;
        let control_event = chans.event(&node, "control")?;
        let notifier =
            control_event.notifier_builder().create().map_err(|e| anyhow::anyhow!("iceoryx2: notifier: {e:?}"))?;
        // Actors that run a worker network get its parameters; under central inference
        // (PPO, A3C) nobody does.
        let nparams = self.nets.workers.first().map(|w| w.net.num_params()).unwrap_or(0);
        let params: Vec<(usize, ParamPublisher)> = (0..self.views)
            .filter_map(|a| self.nets.worker_of_actor(a).map(|w| (a, w)))
            .map(|(a, w)| Ok((w, chans.param_publisher(&node, a, nparams)?)))
            .collect::<Result<_>>()?;
        self.publish_params(&params)?;
        let memory = if self.algo.on_policy() {
            "on-policy: no replay".to_string()
        } else {
            format!(
                "replay {} B per worker step, {} B per lockstep step",
                self.worker_replays[0].bytes_per_arrival(),
                self.global_replay.bytes_per_arrival()
            )
        };
        eprintln!(
            "learner: run {} | {} | {} actors on {} | {} params per worker | {memory}",
            self.run_id,
            self.algo.label(),
            self.views,
            self.cfg.env.task.name(),
            nparams,
        );
        let deadline = Duration::from_millis(self.cfg.runtime.actor_deadline_ms);
        let mut last_wait_note = Instant::now();
        let mut last_log = (Instant::now(), self.state.counters.tick, self.state.counters.updates);
        let mut ctx = Io { steps: &steps, listener: &listener };

        let send = |c: &Control| {
            let c = Control { sent_at_ns: protocol::now_ns(), ..*c };
            if let Err(e) = control.send_copy(c) {
                eprintln!("learner: control message for tick {} not delivered to every actor: {e:?}", c.tick);
            }
            let _ = notifier.notify();
        };
        // The next tick's control goes out before training, so the actors step and render
        // while the learner trains (its networks are one tick behind; DDPG is off-policy).
        let mut inflight: Option<Control> = None;
        while !self.should_stop(&stop) {
            let ctrl = match inflight.take() {
                Some(c) => c,
                None => {
                    self.poll(&mut ctx, Duration::ZERO, None)?;
                    let Some(c) = self.next_control() else {
                        if last_wait_note.elapsed() > Duration::from_secs(2) {
                            eprintln!("learner: waiting for actors to say hello (none live)");
                            last_wait_note = Instant::now();
                        }
                        self.poll(&mut ctx, Duration::from_millis(100), None)?;
                        continue;
                    };
                    send(&c);
                    c
                }
            };
            let replies = self.collect(&mut ctx, &ctrl, deadline)?;
            match ctrl.stage {
                Stage::Independent | Stage::Directed => self.store_independent(&replies)?,
                Stage::Lockstep => self.store_lockstep(&ctrl, &replies)?,
            }
            self.state.counters.tick += 1;
            if !self.should_stop(&stop) {
                self.poll(&mut ctx, Duration::ZERO, None)?;
                inflight = self.next_control();
                if let Some(c) = &inflight {
                    send(c);
                }
            }
            self.train(&params)?;
            if self.state.counters.tick.is_multiple_of(self.cfg.run.log_every) {
                self.log_progress(&mut last_log)?;
            }
            let every = self.cfg.runtime.checkpoint_every_ticks;
            if every > 0 && self.state.counters.tick.is_multiple_of(every) {
                self.checkpoint(false)?;
            }
        }
        let finished = !stop.load(Ordering::SeqCst);
        // Tell everyone to stop, a few times: a restarted actor may be connecting right now.
        let bye = Control {
            version: PROTOCOL_VERSION,
            kind: ControlKind::Shutdown,
            expect_mask: u32::MAX,
            tick: self.state.counters.tick,
            ..Default::default()
        };
        for _ in 0..3 {
            let _ = control.send_copy(bye);
            let _ = notifier.notify();
            std::thread::sleep(Duration::from_millis(30));
        }
        self.checkpoint(finished)?;
        let summary = self.summary(finished);
        eprintln!(
            "learner: {} after {} ticks, {} updates, {:.0} s; summary in {}",
            if finished { "finished" } else { "stopped" },
            self.state.counters.tick,
            self.state.counters.updates,
            summary.wall_seconds,
            self.run_dir.join("summary.json").display()
        );
        Ok(summary)
    }

    fn should_stop(&self, stop: &AtomicBool) -> bool {
        stop.load(Ordering::SeqCst)
            || self.state.counters.tick >= self.cfg.run.total_steps
            || (self.algo == Algo::Adrl && self.schedule.finished(&self.state.counters.position))
    }

    /// The stage of this tick: ADRL follows its schedule, each baseline has one stage.
    fn stage(&self) -> Stage {
        match self.algo {
            Algo::Adrl => Schedule::stage(&self.state.counters.position),
            Algo::Ddpg | Algo::D3pg => Stage::Independent,
            Algo::Ppo | Algo::A3c => Stage::Directed,
            Algo::ActAvg | Algo::ActCnt | Algo::ActMjv | Algo::FtComb => Stage::Lockstep,
        }
    }

    /// The control message of this tick, or None if no actor is there to answer.
    fn next_control(&mut self) -> Option<Control> {
        let stage = self.stage();
        let mut c = Control {
            version: PROTOCOL_VERSION,
            stage,
            tick: self.state.counters.tick,
            seed: self.cfg.run.seed,
            ..Default::default()
        };
        let available: u32 = self
            .slots
            .iter()
            .enumerate()
            .filter(|(_, s)| s.state != SlotState::Absent)
            .map(|(w, _)| 1u32 << w)
            .fold(0, |a, b| a | b);
        match stage {
            Stage::Independent => {
                self.lock = None;
                c.kind = ControlKind::Step;
                c.expect_mask = available;
                for w in 0..self.views {
                    c.eps[w] = self.state.exploration.eps(w) as f32;
                }
            }
            Stage::Directed => {
                self.lock = None;
                c.kind = ControlKind::Step;
                c.expect_mask = available;
                let addressed: Vec<usize> = (0..self.views).filter(|w| available & (1 << w) != 0).collect();
                let op = self.nets.onpolicy.as_mut().expect("directed stage = on-policy algorithm");
                let acted = op.act(&addressed, &mut self.rng);
                for (w, a) in &acted {
                    c.actions[*w][..self.action_dim].copy_from_slice(a);
                }
                // Whoever the policy could not act for has no episode the learner knows of
                // (just joined, or a new learner): it starts one now.
                for &w in &addressed {
                    if !acted.iter().any(|(a, _)| *a == w) {
                        c.reset_mask |= 1 << w;
                    }
                }
            }
            Stage::Lockstep => match &self.lock {
                Some(lock) => {
                    c.kind = ControlKind::Step;
                    c.expect_mask = lock.members & self.live_mask();
                    c.action[..self.action_dim].copy_from_slice(&lock.next_action);
                }
                None => {
                    c.kind = ControlKind::Reset;
                    c.expect_mask = available;
                    c.seed =
                        self.cfg.run.seed.wrapping_mul(1_000_003).wrapping_add(self.state.counters.lockstep_episodes);
                }
            },
        }
        if c.expect_mask == 0 {
            // Everyone in the lockstep episode is gone: start a new one with whoever is here.
            self.lock = None;
            return None;
        }
        // Joining actors addressed this tick are live from now on.
        for w in (0..self.views).filter(|w| c.expect_mask & (1 << w) != 0) {
            if self.slots[w].state == SlotState::Joining {
                self.slots[w].state = SlotState::Live;
                self.state.counters.actors[w].joins += 1;
                if let Some(t) = self.slots[w].lost_at.take() {
                    let st = &mut self.state.counters.actors[w];
                    st.last_rejoin_s = t.elapsed().as_secs_f64();
                    eprintln!(
                        "learner: actor {w} rejoined at tick {} ({:?} stage), {:.2} s after its last answer",
                        c.tick, c.stage, st.last_rejoin_s
                    );
                }
            }
        }
        let live = c.expect_mask.count_ones();
        if live != self.last_live_count {
            eprintln!("learner: {live}/{} views live from tick {}", self.views, c.tick);
            self.last_live_count = live;
        }
        if c.kind == ControlKind::Reset {
            self.lock = Some(LockEpisode {
                members: c.expect_mask,
                seed: c.seed,
                next_action: vec![0.0; self.action_dim],
                worker_actions: vec![Vec::new(); self.views],
                live: vec![false; self.views],
                ret: 0.0,
                ret_c: 0.0,
                len: 0,
            });
        }
        Some(c)
    }

    fn live_mask(&self) -> u32 {
        self.slots
            .iter()
            .enumerate()
            .filter(|(_, s)| s.state == SlotState::Live)
            .map(|(w, _)| 1u32 << w)
            .fold(0, |a, b| a | b)
    }

    /// Drain the steps service for up to `wait`; answers to `tick` go into `pending`.
    fn poll(
        &mut self,
        io: &mut Io,
        wait: Duration,
        mut pending: Option<(&Control, &mut BTreeMap<usize, Reply>)>,
    ) -> Result<()> {
        if !wait.is_zero() {
            protocol::wait_event(io.listener, wait)?;
        }
        while let Some(sample) = io.steps.receive().map_err(|e| anyhow::anyhow!("iceoryx2: receive: {e:?}"))? {
            let h = *sample.user_header();
            if let Err(why) = h.check(sample.payload().len(), self.views, self.frame_len) {
                let r = &mut self.state.counters.rejected;
                match why {
                    Rejected::WrongVersion => r.wrong_version += 1,
                    Rejected::UnknownActor => r.unknown_actor += 1,
                    Rejected::WrongSize => r.wrong_size += 1,
                }
                let total = r.wrong_version + r.unknown_actor + r.wrong_size;
                if total.is_power_of_two() {
                    eprintln!(
                        "learner: rejected a step message ({why:?}: version {}, actor {}, {} bytes); {total} rejected so far",
                        h.version,
                        h.actor_id,
                        sample.payload().len()
                    );
                }
                continue;
            }
            let w = h.actor_id as usize;
            if h.flags & flags::HELLO != 0 {
                self.hello(w, h.incarnation);
                continue;
            }
            if h.flags & flags::BYE != 0 {
                if self.slots[w].incarnation == h.incarnation && self.slots[w].state != SlotState::Absent {
                    eprintln!("learner: actor {w} said goodbye");
                    self.slots[w].state = SlotState::Absent;
                }
                continue;
            }
            let slot = &mut self.slots[w];
            match &mut pending {
                Some((ctrl, replies))
                    if h.tick == ctrl.tick
                        && ctrl.expect_mask & (1 << w) != 0
                        && slot.incarnation == h.incarnation
                        && !replies.contains_key(&w) =>
                {
                    slot.last_seen = Instant::now();
                    let (frame, features) = protocol::split_step_payload(&h, sample.payload());
                    let st = &mut self.state.counters.actors[w];
                    st.received += 1;
                    st.param_version_seen = st.param_version_seen.max(h.param_version);
                    // Transport only: a message sent while we were busy training waited in
                    // the buffer, which is queueing, not transport.
                    if h.sent_at_ns >= self.waiting_since_ns {
                        self.latency.record(protocol::now_ns().saturating_sub(h.sent_at_ns));
                    }
                    self.control_latency.record(h.control_latency_ns);
                    replies.insert(w, Reply { header: h, frame, features });
                }
                _ => self.state.counters.actors[w].stale += 1,
            }
        }
        Ok(())
    }

    fn hello(&mut self, w: usize, incarnation: u32) {
        let slot = &mut self.slots[w];
        if slot.incarnation == incarnation && slot.state != SlotState::Absent {
            return; // a repeated hello
        }
        if slot.state != SlotState::Absent && slot.incarnation != incarnation {
            // A new process took the id before the deadline caught the old one's death.
            let silent = slot.last_seen.elapsed().as_secs_f64();
            self.state.counters.actors[w].deaths += 1;
            self.state.counters.actors[w].last_detection_s = silent;
            slot.lost_at = Some(slot.last_seen);
            eprintln!(
                "learner: actor {w} restarted (pid {} -> {incarnation}) {silent:.2} s after its last answer; its old episode is dropped",
                slot.incarnation
            );
        }
        if slot.lost_at.is_some() {
            eprintln!("learner: actor {w} (pid {incarnation}) said hello; it joins at its next episode");
        }
        slot.state = SlotState::Joining;
        slot.incarnation = incarnation;
        slot.last_seen = Instant::now();
        slot.ep_return = 0.0;
        slot.ep_len = 0;
    }

    /// Wait for one answer per addressed actor; mask those that miss the deadline.
    fn collect(&mut self, io: &mut Io, ctrl: &Control, deadline: Duration) -> Result<BTreeMap<usize, Reply>> {
        let mut replies = BTreeMap::new();
        self.waiting_since_ns = protocol::now_ns();
        for w in 0..self.views {
            if ctrl.expect_mask & (1 << w) != 0 {
                self.state.counters.actors[w].expected += 1;
            }
        }
        let t0 = Instant::now();
        let expected = |r: &BTreeMap<usize, Reply>, slots: &[Slot]| {
            (0..slots.len())
                .filter(|w| {
                    ctrl.expect_mask & (1 << w) != 0 && !r.contains_key(w) && slots[*w].state == SlotState::Live
                })
                .count()
        };
        while expected(&replies, &self.slots) > 0 && t0.elapsed() < deadline {
            let left = deadline.saturating_sub(t0.elapsed()).min(Duration::from_millis(50));
            self.poll(io, left, Some((ctrl, &mut replies)))?;
        }
        for w in 0..self.views {
            if ctrl.expect_mask & (1 << w) != 0 && !replies.contains_key(&w) {
                if let Some(op) = self.nets.onpolicy.as_mut() {
                    op.forget(w);
                }
                let slot = &mut self.slots[w];
                self.state.counters.actors[w].missed += 1;
                if slot.state == SlotState::Live {
                    let silent = slot.last_seen.elapsed().as_secs_f64();
                    slot.state = SlotState::Absent;
                    slot.lost_at = Some(slot.last_seen);
                    let st = &mut self.state.counters.actors[w];
                    st.deaths += 1;
                    st.last_detection_s = silent;
                    eprintln!(
                        "learner: actor {w} silent for {silent:.2} s at tick {} (runtime.actor_deadline_ms): its view is masked until it says hello",
                        ctrl.tick
                    );
                }
            }
        }
        Ok(replies)
    }

    fn store_independent(&mut self, replies: &BTreeMap<usize, Reply>) -> Result<()> {
        let mut finished = 0.0;
        for (&w, r) in replies {
            let h = &r.header;
            let first = h.flags & flags::FIRST != 0;
            match self.nets.onpolicy.as_mut() {
                // On-policy: the step joins the rollout of the policy that chose its action.
                Some(op) => op.observe(w, h.flags, h.reward, &r.frame),
                None => self.worker_replays[w].push(Arrival {
                    frames: &r.frame,
                    live_mask: 1,
                    flags: h.flags,
                    action: &h.applied_action[..self.action_dim],
                    reward: h.reward as f32,
                    reward_c: h.reward as f32,
                }),
            }
            self.state.counters.actors[w].stored += 1;
            let slot = &mut self.slots[w];
            if first {
                slot.ep_return = 0.0;
                slot.ep_len = 0;
                continue;
            }
            slot.ep_return += h.reward;
            slot.ep_len += 1;
            if h.flags & (flags::TERMINATED | flags::TRUNCATED) != 0 {
                finished += 1.0;
                self.state.counters.actors[w].episodes += 1;
                let (ret, len) = (slot.ep_return, slot.ep_len);
                self.episode_done(&format!("worker{w}"), ret, None, len, h)?;
            }
        }
        let live = self.live_mask().count_ones().max(1) as f64;
        if self.algo == Algo::Adrl
            && finished > 0.0
            && self.schedule.advance(&mut self.state.counters.position, finished / live)
        {
            self.stage_switched();
        }
        Ok(())
    }

    fn store_lockstep(&mut self, ctrl: &Control, replies: &BTreeMap<usize, Reply>) -> Result<()> {
        let Some(lock) = self.lock.as_mut() else { return Ok(()) };
        let Some((_, reference)) = replies.iter().next() else {
            return Ok(());
        };
        let h0 = reference.header;
        // MuJoCo is deterministic: every instance fed the same actions must agree.
        if replies.values().any(|r| r.header.state_hash != h0.state_hash || r.header.reward != h0.reward) {
            self.state.counters.lockstep_divergences += 1;
            if self.state.counters.lockstep_divergences.is_power_of_two() {
                eprintln!(
                    "learner: lockstep instances diverged at tick {} (episode seed {}): state hashes {:?}",
                    ctrl.tick,
                    lock.seed,
                    replies.iter().map(|(w, r)| (*w, r.header.state_hash)).collect::<Vec<_>>()
                );
            }
        }
        let live: Vec<bool> = (0..self.views).map(|w| replies.contains_key(&w)).collect();
        let mut frames = vec![0u8; self.views * self.frame_len];
        for (&w, r) in replies {
            frames[w * self.frame_len..(w + 1) * self.frame_len].copy_from_slice(&r.frame);
        }
        let live_mask = live.iter().enumerate().filter(|(_, l)| **l).fold(0u8, |m, (w, _)| m | (1 << w));
        let first = ctrl.kind == ControlKind::Reset;
        let (reward, reward_c) = if first {
            (0.0, 0.0)
        } else {
            // eq:delta0 on A_k (the workers' actions at the state where a^c_k was chosen),
            // then eq:r_c; both over the views live at that state.
            let deltas = deviations(&lock.worker_actions, &lock.live);
            // The deviation penalty and the deviation-driven exploration are ADRL's; the
            // baselines train on the environment's reward and explore with eps_init.
            let (weight, adrl) = (self.cfg.adrl.deviation_weight, self.algo == Algo::Adrl);
            let rc = if adrl { modified_reward(h0.reward, weight, &deltas, &lock.live) } else { h0.reward };
            if adrl {
                self.state.exploration.record(&deltas, &lock.live);
            }
            let n_live = lock.live.iter().filter(|l| **l).count().max(1) as f64;
            self.deviation_sum += deltas.iter().sum::<f64>() / n_live;
            (h0.reward, rc)
        };
        let flags_now = if first { flags::FIRST } else { h0.flags & (flags::TERMINATED | flags::TRUNCATED) };
        self.global_replay.push(Arrival {
            frames: &frames,
            live_mask,
            flags: flags_now,
            action: &lock.next_action,
            reward: reward as f32,
            reward_c: reward_c as f32,
        });
        for &w in replies.keys() {
            self.state.counters.actors[w].stored += 1;
        }
        self.state.counters.lockstep_steps += 1;
        if !first {
            lock.ret += reward;
            lock.ret_c += reward_c;
            lock.len += 1;
        }
        if flags_now & (flags::TERMINATED | flags::TRUNCATED) != 0 {
            let (ret, ret_c, len) = (lock.ret, lock.ret_c, lock.len);
            self.lock = None;
            self.state.counters.lockstep_episodes += 1;
            self.episode_done("global", ret, Some(ret_c), len, &h0)?;
            if self.algo == Algo::Adrl && self.schedule.advance(&mut self.state.counters.position, 1.0) {
                self.stage_switched();
            }
            return Ok(());
        }
        // The next applied action: ADRL's from the actors' x^(w) and f_w (eq:pool), FT-COMB's
        // from their concatenated x^(w), ACT-*'s by combining their a^(w); plus eps^c noise.
        let features: Vec<Vec<f32>> =
            (0..self.views).map(|w| replies.get(&w).map(|r| r.features.clone()).unwrap_or_default()).collect();
        let f: Vec<f64> =
            (0..self.views).map(|w| replies.get(&w).map(|r| r.header.q_value as f64).unwrap_or(0.0)).collect();
        let worker_actions: Vec<Vec<f32>> = (0..self.views)
            .map(|w| replies.get(&w).map(|r| r.header.worker_action[..self.action_dim].to_vec()).unwrap_or_default())
            .collect();
        let (mut a, p) = match (combine::rule_of(self.algo), &self.nets.global) {
            (Some(rule), _) => (rule(&worker_actions, &live), Vec::new()),
            (None, Some(global)) => global.act(&features, &f, &live),
            (None, None) => unreachable!("lockstep stage without a way to choose the action"),
        };
        let eps = self.state.exploration.eps_global() as f32;
        for x in a.iter_mut() {
            *x = (*x + eps * rand::RngExt::sample::<f32, _>(&mut self.rng, StandardNormal)).clamp(-1.0, 1.0);
        }
        if self.algo == Algo::Adrl {
            for (acc, pw) in self.attention_sum.iter_mut().zip(&p) {
                *acc += pw;
            }
        }
        self.attention_count += 1;
        let lock = self.lock.as_mut().expect("checked");
        lock.next_action = a;
        lock.worker_actions = worker_actions;
        lock.live = live;
        Ok(())
    }

    fn stage_switched(&mut self) {
        let pos = self.state.counters.position;
        let (m_w, m_c) = self.schedule.episodes(pos.iteration.min(self.schedule.iterations - 1));
        if self.schedule.finished(&pos) {
            eprintln!("learner: schedule complete ({} iterations)", self.schedule.iterations);
        } else {
            eprintln!(
                "learner: iteration {}/{}: {} stage ({} episodes; M_w = {m_w}, M_c = {m_c})",
                pos.iteration + 1,
                self.schedule.iterations,
                if pos.lockstep { "global (lockstep)" } else { "workers' (independent)" },
                if pos.lockstep { m_c } else { m_w }
            );
        }
        self.lock = None;
    }

    fn episode_done(&mut self, who: &str, ret: f64, ret_c: Option<f64>, len: u64, h: &StepHeader) -> Result<()> {
        if self.recent_returns.len() == 20 {
            self.recent_returns.pop_front();
        }
        self.recent_returns.push_back(ret);
        let line = serde_json::json!({
            "tick": self.state.counters.tick, "who": who, "stage": if who == "global" { "global" } else { "workers" },
            "iteration": self.state.counters.position.iteration, "return": ret, "return_c": ret_c, "length": len,
            "time": h.time, "distance": h.distance, "terminated": h.flags & flags::TERMINATED != 0,
        });
        writeln!(self.episodes_log, "{line}")?;
        Ok(())
    }

    fn train(&mut self, params: &[(usize, ParamPublisher)]) -> Result<()> {
        if let Some(op) = self.nets.onpolicy.as_mut() {
            // On-policy: one update per full rollout, then the rollout is gone.
            if op.ready() {
                let l = op.update(&mut self.rng);
                for (k, v) in [
                    ("policy", l.policy),
                    ("value", l.value),
                    ("entropy", l.entropy),
                    ("approx_kl", l.approx_kl),
                    ("clip_fraction", l.clip_fraction),
                ] {
                    self.last_losses.insert(k.into(), v);
                }
                self.state.counters.updates += 1;
            }
            return Ok(());
        }
        self.state.update_budget += self.cfg.ddpg.updates_per_tick;
        let (b, gamma, tau, warmup) =
            (self.cfg.ddpg.batch_size, self.cfg.ddpg.gamma, self.cfg.ddpg.tau, self.cfg.ddpg.warmup);
        while self.state.update_budget >= 1.0 {
            self.state.update_budget -= 1.0;
            let did = match self.algo {
                Algo::Adrl => self.train_adrl(b, gamma, tau, warmup),
                Algo::Ddpg | Algo::D3pg => self.train_shared(b, gamma, tau, warmup),
                _ => self.train_lockstep_baseline(b, gamma, tau, warmup),
            };
            if did {
                self.state.counters.updates += 1;
                if self.state.counters.updates.is_multiple_of(self.cfg.runtime.param_every_updates.max(1)) {
                    self.state.counters.param_version += 1;
                    self.publish_params(params)?;
                }
            }
        }
        Ok(())
    }

    /// ADRL: the joint update in the global stage, each worker on its own view otherwise.
    fn train_adrl(&mut self, b: usize, gamma: f64, tau: f64, warmup: usize) -> bool {
        if self.state.counters.position.lockstep
            && self.global_replay.len() >= warmup
            && let Some(batch) = self.global_replay.sample(b, None, &mut self.rng, self.device)
        {
            let global = self.nets.global.as_mut().expect("ADRL has a global network");
            let l = global.update(&mut self.nets.workers, &batch, gamma, tau);
            self.last_losses.insert("global_critic".into(), l.critic);
            self.last_losses.insert("global_actor".into(), l.actor);
            for (w, wl) in l.workers.iter().enumerate() {
                self.last_losses.insert(format!("worker{w}_critic"), wl.critic);
                self.last_losses.insert(format!("worker{w}_actor"), wl.actor);
            }
            return true;
        }
        let mut did = false;
        for w in 0..self.views {
            if self.worker_replays[w].len() < warmup {
                continue;
            }
            if let Some(batch) = self.worker_replays[w].sample(b, None, &mut self.rng, self.device) {
                let l = self.nets.workers[w].update(&batch, gamma, tau);
                self.last_losses.insert(format!("worker{w}_critic"), l.critic);
                self.last_losses.insert(format!("worker{w}_actor"), l.actor);
                did = true;
            }
        }
        did
    }

    /// DDPG and D3PG: one network, one replay shared by every actor.
    fn train_shared(&mut self, b: usize, gamma: f64, tau: f64, warmup: usize) -> bool {
        let stored: usize = self.worker_replays.iter().map(|r| r.len()).sum();
        if stored < warmup {
            return false;
        }
        let Some(batch) = Replay::sample_union(&self.worker_replays, b, &mut self.rng, self.device) else {
            return false;
        };
        let l = self.nets.workers[0].update(&batch, gamma, tau);
        self.last_losses.insert("critic".into(), l.critic);
        self.last_losses.insert("actor".into(), l.actor);
        true
    }

    /// ACT-*: every worker on its own view of a lockstep batch; FT-COMB: its one network.
    fn train_lockstep_baseline(&mut self, b: usize, gamma: f64, tau: f64, warmup: usize) -> bool {
        if self.global_replay.len() < warmup {
            return false;
        }
        let Some(batch) = self.global_replay.sample(b, None, &mut self.rng, self.device) else {
            return false;
        };
        match self.nets.global.as_mut() {
            Some(ft) => {
                let l = ft.update_concat(&mut self.nets.workers, &batch, gamma, tau);
                self.last_losses.insert("critic".into(), l.critic);
                self.last_losses.insert("actor".into(), l.actor);
            }
            None => {
                for (w, worker) in self.nets.workers.iter_mut().enumerate() {
                    let l = worker.update_view(&batch, w, gamma, tau);
                    self.last_losses.insert(format!("worker{w}_critic"), l.critic);
                    self.last_losses.insert(format!("worker{w}_actor"), l.actor);
                }
            }
        }
        true
    }

    fn publish_params(&self, params: &[(usize, ParamPublisher)]) -> Result<()> {
        // One blob per worker network: DDPG/D3PG send the same one to every actor.
        let blobs: Vec<Vec<f32>> = self.nets.workers.iter().map(|w| w.net.flat_params()).collect();
        for (w, p) in params {
            protocol::send_params(p, *w, self.state.counters.param_version, &blobs[*w])?;
        }
        Ok(())
    }

    fn log_progress(&mut self, last: &mut (Instant, u64, u64)) -> Result<()> {
        let dt = last.0.elapsed().as_secs_f64().max(1e-9);
        let ticks_s = (self.state.counters.tick - last.1) as f64 / dt;
        let updates_s = (self.state.counters.updates - last.2) as f64 / dt;
        *last = (Instant::now(), self.state.counters.tick, self.state.counters.updates);
        // Empty when no lockstep step happened since the last line (no attention computed).
        let attention: Vec<f64> = if self.attention_count == 0 || self.algo != Algo::Adrl {
            Vec::new()
        } else {
            self.attention_sum.iter().map(|s| s / self.attention_count as f64).collect()
        };
        let deviation = self.deviation_sum / self.attention_count.max(1) as f64;
        let eps: Vec<f64> = (0..self.views).map(|w| self.state.exploration.eps(w)).collect();
        let mean_ret = self.recent_returns.iter().sum::<f64>() / self.recent_returns.len().max(1) as f64;
        let pos = self.state.counters.position;
        let live = self.live_mask().count_ones();
        let stage = match self.algo {
            Algo::Adrl => format!(
                "it {}/{} {}",
                (pos.iteration + 1).min(self.schedule.iterations),
                self.schedule.iterations,
                if pos.lockstep { "global" } else { "workers" }
            ),
            other => other.label().to_string(),
        };
        eprintln!(
            "learner: tick {}/{} | {stage} | live {live}/{} | return(last {}) {:.2} | {:.1} ticks/s {:.1} updates/s | eps {} | attention {}",
            self.state.counters.tick,
            self.cfg.run.total_steps,
            self.views,
            self.recent_returns.len(),
            mean_ret,
            ticks_s,
            updates_s,
            fmt_vec(&eps),
            if attention.is_empty() { "-".into() } else { fmt_vec(&attention) },
        );
        let line = serde_json::json!({
            "tick": self.state.counters.tick, "updates": self.state.counters.updates, "iteration": pos.iteration, "lockstep": pos.lockstep,
            "ticks_per_s": ticks_s, "updates_per_s": updates_s, "live": live, "mean_return": mean_ret,
            "eps": eps, "attention": attention, "attention_g": self.nets.attention_g(), "deviation": deviation,
            "losses": self.last_losses, "worker_replay": self.worker_replays.iter().map(|r| r.len()).collect::<Vec<_>>(),
            "global_replay": self.global_replay.len(), "param_version": self.state.counters.param_version,
        });
        writeln!(self.train_log, "{line}")?;
        self.attention_sum.iter_mut().for_each(|a| *a = 0.0);
        self.attention_count = 0;
        self.deviation_sum = 0.0;
        Ok(())
    }

    fn checkpoint(&mut self, finished: bool) -> Result<()> {
        let replays =
            self.cfg.runtime.checkpoint_replay.then_some((self.worker_replays.as_slice(), &self.global_replay));
        checkpoint::save(&self.run_dir, &self.compat, &self.state, &self.nets, replays)?;
        let s = self.summary(finished);
        std::fs::write(self.run_dir.join("summary.json"), serde_json::to_vec_pretty(&s)?)?;
        Ok(())
    }

    fn summary(&self, finished: bool) -> Summary {
        let st = &self.state;
        Summary {
            run_id: self.run_id.clone(),
            algo: self.algo.name().to_string(),
            transport_latency_us: self.latency.summary(),
            control_latency_us: self.control_latency.summary(),
            finished,
            counters: st.counters.clone(),
            eps: (0..self.views).map(|w| st.exploration.eps(w)).collect(),
            worker_replay_sizes: self.worker_replays.iter().map(|r| r.len()).collect(),
            global_replay_size: self.global_replay.len(),
            bytes_per_worker_arrival: self.worker_replays[0].bytes_per_arrival(),
            bytes_per_global_arrival: self.global_replay.bytes_per_arrival(),
            attention_g: self.nets.attention_g(),
            wall_seconds: self.started.elapsed().as_secs_f64(),
        }
    }
}

/// Latencies kept for percentiles: the first 200k samples (a few hours of ticks).
#[derive(Default)]
struct LatencyStats {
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
    fn record(&mut self, ns: u64) {
        if self.samples_ns.len() < 200_000 {
            self.samples_ns.push(ns);
        }
    }

    fn summary(&self) -> LatencySummary {
        let mut v = self.samples_ns.clone();
        if v.is_empty() {
            return LatencySummary::default();
        }
        v.sort_unstable();
        let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize] as f64 / 1e3;
        LatencySummary { samples: v.len(), median: at(0.5), p99: at(0.99), max: at(1.0) }
    }
}

struct Io<'a> {
    steps: &'a protocol::StepSubscriber,
    listener: &'a iceoryx2::port::listener::Listener<iceoryx2::prelude::ipc::Service>,
}

fn fmt_vec(v: &[f64]) -> String {
    format!("[{}]", v.iter().map(|x| format!("{x:.2}")).collect::<Vec<_>>().join(" "))
}

// Ant-Maze has the widest action (8): every task's action fits the protocol's arrays.
const _: () = assert!(MAX_ACTION >= 8);
