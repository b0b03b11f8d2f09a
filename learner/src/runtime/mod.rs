//! The learner process: drives the actors tick by tick over iceoryx2, hands what they send
//! to the method (`crate::algorithms`), lets it train, broadcasts parameters, and keeps
//! metrics, checkpoints and a summary of everything it received.
//!
//! Nothing here depends on which method runs: the method says which stage each tick is
//! (independent, lockstep, directed), and the runtime does what that stage needs.
//! - `cpu`: where the CPU went between progress lines (machine, learner, tick loop);
//! - `liveness`: slots, hellos, deadlines, checks on received samples;
//! - `lockstep`: the shared world's episodes (reset seeds, divergence checks);
//! - `ports`: the ends of the protocol (steps in; controls and parameters out);
//! - `report`: counters, summary, progress lines and metrics files;
//! - `training_thread`: the updates, beside the tick loop.

mod cpu;
mod liveness;
mod lockstep;
mod ports;
mod report;
mod training_thread;

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use adrl_common::config::Config;
use adrl_common::envs::MultiViewEnv;
use adrl_common::protocol::{Control, ControlKind, MAX_ACTION, PROTOCOL_VERSION, Stage, flags};
use anyhow::{Context, Result};
use rand::{SeedableRng, rngs::StdRng};
use tch::Device;

use crate::algorithms::{self, Replies, TickProgress};
use crate::checkpoint::{self, BestPolicy, Compatibility, Snapshot};
use crate::evaluation::{EpisodeResult, EvaluationLine, mean_std, play_episodes};
pub use cpu::CpuShares;
use liveness::Slot;
use lockstep::LockEpisode;
use ports::Ports;
pub use report::{ActorStats, LatencySummary, LearnerState, RejectCounts, RunCounters, Summary};
use report::{LatencyStats, ProgressWindow};
use std::io::Write;
use std::sync::{Arc, Mutex};
use training_thread::{SharedTrainee, Steady, Trainee, TrainingThread, lock};

pub struct Learner {
    cfg: Config,
    run_id: String,
    run_dir: PathBuf,
    views: usize,
    action_dim: usize,
    frame_len: usize,
    device: Device,
    /// The method and its random stream; on the training thread while an update runs.
    trainee: SharedTrainee,
    trainer: Option<TrainingThread>,
    /// Replies of independent ticks that went on while an update ran, stored at `settle`.
    deferred: Vec<(Replies, TickProgress)>,
    /// The independent stage the ticks go on in while an update runs (None: they wait).
    steady: Option<Steady>,
    /// Ticks since the last update was handed to the training thread.
    untrained_ticks: u64,
    /// Parameter blobs of a finished update, broadcast at the end of the tick (before the
    /// next control with `runtime.deterministic`).
    blobs_due: Option<Vec<(usize, Vec<f32>)>>,
    /// The version of the parameters broadcast last.
    published_version: u64,
    /// The method's schedule as of its last `after_tick` (read while an update runs).
    schedule_done: bool,
    position: Option<crate::schedule::SchedulePosition>,
    counters: RunCounters,
    slots: Vec<Slot>,
    lock: Option<LockEpisode>,
    /// The actors' own episodes were restarted in the current independent stage. Each
    /// independent stage begins with a reset: an actor may still be inside the previous
    /// stage's lockstep episode (or one a restarted learner knows nothing of), and its next
    /// step must not join that episode to the one its worker's replay last stored.
    own_episodes_started: bool,
    /// The first tick went out (`waiting_to_start`).
    ticking: bool,
    /// Views addressed on the previous tick (logged when it changes).
    last_live_count: u32,
    /// When the current collect began (ns since the epoch), and the latencies measured.
    waiting_since_ns: u64,
    latency: LatencyStats,
    control_latency: LatencyStats,
    /// Samples for diagnostics only, so that they leave training's random stream alone.
    diag_rng: StdRng,
    compat: Compatibility,
    episodes_log: std::fs::File,
    train_log: std::fs::File,
    /// The same scalars as TensorBoard event files under `tb/`.
    tensorboard: crate::tensorboard::EventWriter,
    /// `eval.every_steps`: the world the learner evaluates in, built at the first evaluation.
    eval_env: Option<MultiViewEnv>,
    next_eval: u64,
    recent_returns: VecDeque<f64>,
    window: ProgressWindow,
    started: Instant,
}

