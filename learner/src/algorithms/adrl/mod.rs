//! ADRL, the paper's method (section "Attention-based RL Framework"): N workers, one per
//! camera, and a global actor-critic on the attention-weighted blend of their features.
//!
//! Training alternates two stages for M iterations (`crate::schedule`):
//! - workers' stage (independent): every actor runs its own episodes with its own policy
//!   and exploration eps^(w); worker w trains with DDPG on its own view's replay;
//! - global stage (lockstep): all actors step one world with the global action a^c; the
//!   learner pools the workers' features with the attention weights (eq:pool) over their
//!   critics' values (eq:critic), penalises the reward by the workers' disagreement
//!   (eq:delta0, eq:r_c), and trains the global network, the attention and the workers
//!   (`global::AttentionGlobal::update`). The deviation also sets each worker's eps^(w).

pub mod global;

use std::collections::{BTreeMap, HashMap};

use adrl_common::config::{AttentionMode, Config, GlobalStage};
use adrl_common::exploration::add_gaussian_noise;
use adrl_common::nets::FeatureSource;
use adrl_common::protocol::Stage;
use anyhow::{Result, bail};
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};
use tch::Tensor;

use super::off_policy::{own_batches, push_lockstep, push_own_steps};
use super::{
    ActingPolicy, ActorPlan, BuildContext, Checkpointed, Learn, Lockstep, LockstepAction, LockstepStep, LockstepStored,
    LogWindow, Method, MethodKind, OwnEpisodes, Replies, Reporting, Stages, TickProgress, TrainContext, plans,
};
use crate::attention::{ExplorationLevels, deviations, modified_reward};
use crate::records::{LossKey, LossTerm};
use crate::replay::Replay;
use crate::schedule::{Schedule, SchedulePosition};
use crate::training::{Diagnostics, UpdateClock, Workers};
use global::AttentionGlobal;

pub struct Adrl {
    cfg: Config,
    /// One worker per camera, updated together.
    workers: Workers,
    global: AttentionGlobal,
    /// Worker w's own episodes (workers' stage).
    worker_replays: Vec<Replay>,
    /// Lockstep steps with every view's frame, a^c, r and r^c (global stage).
    global_replay: Replay,
    schedule: Schedule,
    state: AdrlState,
    losses: BTreeMap<LossKey, f64>,
    attention_sum: Vec<f64>,
    attention_count: u64,
}

/// What survives a checkpoint besides tensors.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct AdrlState {
    position: SchedulePosition,
    exploration: ExplorationLevels,
    update_budget: f64,
    /// Lockstep actions chosen so far (`adrl.global_random_steps` counts them).
    #[serde(default)]
    global_actions: u64,
}

impl MethodKind for Adrl {
    fn actor_plan(cfg: &Config, actor: usize) -> ActorPlan {
        plans::camera_per_actor(actor, feature_source(cfg.adrl.global_stage))
    }

    fn build(ctx: &BuildContext) -> Result<Adrl> {
        let (cfg, d) = (ctx.cfg, &ctx.cfg.ddpg);
        let spec = ctx.spec();
        let views = ctx.views();
        let schedule = Schedule::new(&cfg.adrl, cfg.run.total_steps, views);
        Ok(Adrl {
            cfg: cfg.clone(),
            workers: Workers::new(&spec, views, ctx.device, d.actor_lr, d.critic_lr)
                .with_member_threads(ctx.cfg.net.member_threads())
                .with_pre_tanh_penalty(d.pre_tanh_penalty),
            global: AttentionGlobal::new(
                &spec,
                views,
                cfg.adrl.attention_init,
                cfg.adrl.global_stage,
                ctx.device,
                (d.actor_lr, d.critic_lr),
            )
            .map_learner(|l| {
                l.with_pre_tanh_penalty(d.pre_tanh_penalty).with_update_threads(ctx.cfg.net.lockstep_threads())
            })
            .with_uniform_attention(cfg.adrl.attention == AttentionMode::Uniform)
            .with_pooled_norm(cfg.adrl.pooled_norm),
            worker_replays: (0..views).map(|_| ctx.replay(1)).collect(),
            global_replay: ctx.replay(views),
            state: AdrlState {
                position: schedule.position(0),
                exploration: ExplorationLevels::new(views, ctx.task.action_dim, &cfg.adrl, cfg.exploration.noise_std),
                update_budget: 0.0,
                global_actions: 0,
            },
            schedule,
            losses: BTreeMap::new(),
            attention_sum: vec![0.0; views],
            attention_count: 0,
        })
    }
}