fn open_append(path: &Path) -> Result<std::fs::File> {
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("cannot open {}", path.display()))
}

/// eps of every actor, as the method sets it now.
fn exploration_levels(method: &dyn algorithms::Method, views: usize) -> Vec<f64> {
    (0..views).map(|w| method.exploration(w)).collect()
}

impl Learner {
    pub fn new(cfg: &Config, run_id: &str, run_dir: &Path, resume: bool) -> Result<Learner> {
        let device = crate::device::device_of(cfg)?;
        // Before libtorch starts its threads: they inherit the setting.
        adrl_common::nets::flush_denormals();
        tch::set_num_threads(cfg.net.intra_op_threads());
        let views = cfg.run.actors;
        let task = MultiViewEnv::new(cfg, &[])?.shape();
        let action_dim = task.action_dim;
        // libtorch seeds its generator from the OS: without this, one seed's runs start
        // from different networks (a resumed run loads its own).
        tch::manual_seed((cfg.run.seed ^ 0x1ea2_17e7) as i64);
        let mut method = algorithms::build(cfg, task, device)?;
        let compat = Compatibility::of(cfg, action_dim);
        let mut counters = RunCounters::new(views);
        if resume {
            // The replay memories come back in `run`, once the actors can be kept waiting.
            let state: LearnerState = checkpoint::load(Snapshot::Latest, run_dir, &compat, method.as_mut())?;
            counters = state.counters;
            counters.resumed_from_tick = Some(counters.tick);
            method.load_state(state.method)?;
            let at = method
                .schedule_position()
                .map(|p| {
                    format!(
                        " (iteration {}, {} stage)",
                        p.iteration + 1,
                        if p.lockstep { "global" } else { "workers'" }
                    )
                })
                .unwrap_or_default();
            eprintln!(
                "learner: resumed {} at tick {}{at}, {} updates",
                run_dir.display(),
                counters.tick,
                counters.updates
            );
        }
        let next_eval = cfg.eval.next_due(counters.env_steps, cfg.run.total_steps);
        let metrics = run_dir.join("metrics");
        std::fs::create_dir_all(&metrics)?;
        let now = Instant::now();
        Ok(Learner {
            cfg: cfg.clone(),
            run_id: run_id.to_string(),
            run_dir: run_dir.to_path_buf(),
            views,
            action_dim,
            frame_len: task.obs.bytes(),
            device,
            schedule_done: method.schedule_done(),
            position: method.schedule_position(),
            trainee: Arc::new(Mutex::new(Trainee {
                method,
                rng: StdRng::seed_from_u64(cfg.run.seed ^ 0x1ea2_4e12 ^ counters.tick),
            })),
            trainer: None,
            deferred: Vec::new(),
            steady: None,
            untrained_ticks: 0,
            blobs_due: None,
            published_version: 0,
            diag_rng: StdRng::seed_from_u64(cfg.run.seed ^ 0xd1a9),
            window: ProgressWindow::new(counters.tick, counters.updates),
            counters,
            slots: (0..views).map(|_| Slot::new(now)).collect(),
            lock: None,
            own_episodes_started: false,
            ticking: false,
            last_live_count: 0,
            waiting_since_ns: u64::MAX,
            latency: LatencyStats::default(),
            control_latency: LatencyStats::default(),
            compat,
            episodes_log: open_append(&metrics.join("episodes.jsonl"))?,
            train_log: open_append(&metrics.join("train.jsonl"))?,
            tensorboard: crate::tensorboard::EventWriter::create(&run_dir.join("tb"))?,
            eval_env: None,
            next_eval,
            recent_returns: Default::default(),
            started: now,
        })
    }

    /// Run until `run.total_steps`, the method's schedule ends, or `stop` is set (Ctrl-C).
    pub fn run(&mut self, stop: Arc<AtomicBool>) -> Result<Summary> {
        let nparams = lock(&self.trainee)?.method.params_per_worker();
        let mut ports = Ports::open(&self.cfg, &self.run_id, nparams)?;
        if self.counters.resumed_from_tick.is_some() {
            self.load_replays(&ports)?;
        }
        self.blobs_due = Some(lock(&self.trainee)?.method.worker_params());
        self.publish_due(&ports)?;
        self.trainer = Some(TrainingThread::spawn(self.trainee.clone(), self.device, self.cfg.net.intra_op_threads())?);
        eprintln!(
            "learner: run {} | {} | {} actors on {} | {} params per worker | {}",
            self.run_id,
            self.cfg.run.algo.label(),
            self.views,
            self.cfg.env.task.name(),
            nparams,
            lock(&self.trainee)?.method.memory_note(),
        );
        self.tick_loop(&mut ports, &stop)?;
        // The updates due on the last ticks (at most one update's worth) still run.
        self.settle()?;
        if self.untrained_ticks > 0 {
            self.hand_over()?;
            self.settle()?;
        }
        let finished = !stop.load(Ordering::SeqCst);
        // The last, partial window too: a run's final losses and rates are in train.jsonl.
        if !self.counters.tick.is_multiple_of(self.cfg.run.log_every) {
            self.log_progress()?;
        }
        ports.say_goodbye(self.counters.tick);
        // Nobody is waiting for a keep-alive any more.
        self.checkpoint(finished, &|| {})?;
        self.trainer = None;
        let summary = self.summary(finished);
        eprintln!(
            "learner: {} after {} ticks, {} updates, {:.0} s; summary in {}",
            if finished { "finished" } else { "stopped" },
            self.counters.tick,
            self.counters.updates,
            summary.wall_seconds,
            self.run_dir.join("summary.json").display()
        );
        Ok(summary)
    }

    /// A resumed run's replay memories, read with keep-alives going out: a large replay
    /// takes longer to decode than an actor waits in silence (`runtime.learner_deadline_ms`).
    fn load_replays(&mut self, ports: &Ports) -> Result<()> {
        let alive = ports.keep_alive(&self.cfg, self.counters.tick);
        let t0 = Instant::now();
        let method = &mut lock(&self.trainee)?.method;
        if method.replays().is_empty() {
            return Ok(()); // an on-policy method keeps none
        }
        if checkpoint::load_replays(Snapshot::Latest, &self.run_dir, method.as_mut(), &|| alive.beat())? {
            let steps: usize = method.replays().iter().map(|r| r.len()).sum();
            eprintln!("learner: replay memories loaded ({steps} transitions, {:.1} s)", t0.elapsed().as_secs_f64());
        } else {
            // Say it: the learning curve shows a pause here otherwise unexplained.
            eprintln!(
                "learner: the checkpoint holds no replay (runtime.checkpoint_replay = false): it refills, and \
                 updates wait until ddpg.warmup = {} steps are stored again",
                self.cfg.ddpg.warmup
            );
        }
        Ok(())
    }