/// Which layers x^(w) comes from under each routing of the global stage
/// (`GlobalStage::pools_actor_hidden`).
pub fn feature_source(stage: GlobalStage) -> FeatureSource {
    if stage.pools_actor_hidden() { FeatureSource::ActorHidden } else { FeatureSource::Encoder }
}

impl Adrl {
    fn stage_line(&self) -> String {
        let pos = self.state.position;
        if self.schedule.finished(&pos) {
            return format!("schedule complete ({} iterations)", self.schedule.iterations);
        }
        let (w, g) = self.schedule.stage_steps(pos.iteration);
        format!(
            "iteration {}/{}: {} stage ({} environment steps, to step {}; M_w / M_c = {:.2})",
            pos.iteration + 1,
            self.schedule.iterations,
            if pos.lockstep { "global (lockstep)" } else { "workers' (independent)" },
            if pos.lockstep { g } else { w },
            pos.stage_end,
            self.schedule.ratio(pos.iteration)
        )
    }

    /// One update per due tick: the joint update in the global stage, else each worker on
    /// its own view (and, with `adrl.global_trains_in_workers_stage`, the global network
    /// alone after it); then `adrl.global_updates_per_tick - 1` more of the global network
    /// alone, where it trained.
    fn update(&mut self, ctx: &mut TrainContext) -> bool {
        let d = &self.cfg.ddpg;
        let global_warm = self.global_replay.len() >= d.warmup;
        let extra_global = self.cfg.adrl.global_updates_per_tick - 1;
        if self.state.position.lockstep
            && global_warm
            && let Some(batch) = self.global_replay.sample(d.batch_size, None, ctx.rng, ctx.device)
        {
            let l = self.global.update(&mut self.workers, &batch, self.cfg.returns.gamma, d.tau);
            self.record_global(&l);
            self.update_global_only(extra_global, ctx);
            return true;
        }
        // Every worker on a batch of its own replay, all in one update.
        let Some((batch, active, _)) = own_batches(&self.worker_replays, d.batch_size, d.warmup, false, ctx) else {
            return false;
        };
        let losses = self.workers.update(&batch, self.cfg.returns.gamma, d.tau, Some(&active));
        for (w, l) in losses.iter().enumerate().filter(|(w, _)| active[*w]) {
            self.losses.insert(LossKey::worker(w, LossTerm::Critic), l.critic);
            self.losses.insert(LossKey::worker(w, LossTerm::Actor), l.actor);
        }
        if self.cfg.adrl.global_trains_in_workers_stage && global_warm {
            self.update_global_only(1 + extra_global, ctx);
        }
        true
    }

    /// `n` updates of Q^c, mu^c and g alone, each on a fresh batch of the global replay.
    fn update_global_only(&mut self, n: usize, ctx: &mut TrainContext) {
        let (batch_size, gamma, tau) = (self.cfg.ddpg.batch_size, self.cfg.returns.gamma, self.cfg.ddpg.tau);
        for _ in 0..n {
            let Some(batch) = self.global_replay.sample(batch_size, None, ctx.rng, ctx.device) else { return };
            let l = self.global.update_global_only(&self.workers, &batch, gamma, tau);
            self.record_global(&l);
        }
    }

    fn record_global(&mut self, l: &global::GlobalLosses) {
        self.losses.insert(LossKey::global(LossTerm::Critic), l.critic);
        self.losses.insert(LossKey::global(LossTerm::Actor), l.actor);
        for (w, wl) in l.workers.iter().enumerate() {
            self.losses.insert(LossKey::worker(w, LossTerm::Critic), wl.critic);
            self.losses.insert(LossKey::worker(w, LossTerm::Actor), wl.actor);
        }
    }
}