    /// Tick until the run should stop. The next tick's control goes out before training,
    /// and the training thread runs the updates while the actors step and render (the
    /// networks they act with are a tick or a few behind; DDPG is off-policy).
    fn tick_loop(&mut self, ports: &mut Ports, stop: &AtomicBool) -> Result<()> {
        let deadline = Duration::from_millis(self.cfg.runtime.actor_deadline_ms);
        let mut last_wait_note = Instant::now();
        let run_start = Instant::now();
        let mut inflight: Option<Control> = None;
        while !self.should_stop(stop) {
            let ctrl = match inflight.take() {
                Some(c) => c,
                None => match self.first_control(ports, run_start, &mut last_wait_note)? {
                    Some(c) => c,
                    None => continue,
                },
            };
            let t0 = Instant::now();
            let replies = self.collect(ports, &ctrl, deadline)?;
            self.window.waiting_for_actors += t0.elapsed();
            match ctrl.stage {
                Stage::Independent | Stage::Directed => self.store_own_episodes(ctrl.stage, replies)?,
                Stage::Lockstep => {
                    let progress = self.store_lockstep(&ctrl, &replies)?;
                    self.stored(&progress)?;
                }
            }
            self.counters.tick += 1;
            if !self.should_stop(stop) {
                self.poll(ports, Duration::ZERO, None)?;
                inflight = self.next_control()?;
                if let Some(c) = inflight.as_mut() {
                    self.send_control(ports, c)?;
                }
            }
            self.after_tick(ports)?;
        }
        Ok(())
    }

    /// A tick's control when none is in flight (the first, or after a tick with no live
    /// actor), sent; None while the actors are still to say hello.
    fn first_control(
        &mut self,
        ports: &mut Ports,
        run_start: Instant,
        last_wait_note: &mut Instant,
    ) -> Result<Option<Control>> {
        self.poll(ports, Duration::ZERO, None)?;
        if self.waiting_to_start(run_start, last_wait_note) {
            self.poll(ports, Duration::from_millis(20), None)?;
            return Ok(None);
        }
        let Some(mut c) = self.next_control()? else {
            if last_wait_note.elapsed() > Duration::from_secs(2) {
                eprintln!("learner: waiting for actors to say hello (none live)");
                *last_wait_note = Instant::now();
            }
            self.poll(ports, Duration::from_millis(100), None)?;
            return Ok(None);
        };
        self.send_control(ports, &mut c)?;
        Ok(Some(c))
    }

    /// Send a tick's control. `runtime.deterministic`: the parameters due go out first and
    /// the control names their version, so that every actor acts with them whatever the
    /// two messages' order of arrival.
    fn send_control(&mut self, ports: &Ports, c: &mut Control) -> Result<()> {
        if self.cfg.runtime.deterministic {
            self.publish_due(ports)?;
            c.wait_for_params = 1;
            c.param_version = self.published_version;
        }
        ports.send(c);
        Ok(())
    }

    /// Broadcast the parameters of a finished update, if any.
    fn publish_due(&mut self, ports: &Ports) -> Result<()> {
        if let Some(blobs) = self.blobs_due.take() {
            ports.publish_params(self.counters.param_version, &blobs)?;
            self.published_version = self.counters.param_version;
        }
        Ok(())
    }

    /// After a tick is stored: training, parameters, progress, evaluation, checkpoint.
    fn after_tick(&mut self, ports: &Ports) -> Result<()> {
        self.train()?;
        // Deterministic runs send them with the next control: now, while the actors step,
        // some would pick them up for this tick and some would not.
        if !self.cfg.runtime.deterministic {
            self.publish_due(ports)?;
        }
        if self.counters.tick.is_multiple_of(self.cfg.run.log_every) {
            self.log_progress()?;
        }
        if self.counters.env_steps >= self.next_eval {
            self.evaluate_policy(ports)?;
        }
        let every = self.cfg.runtime.checkpoint_every_ticks;
        if every > 0 && self.counters.tick.is_multiple_of(every) {
            let alive = ports.keep_alive(&self.cfg, self.counters.tick);
            self.checkpoint(false, &|| alive.beat())?;
        }
        Ok(())
    }