impl Method for Adrl {
    fn own_episodes(&mut self) -> Option<&mut dyn OwnEpisodes> {
        Some(self)
    }

    fn lockstep(&mut self) -> Option<&mut dyn Lockstep> {
        Some(self)
    }
}

impl Stages for Adrl {
    fn stage(&self) -> Stage {
        Schedule::stage(&self.state.position)
    }

    fn exploration(&self, actor: usize) -> f64 {
        self.state.exploration.eps(actor)
    }

    /// The workers' stage: the position moves only at its end, and eps^(w) only with the
    /// deviations of lockstep steps.
    fn steady_until(&self) -> Option<u64> {
        (!self.state.position.lockstep).then_some(self.state.position.stage_end)
    }

    fn after_tick(&mut self, tick: &TickProgress) -> Option<String> {
        let pos = self.schedule.position(tick.env_steps);
        if pos == self.state.position {
            return None;
        }
        self.state.position = pos;
        Some(self.stage_line())
    }

    fn schedule_position(&self) -> Option<SchedulePosition> {
        Some(self.state.position)
    }

    fn schedule_done(&self) -> bool {
        self.schedule.finished(&self.state.position)
    }

    fn progress_label(&self) -> String {
        let pos = self.state.position;
        format!(
            "it {}/{} {}",
            (pos.iteration + 1).min(self.schedule.iterations),
            self.schedule.iterations,
            if pos.lockstep { "global" } else { "workers" }
        )
    }
}

impl OwnEpisodes for Adrl {
    fn store_own_episodes(&mut self, _stage: Stage, replies: &Replies) -> Result<()> {
        push_own_steps(&mut self.worker_replays, replies);
        Ok(())
    }
}

impl Lockstep for Adrl {
    fn store_lockstep(&mut self, step: &LockstepStep) -> Result<LockstepStored> {
        let reward_c = if step.first {
            0.0
        } else {
            // eq:delta0 on A_k (the workers' actions at the state where a^c_k was chosen),
            // then eq:r_c; both over the views live at that state.
            let deltas = deviations(step.prev_worker_actions, step.prev_live);
            self.state.exploration.record(&deltas, step.prev_live);
            modified_reward(step.reward, self.cfg.adrl.deviation_weight, &deltas, step.prev_live)
        };
        push_lockstep(&mut self.global_replay, step, reward_c);
        Ok(LockstepStored { reward_c: Some(reward_c) })
    }

    fn lockstep_action(&mut self, step: &LockstepStep, rng: &mut StdRng) -> LockstepAction {
        let r = step.view_reports(self.workers.members(), self.global_replay.action_dim);
        let (mut action, p) = self.global.act(&r.features, &r.q_values, &step.live);
        if self.state.global_actions < self.cfg.adrl.global_random_steps {
            // The global network's warm-up (adrl.global_random_steps).
            action.iter_mut().for_each(|a| *a = rand::RngExt::random_range(rng, -1.0f32..=1.0));
        } else {
            add_gaussian_noise(&mut action, self.state.exploration.eps_global() as f32, rng);
        }
        self.state.global_actions += 1;
        for (acc, pw) in self.attention_sum.iter_mut().zip(&p) {
            *acc += pw;
        }
        self.attention_count += 1;
        LockstepAction { action, attention: p }
    }
}

impl Learn for Adrl {
    fn train(&mut self, ctx: &mut TrainContext) -> Result<u64> {
        let mut clock = UpdateClock { budget: self.state.update_budget };
        let due = clock.tick(self.cfg.ddpg.updates_per_tick, ctx.ticks);
        self.state.update_budget = clock.budget;
        Ok((0..due).filter(|_| self.update(ctx)).count() as u64)
    }