    /// Before the first tick: every view's actor has not said hello yet, and
    /// `runtime.start_wait_ms` has not passed (a run that started with the first actor up
    /// would train on that view alone while the others start, and differ from run to run
    /// with the processes' start-up order).
    fn waiting_to_start(&mut self, since: Instant, note: &mut Instant) -> bool {
        if self.ticking {
            return false;
        }
        let here = self.available_mask();
        let waited = since.elapsed();
        let limit = Duration::from_millis(self.cfg.runtime.start_wait_ms);
        if here.count_ones() as usize == self.views || (waited >= limit && here != 0) {
            if waited >= limit && here.count_ones() as usize != self.views {
                eprintln!(
                    "learner: {}/{} actors said hello within runtime.start_wait_ms = {} ms; starting with them (the others join when they come)",
                    here.count_ones(),
                    self.views,
                    limit.as_millis()
                );
            }
            self.ticking = true;
            return false;
        }
        if note.elapsed() > Duration::from_secs(2) {
            let missing: Vec<usize> = (0..self.views).filter(|w| here & (1 << w) == 0).collect();
            eprintln!("learner: waiting for actors {missing:?} to say hello ({:.0} s)", waited.as_secs_f64());
            *note = Instant::now();
        }
        true
    }

    fn should_stop(&self, stop: &AtomicBool) -> bool {
        stop.load(Ordering::SeqCst) || self.counters.env_steps >= self.cfg.run.total_steps || self.schedule_done
    }

    /// The steady stage's snapshot, while the run is still inside it.
    fn steady_now(&self) -> Option<&Steady> {
        self.steady.as_ref().filter(|s| self.counters.env_steps < s.until)
    }

    fn update_in_flight(&self) -> bool {
        self.trainer.as_ref().is_some_and(|t| t.in_flight())
    }

    /// Wait for the update in flight, take its counts and blobs, and store the replies kept
    /// back meanwhile: from here the tick loop may use the method.
    fn settle(&mut self) -> Result<()> {
        let done = match self.trainer.as_mut() {
            Some(t) => t.finish(true)?,
            None => None,
        };
        if let Some(done) = done {
            self.absorb(done);
        }
        for (replies, progress) in std::mem::take(&mut self.deferred) {
            lock(&self.trainee)?.method.own_episodes_role()?.store_own_episodes(progress.stage, &replies)?;
            self.stored(&progress)?;
        }
        Ok(())
    }

    fn absorb(&mut self, done: training_thread::Trained) {
        self.window.training += done.took;
        self.window.waiting_for_updates += done.waited;
        let before = self.counters.updates;
        self.counters.updates += done.updates;
        // A broadcast whenever the update count passes a multiple of runtime.param_every_updates.
        let every = self.cfg.runtime.param_every_updates.max(1);
        self.counters.param_version += self.counters.updates / every - before / every;
        if done.blobs.is_some() {
            self.blobs_due = done.blobs;
        }
    }

    /// A tick's replies are in the method: count the tick in its schedule.
    fn stored(&mut self, progress: &TickProgress) -> Result<()> {
        let mut t = lock(&self.trainee)?;
        let line = t.method.after_tick(progress);
        self.schedule_done = t.method.schedule_done();
        self.position = t.method.schedule_position();
        drop(t);
        if let Some(line) = line {
            eprintln!("learner: {line}");
            self.lock = None;
        }
        Ok(())
    }

    /// The first `exploration.random_steps` environment steps act uniformly at random.
    fn warming_up(&self) -> bool {
        self.counters.env_steps < self.cfg.exploration.random_steps
    }

    /// No update is due yet: the actors still act at random (`exploration.random_steps`) and
    /// `exploration.update_during_random` is false. The on-policy methods, whose actions are never
    /// random, train from the start.
    fn updates_wait_for_the_policy(&self) -> Result<bool> {
        if self.cfg.exploration.update_during_random || !self.warming_up() {
            return Ok(false);
        }
        Ok(lock(&self.trainee)?.method.stage() != Stage::Directed)
    }

    /// Of the available actors, those that may step on this tick without going past the
    /// budget (each steps once, or resets, which costs nothing).
    fn within_budget(&self, available: u32) -> u32 {
        let left = self.cfg.run.total_steps.saturating_sub(self.counters.env_steps);
        let mut mask = 0;
        for w in (0..self.views).filter(|w| available & (1 << w) != 0).take(left as usize) {
            mask |= 1 << w;
        }
        mask
    }