    fn diagnostics(&self, ctx: &mut TrainContext) -> BTreeMap<String, Diagnostics> {
        let mut out = BTreeMap::new();
        let n = super::off_policy::DIAGNOSTIC_BATCH;
        if let Some((b, mc)) = self.global_replay.sample_with_returns(n, None, ctx.rng, ctx.device) {
            out.insert("global".to_string(), self.global.diagnose(&self.workers, &b, &mc));
        }
        if let Some((b, active, Some(mc))) = own_batches(&self.worker_replays, n, 2, true, ctx) {
            for (w, d) in self.workers.diagnose(&b, &mc).into_iter().enumerate().filter(|(w, _)| active[*w]) {
                out.insert(format!("worker{w}"), d);
            }
        }
        out
    }
}

impl ActingPolicy for Adrl {
    fn worker_params(&self) -> Vec<(usize, Vec<f32>)> {
        (0..self.workers.members()).map(|w| (w, self.workers.params_of(w))).collect()
    }

    fn params_per_worker(&self) -> usize {
        self.workers.net.num_params()
    }

    fn act_deterministic(&self, obs: &[Vec<f32>]) -> (Vec<f32>, Vec<f64>) {
        let source = feature_source(self.cfg.adrl.global_stage);
        let evals = self.workers.net.evaluate_members(obs, source);
        let features: Vec<Vec<f32>> = evals.iter().map(|e| e.0.clone()).collect();
        let f: Vec<f64> = evals.iter().map(|e| e.2 as f64).collect();
        self.global.act(&features, &f, &vec![true; evals.len()])
    }
}

impl Checkpointed for Adrl {
    fn checkpoint_tensors(&self) -> Vec<(String, Tensor)> {
        let mut v = self.workers.named_tensors("workers");
        v.extend(self.global.learner.named_tensors("g"));
        v
    }

    fn load_checkpoint_tensors(&mut self, saved: &HashMap<String, Tensor>) -> Result<()> {
        self.workers.load_named("workers", saved)?;
        self.global.learner.load_named("g", saved)
    }

    fn state(&self) -> serde_json::Value {
        serde_json::to_value(&self.state).expect("state serialises")
    }

    fn load_state(&mut self, state: serde_json::Value) -> Result<()> {
        let saved: AdrlState = serde_json::from_value(state).map_err(|e| anyhow::anyhow!("ADRL state: {e}"))?;
        let mut exploration = self.state.exploration.clone();
        exploration.keep_history_of(saved.exploration);
        self.state = AdrlState { exploration, ..saved };
        Ok(())
    }

    fn replays(&self) -> Vec<&Replay> {
        self.worker_replays.iter().chain([&self.global_replay]).collect()
    }

    fn restore_replays(&mut self, mut replays: Vec<Replay>) -> Result<()> {
        if replays.len() != self.worker_replays.len() + 1 {
            bail!(
                "the checkpoint holds {} replay memories, this run keeps {}",
                replays.len(),
                self.worker_replays.len() + 1
            );
        }
        self.global_replay = replays.pop().expect("checked");
        self.worker_replays = replays;
        Ok(())
    }
}

impl Reporting for Adrl {
    fn log_window(&mut self) -> LogWindow {
        // Empty when no lockstep step happened since the last window (no attention computed).
        let attention = if self.attention_count == 0 {
            Vec::new()
        } else {
            self.attention_sum.iter().map(|s| s / self.attention_count as f64).collect()
        };
        self.attention_sum.iter_mut().for_each(|a| *a = 0.0);
        self.attention_count = 0;
        LogWindow {
            eps: (0..self.workers.members()).map(|w| self.state.exploration.eps(w)).collect(),
            attention,
            attention_g: self.global.learner.net.g_values(),
            losses: self.losses.clone(),
            worker_replay: self.worker_replays.iter().map(|r| r.len()).collect(),
            global_replay: self.global_replay.len(),
        }
    }