    /// The control message of this tick, or None if no actor is there to answer.
    fn next_control(&mut self) -> Result<Option<Control>> {
        // While an update runs, a steady independent stage goes on from its snapshot;
        // anything else waits for the update.
        let steady = self.steady_now().filter(|_| self.update_in_flight()).map(|s| s.eps.clone());
        let (stage, eps) = match steady {
            Some(eps) => (Stage::Independent, eps),
            None => {
                self.settle()?;
                let t = lock(&self.trainee)?;
                (t.method.stage(), exploration_levels(t.method.as_ref(), self.views))
            }
        };
        let mut c = Control {
            version: PROTOCOL_VERSION,
            stage,
            tick: self.counters.tick,
            seed: self.cfg.run.seed,
            ..Default::default()
        };
        let available = self.available_mask();
        match stage {
            Stage::Independent | Stage::Directed if self.within_budget(available) != available => {
                eprintln!(
                    "learner: {} environment steps left: {} of {} actors step on the last tick",
                    self.cfg.run.total_steps.saturating_sub(self.counters.env_steps),
                    self.within_budget(available).count_ones(),
                    available.count_ones()
                );
            }
            _ => {}
        }
        let available = if stage == Stage::Lockstep { available } else { self.within_budget(available) };
        match stage {
            Stage::Independent => {
                self.lock = None;
                c.kind = if self.own_episodes_started { ControlKind::Step } else { ControlKind::Reset };
                c.expect_mask = available;
                if c.kind == ControlKind::Step {
                    c.reset_mask = liveness::unknown_episodes(&self.slots, available);
                }
                for (w, e) in eps.iter().enumerate() {
                    c.eps[w] = *e as f32;
                }
                if self.warming_up() {
                    c.random_mask = available;
                }
            }
            Stage::Directed => {
                self.lock = None;
                c.kind = ControlKind::Step;
                c.expect_mask = available;
                let addressed: Vec<usize> = (0..self.views).filter(|w| available & (1 << w) != 0).collect();
                let acted = {
                    let mut t = lock(&self.trainee)?;
                    let Trainee { method, rng } = &mut *t;
                    method.central_inference_role()?.directed_actions(&addressed, rng)
                };
                for (w, a) in &acted {
                    c.actions[*w][..self.action_dim].copy_from_slice(a);
                }
                // Whoever the policy could not act for has no episode the learner knows of
                // (just joined, or a new learner): it starts one now.
                c.reset_mask = liveness::unknown_episodes(&self.slots, available);
                for &w in &addressed {
                    if !acted.iter().any(|(a, _)| *a == w) {
                        c.reset_mask |= 1 << w;
                    }
                }
            }
            Stage::Lockstep => self.lockstep_control(&mut c, available),
        }
        if c.expect_mask == 0 {
            // Everyone in the lockstep episode is gone: start a new one with whoever is here.
            self.lock = None;
            return Ok(None);
        }
        self.admit(&c);
        let live = c.expect_mask.count_ones();
        if live != self.last_live_count {
            eprintln!("learner: {live}/{} views live from tick {}", self.views, c.tick);
            self.last_live_count = live;
        }
        if c.kind == ControlKind::Reset && stage == Stage::Lockstep {
            self.lock = Some(LockEpisode::new(c.expect_mask, c.seed, self.views, self.action_dim));
        }
        self.own_episodes_started = stage == Stage::Independent;
        Ok(Some(c))
    }