    fn summary_fields(&self) -> serde_json::Map<String, serde_json::Value> {
        let mut m = serde_json::Map::new();
        m.insert("position".into(), serde_json::to_value(self.state.position).expect("serialises"));
        let eps: Vec<f64> = (0..self.workers.members()).map(|w| self.state.exploration.eps(w)).collect();
        m.insert("eps".into(), serde_json::json!(eps));
        m.insert("attention_g".into(), serde_json::json!(self.global.learner.net.g_values()));
        m.insert(
            "worker_replay_sizes".into(),
            serde_json::json!(self.worker_replays.iter().map(|r| r.len()).collect::<Vec<_>>()),
        );
        m.insert("global_replay_size".into(), serde_json::json!(self.global_replay.len()));
        m.insert("bytes_per_worker_arrival".into(), serde_json::json!(self.worker_replays[0].bytes_per_arrival()));
        m.insert("bytes_per_global_arrival".into(), serde_json::json!(self.global_replay.bytes_per_arrival()));
        m
    }

    fn memory_note(&self) -> String {
        format!(
            "replay {} B per worker step, {} B per lockstep step",
            self.worker_replays[0].bytes_per_arrival(),
            self.global_replay.bytes_per_arrival()
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::replay::Arrival;
    use adrl_common::config::Algo;
    use adrl_common::envs::{ObsShape, TaskShape};
    use rand::SeedableRng;
    use tch::Device;

    fn fill(replay: &mut Replay, views: usize, rng: &mut StdRng) {
        for k in 0..20 {
            let frames: Vec<u8> = (0..views * 12 * 12 * 3).map(|_| rand::RngExt::random::<u8>(rng)).collect();
            let flags = if k % 10 == 0 { adrl_common::protocol::flags::FIRST } else { 0 };
            let arrival =
                Arrival { frames: &frames, live_mask: 0b11, flags, action: &[0.3, -0.2], reward: 1.0, reward_c: 0.9 };
            replay.push(arrival);
        }
    }

    /// Two views of 12-pixel frames, every replay warm, in the workers' stage.
    fn warm_adrl(global_trains: bool, global_updates_per_tick: usize) -> Adrl {
        let mut cfg = Config::default();
        (cfg.run.algo, cfg.run.actors, cfg.env.frame_stack) = (Algo::Adrl, 2, 1);
        (cfg.ddpg.batch_size, cfg.ddpg.warmup, cfg.ddpg.replay_capacity) = (8, 8, 64);
        cfg.adrl.global_trains_in_workers_stage = global_trains;
        cfg.adrl.global_updates_per_tick = global_updates_per_tick;
        let task = TaskShape { action_dim: 2, obs: ObsShape::Pixels { side: 12 } };
        let mut adrl = Adrl::build(&BuildContext { cfg: &cfg, task, device: Device::Cpu }).unwrap();
        let mut rng = StdRng::seed_from_u64(3);
        fill(&mut adrl.global_replay, 2, &mut rng);
        for r in &mut adrl.worker_replays {
            fill(r, 1, &mut rng);
        }
        assert!(!adrl.state.position.lockstep, "ADRL starts with the workers' stage");
        adrl
    }

    /// Adam steps of Q^c after one due tick.
    fn global_critic_steps(global_trains: bool, per_tick: usize, lockstep: bool) -> i64 {
        let mut adrl = warm_adrl(global_trains, per_tick);
        adrl.state.position.lockstep = lockstep;
        let mut rng = StdRng::seed_from_u64(5);
        assert!(adrl.update(&mut TrainContext { rng: &mut rng, device: Device::Cpu, ticks: 1 }));
        adrl.global.learner.critic_opt.steps
    }

    #[test]
    fn the_global_network_trains_in_the_workers_stage_only_when_asked() {
        assert_eq!(global_critic_steps(false, 1, false), 0, "the paper's workers' stage moved the global network");
        assert_eq!(global_critic_steps(true, 1, false), 1, "adrl.global_trains_in_workers_stage left it alone");
    }

    #[test]
    fn the_global_network_takes_as_many_updates_per_tick_as_asked() {
        assert_eq!(global_critic_steps(false, 1, true), 1, "the paper's global stage: one joint update");
        assert_eq!(global_critic_steps(false, 3, true), 3, "the joint update and two of the global network");
        assert_eq!(global_critic_steps(true, 2, false), 2, "two global-only updates in the workers' stage");
        assert_eq!(global_critic_steps(false, 3, false), 0, "the paper's workers' stage trains no global network");
    }
}