    /// Independent or directed tick: every actor in its own world. Episode returns are
    /// kept per actor; the method stores the steps (once the update in flight is done).
    fn store_own_episodes(&mut self, stage: Stage, replies: Replies) -> Result<()> {
        for (&w, r) in &replies {
            let h = &r.header;
            self.counters.actors[w].stored += 1;
            let slot = &mut self.slots[w];
            if h.incarnation != slot.incarnation {
                // The last step of an incarnation whose successor said hello while this
                // tick was collected: it ends the episode the restart dropped (the method
                // still stores it); the slot follows the new incarnation's episodes.
                continue;
            }
            if r.first() {
                slot.ep_return = 0.0;
                slot.ep_len = 0;
                slot.episode = Some(h.episode);
                continue;
            }
            if slot.episode != Some(h.episode) {
                self.counters.actors[w].episode_breaks += 1;
            }
            slot.ep_return += h.reward;
            slot.ep_len += 1;
            if h.flags & (flags::TERMINATED | flags::TRUNCATED) != 0 {
                slot.episode = None;
                self.counters.actors[w].episodes += 1;
                let (ret, len) = (slot.ep_return, slot.ep_len);
                self.episode_done(&format!("worker{w}"), ret, None, len, h)?;
            }
        }
        self.counters.env_steps += replies.values().filter(|r| !r.first()).count() as u64;
        let progress = TickProgress { stage, env_steps: self.counters.env_steps };
        if stage == Stage::Independent && self.steady.is_some() && self.update_in_flight() {
            self.deferred.push((replies, progress));
            return Ok(());
        }
        self.settle()?;
        lock(&self.trainee)?.method.own_episodes_role()?.store_own_episodes(stage, &replies)?;
        self.stored(&progress)
    }

    /// The end of a tick: hand the updates due to the training thread, unless the last
    /// ones still run and the stage may go on without them (for at most one update's worth
    /// of ticks, `training_thread::window`).
    fn train(&mut self) -> Result<()> {
        self.untrained_ticks += 1;
        let steady = self.steady_now().is_some();
        let window = training_thread::window(self.cfg.ddpg.updates_per_tick);
        let trainer = self.trainer.as_mut().context("the training thread is not running")?;
        if trainer.in_flight() {
            match trainer.finish(!steady || self.untrained_ticks >= window)? {
                Some(done) => self.absorb(done),
                None => return Ok(()),
            }
        }
        self.settle()?;
        let t = lock(&self.trainee)?;
        self.steady = match (t.method.stage(), t.method.steady_until()) {
            (Stage::Independent, Some(until))
                if self.cfg.runtime.overlap_updates
                    && !self.cfg.runtime.deterministic
                    && self.counters.env_steps < until =>
            {
                Some(Steady { until, eps: exploration_levels(t.method.as_ref(), self.views) })
            }
            _ => None,
        };
        drop(t);
        self.hand_over()
    }

    /// The updates due on the ticks since the last hand-over go to the training thread.
    fn hand_over(&mut self) -> Result<()> {
        let (ticks, before) = (std::mem::take(&mut self.untrained_ticks), self.counters.updates);
        // `exploration.update_during_random = false`: ticks that acted at random owe no updates.
        let ticks = if self.updates_wait_for_the_policy()? { 0 } else { ticks };
        let every = self.cfg.runtime.param_every_updates;
        self.trainer.as_mut().context("the training thread is not running")?.start(ticks, before, every)
    }

    /// `eval.during_training_episodes` episodes of the deterministic policy, in this process,
    /// under the training views' conditions; one line in `metrics/eval.jsonl`. The actors,
    /// waiting for the next tick meanwhile, get keep-alives.
    fn evaluate_policy(&mut self, ports: &Ports) -> Result<()> {
        let alive = ports.keep_alive(&self.cfg, self.counters.tick);
        // The step this evaluation was due at: the first tick at or past it may overshoot
        // by a few steps (independent ticks step several worlds), and seeds compare here.
        let due_step = self.next_eval;
        self.next_eval = self.cfg.eval.next_due(self.counters.env_steps, self.cfg.run.total_steps);
        let cameras = algorithms::distinct_cameras(&self.cfg);
        if self.eval_env.is_none() {
            // Car-Track evaluates on the held-out test track (eval.track), as the paper did.
            let mut cfg = self.cfg.clone();
            cfg.env = cfg.eval.env(&cfg.env);
            self.eval_env = Some(MultiViewEnv::new(&cfg, &cameras).context("building the evaluation world")?);
        }
        self.settle()?;
        let t = lock(&self.trainee)?;
        let method = t.method.as_ref();
        let env = self.eval_env.as_mut().expect("built");
        let policy = |obs: &[Vec<f32>]| {
            alive.beat();
            let (a, p) = method.act_deterministic(obs);
            (a.into_iter().map(|x| x.clamp(-1.0, 1.0)).collect(), p)
        };
        let n = self.cfg.eval.during_training_episodes;
        let t0 = Instant::now();
        let (episodes, stats) = play_episodes(env, n, self.cfg.eval.seed, cameras.len(), &policy, |_| {})?;
        let wall_seconds = t0.elapsed().as_secs_f64();
        let col = |f: fn(&EpisodeResult) -> f64| mean_std(&episodes.iter().map(f).collect::<Vec<_>>());
        let (ret, ret_sd) = col(|e| e.ret);
        let scored = BestPolicy {
            env_steps: self.counters.env_steps,
            episodes: n,
            mean_return: ret,
            mean_distance: col(|e| e.distance).0,
        };
        let is_best = self.keep_if_best(method, &scored)?;
        eprintln!(
            "learner: evaluation at step {}: return {ret:.1} +- {ret_sd:.1} over {n} episodes (length {:.0}, {:.0}% of actions at the bounds; {wall_seconds:.1} s){}",
            self.counters.env_steps,
            col(|e| e.length as f64).0,
            100.0 * stats.saturated_actions,
            if is_best { "; the best so far, kept in best/" } else { "" }
        );
        let line = EvaluationLine {
            env_steps: self.counters.env_steps,
            due_step,
            tick: self.counters.tick,
            updates: self.counters.updates,
            episodes: n,
            mean_return: ret,
            std_return: ret_sd,
            returns: episodes.iter().map(|e| e.ret).collect(),
            distances: episodes.iter().map(|e| e.distance).collect(),
            mean_length: col(|e| e.length as f64).0,
            mean_time: col(|e| e.time).0,
            mean_distance: scored.mean_distance,
            saturated_actions: stats.saturated_actions,
            attention: stats.attention,
            wall_seconds,
        };
        let mut log = open_append(&self.run_dir.join("metrics/eval.jsonl"))?;
        writeln!(log, "{}", serde_json::to_string(&line)?)?;
        let step = self.counters.env_steps;
        self.tensorboard.scalar("eval/mean_return", step, ret)?;
        self.tensorboard.scalar("eval/mean_length", step, col(|e| e.length as f64).0)?;
        self.tensorboard.flush()?;
        Ok(())
    }

    /// Save `method` as `best/` if its evaluation (`scored`) is higher than any before.
    fn keep_if_best(&self, method: &dyn algorithms::Method, scored: &BestPolicy) -> Result<bool> {
        if checkpoint::best_so_far(&self.run_dir).is_some_and(|b| scored.mean_return <= b.mean_return) {
            return Ok(false);
        }
        checkpoint::save_best(&self.run_dir, &self.compat, scored, method)?;
        Ok(true)
    }

    /// `beat` keeps the waiting actors from taking a long replay write for a dead learner.
    fn checkpoint(&mut self, finished: bool, beat: &dyn Fn()) -> Result<()> {
        self.settle()?;
        let t = lock(&self.trainee)?;
        let state = LearnerState { counters: self.counters.clone(), method: t.method.state() };
        checkpoint::save(
            Snapshot::Latest,
            &self.run_dir,
            &self.compat,
            &state,
            t.method.as_ref(),
            self.cfg.runtime.checkpoint_replay,
            beat,
        )?;
        drop(t);
        let s = self.summary(finished);
        std::fs::write(self.run_dir.join("summary.json"), serde_json::to_vec_pretty(&s)?)?;
        Ok(())
    }
}

// Ant-Maze has the widest action (8): every task's action fits the protocol's arrays.
const _: () = assert!(MAX_ACTION >= 8);
