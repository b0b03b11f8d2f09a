//! Every learning method behind one interface, and the registry that maps `run.algo` to
//! its implementation.
//!
//! The runtime (`crate::runtime`) owns what all methods share: ticks, deadlines, liveness
//! and masking, the iceoryx2 exchange, lockstep episodes (seeds, divergence checks),
//! parameter-broadcast and checkpoint cadence, progress lines, metrics and summary. A
//! [`Method`] owns the rest: which stage each tick is, what it stores from the actors'
//! replies, how it picks the learner's actions (lockstep, central inference), how it trains,
//! what it publishes, what it checkpoints and what its trained policy does in `adrl eval`.
//!
//! Adding a method: one file or folder here with a struct implementing [`MethodKind`] and
//! the roles of [`Method`] (the stage capabilities only for the stages it has), one variant
//! of `config::Algo`, one line in [`REGISTRY`]. DDPG-style methods share `off_policy`.

pub mod a3c;
pub mod act;
pub mod adrl;
pub mod d3pg;
pub mod ddpg;
pub mod ft_comb;
pub mod off_policy;
pub mod onpolicy;
pub mod ppo;

use std::collections::{BTreeMap, HashMap};

use adrl_common::config::{Algo, Config};
use adrl_common::envs::TaskShape;
use adrl_common::nets::{FeatureSource, NetSpec};
use adrl_common::protocol::{Stage, StepHeader, flags};
use anyhow::{Result, bail};
use rand::rngs::StdRng;
use tch::{Device, Tensor};

use crate::records::LossKey;
use crate::replay::Replay;
use crate::schedule::SchedulePosition;
use crate::training::Diagnostics;
use off_policy::Bookkeeping;

pub use adrl_common::nets::ActorPlan;

/// One actor's answer to a tick, checked by the runtime.
pub struct Reply {
    pub header: StepHeader,
    /// The new observation as the actor sent it (an RGB frame).
    pub frame: Vec<u8>,
    /// x^(w) of the new state, from the actor's copy of its worker (empty under central
    /// inference).
    pub features: Vec<f32>,
}

impl Reply {
    pub fn first(&self) -> bool {
        self.header.flags & flags::FIRST != 0
    }

    /// a^(w) = mu^(w)(s^(w)) of the new state.
    pub fn worker_action(&self, dim: usize) -> &[f32] {
        &self.header.worker_action[..dim]
    }

    /// The action applied in the step that led here.
    pub fn applied_action(&self, dim: usize) -> &[f32] {
        &self.header.applied_action[..dim]
    }
}

/// The replies of one tick by actor index.
pub type Replies = BTreeMap<usize, Reply>;

/// One step of the shared world in the lockstep stage, as the runtime assembled it.
pub struct LockstepStep<'a> {
    /// The episode's first state (a reset: no action, no reward).
    pub first: bool,
    pub replies: &'a Replies,
    /// Views live at the new state (those that answered).
    pub live: Vec<bool>,
    /// Every view's frame side by side, zeros for dead views (the replay's layout).
    pub frames: Vec<u8>,
    pub live_mask: u8,
    /// FIRST, or TERMINATED / TRUNCATED of the step.
    pub flags: u32,
    pub reward: f64,
    /// The applied action that led to this state (zeros on the first).
    pub action: &'a [f32],
    /// A_k: the workers' actions at the previous state, where `action` was chosen, and which
    /// views were live there (eq:delta0 is taken over them).
    pub prev_worker_actions: &'a [Vec<f32>],
    pub prev_live: &'a [bool],
}

impl LockstepStep<'_> {
    pub fn done(&self) -> bool {
        self.flags & (flags::TERMINATED | flags::TRUNCATED) != 0
    }

    /// x^(w), f_w and a^(w) of the new state per view (empty / 0 for dead views).
    pub fn view_reports(&self, views: usize, dim: usize) -> ViewReports {
        let features = (0..views).map(|w| self.replies.get(&w).map(|r| r.features.clone()).unwrap_or_default());
        let q = (0..views).map(|w| self.replies.get(&w).map(|r| r.header.q_value as f64).unwrap_or(0.0));
        let actions =
            (0..views).map(|w| self.replies.get(&w).map(|r| r.worker_action(dim).to_vec()).unwrap_or_default());
        ViewReports { features: features.collect(), q_values: q.collect(), worker_actions: actions.collect() }
    }
}

/// What the actors' copies of the workers computed for one state.
pub struct ViewReports {
    pub features: Vec<Vec<f32>>,
    pub q_values: Vec<f64>,
    pub worker_actions: Vec<Vec<f32>>,
}

/// What storing a lockstep step produced, for the episode log.
#[derive(Debug, Clone, Copy, Default)]
pub struct LockstepStored {
    /// r^c (eq:r_c), for methods that train on it.
    pub reward_c: Option<f64>,
}

/// The lockstep action for the next tick, and the attention weights behind it (ADRL).
pub struct LockstepAction {
    pub action: Vec<f32>,
    pub attention: Vec<f64>,
}

/// Where the run is after a tick, for the method's schedule.
#[derive(Debug, Clone, Copy)]
pub struct TickProgress {
    pub stage: Stage,
    /// Environment steps taken so far (the budget's unit).
    pub env_steps: u64,
}

/// What the runtime lends a method while it trains.
pub struct TrainContext<'a> {
    pub rng: &'a mut StdRng,
    pub device: Device,
    /// The ticks this call trains for: 1, or more where the runtime went on ticking while
    /// the previous update ran (`crate::runtime`'s training thread); updates due are
    /// `ddpg.updates_per_tick` per tick either way.
    pub ticks: u64,
}

/// What a method builds its networks from.
pub struct BuildContext<'a> {
    pub cfg: &'a Config,
    pub task: TaskShape,
    pub device: Device,
}

impl BuildContext<'_> {
    pub fn spec(&self) -> NetSpec {
        NetSpec::new(self.cfg, &self.task)
    }

    pub fn views(&self) -> usize {
        self.cfg.run.actors
    }

    /// A replay memory of `views` views at `ddpg.replay_capacity`.
    pub fn replay(&self, views: usize) -> Replay {
        Replay::new(views, self.task.obs, self.cfg.env.frame_stack, self.task.action_dim, self.cfg.ddpg.replay_capacity)
            .with_discount(self.cfg.returns.gamma)
    }
}

/// The window of the progress line and `metrics/train.jsonl`: what a method reports.
#[derive(Debug, Clone, Default)]
pub struct LogWindow {
    /// Exploration level per actor (eps^(w); the baselines' fixed level).
    pub eps: Vec<f64>,
    /// Mean attention weight per view over the window (ADRL; empty otherwise or when no
    /// lockstep step happened in it).
    pub attention: Vec<f64>,
    /// g_w of eq:pool (ADRL).
    pub attention_g: Vec<f64>,
    pub losses: BTreeMap<LossKey, f64>,
    pub worker_replay: Vec<usize>,
    pub global_replay: usize,
}

/// One learning method: ADRL or a baseline, as the roles below. The runtime calls them
/// per tick, in this order: [`Stages::stage`], then (per stage) `exploration` /
/// [`CentralInference::directed_actions`]; after the replies, the stage's storage
/// ([`OwnEpisodes`] or [`Lockstep`]), [`Lockstep::lockstep_action`], `after_tick`; then
/// [`Learn::train`], on the runtime's training thread (hence `Send`), which may still run
/// while the next independent ticks go out.
///
/// The stage-specific roles are capabilities a method has or has not (`None`): a
/// schedule that asks for a stage whose role the method lacks is refused by the runtime in
/// one line, rather than by a default body that fails.
pub trait Method: Stages + Learn + ActingPolicy + Checkpointed + Reporting + Send {
    /// Independent or directed stages: storing each actor's own episodes.
    fn own_episodes(&mut self) -> Option<&mut dyn OwnEpisodes> {
        None
    }

    /// Directed stage: the learner picks the actors' actions (PPO, A3C).
    fn central_inference(&mut self) -> Option<&mut dyn CentralInference> {
        None
    }

    /// Lockstep stage: one shared world, its steps stored and its actions chosen here.
    fn lockstep(&mut self) -> Option<&mut dyn Lockstep> {
        None
    }
}

/// The stage roles as the runtime asks for them: a schedule that asks for a stage whose
/// role its method lacks is a bug in that method, refused in one line.
impl dyn Method {
    pub fn own_episodes_role(&mut self) -> Result<&mut dyn OwnEpisodes> {
        // Probed first: the label is formatted only for the refusal, not on every tick.
        if self.own_episodes().is_none() {
            return Err(lacks(&self.progress_label(), "independent or directed"));
        }
        Ok(self.own_episodes().expect("probed above"))
    }

    pub fn central_inference_role(&mut self) -> Result<&mut dyn CentralInference> {
        // Probed first: the label is formatted only for the refusal, not on every tick.
        if self.central_inference().is_none() {
            return Err(lacks(&self.progress_label(), "directed"));
        }
        Ok(self.central_inference().expect("probed above"))
    }

    pub fn lockstep_role(&mut self) -> Result<&mut dyn Lockstep> {
        // Probed first: the label is formatted only for the refusal, not on every tick.
        if self.lockstep().is_none() {
            return Err(lacks(&self.progress_label(), "lockstep"));
        }
        Ok(self.lockstep().expect("probed above"))
    }
}

fn lacks(method: &str, stage: &str) -> anyhow::Error {
    anyhow::anyhow!("{method} has no {stage} stage, yet its schedule asked for one (a bug in the method's Stages)")
}

/// Which stage each tick is, and where the method's schedule stands.
pub trait Stages {
    /// The stage of the coming tick.
    fn stage(&self) -> Stage;

    /// Independent stage: the exploration level eps of actor `actor` (a = mu(s) + eps N(0, 1)).
    fn exploration(&self, _actor: usize) -> f64 {
        0.0
    }

    /// In an independent stage: the environment step before which `stage`, `exploration`
    /// and `schedule_position` stay what they are now, whatever is stored and trained
    /// meanwhile. The runtime then goes on ticking while an update runs, and stores the
    /// replies once it is done. None (the default): every tick waits for the update.
    fn steady_until(&self) -> Option<u64> {
        None
    }

    /// Count the tick in the method's schedule; Some(line) when the stage changed.
    fn after_tick(&mut self, _tick: &TickProgress) -> Option<String> {
        None
    }

    /// Where the method is in its schedule (ADRL), for the logs.
    fn schedule_position(&self) -> Option<SchedulePosition> {
        None
    }

    /// The method's own schedule is over (ADRL's M iterations); the run then ends.
    fn schedule_done(&self) -> bool {
        false
    }

    /// The stage part of the progress line ("it 2/4 global", "DDPG").
    fn progress_label(&self) -> String;
}

/// Storage of the actors' own episodes (independent and directed ticks).
pub trait OwnEpisodes {
    /// Store the replies of an independent or directed tick.
    fn store_own_episodes(&mut self, stage: Stage, replies: &Replies) -> Result<()>;

    /// An actor missed a tick (dead or masked): whatever episode of its the method tracks is gone.
    fn actor_lost(&mut self, _actor: usize) {}
}

/// Central inference (directed stage).
pub trait CentralInference {
    /// Actions for the addressed actors that are inside an episode; the others start a new one.
    fn directed_actions(&mut self, addressed: &[usize], rng: &mut StdRng) -> Vec<(usize, Vec<f32>)>;
}

/// The lockstep stage: every actor steps one shared world with the learner's action.
pub trait Lockstep {
    /// Store one step of the shared world.
    fn store_lockstep(&mut self, step: &LockstepStep) -> Result<LockstepStored>;

    /// The action every actor applies next, from the state `step` reported.
    fn lockstep_action(&mut self, step: &LockstepStep, rng: &mut StdRng) -> LockstepAction;
}

/// Training, and what the trained networks say about themselves.
pub trait Learn {
    /// One tick's worth of training; returns the number of updates made.
    fn train(&mut self, ctx: &mut TrainContext) -> Result<u64>;

    /// `Diagnostics` of the method's networks by name ("global", "worker0", "net"), on a
    /// fresh sample of finished episodes from their replays; empty where it has none.
    fn diagnostics(&self, _ctx: &mut TrainContext) -> BTreeMap<String, Diagnostics> {
        BTreeMap::new()
    }
}

/// What the method publishes and how its trained policy acts.
pub trait ActingPolicy {
    /// Parameter blobs of the worker networks actors run: (worker index, flat parameters).
    fn worker_params(&self) -> Vec<(usize, Vec<f32>)>;

    /// Parameters in one worker blob (0 when no actor runs a network).
    fn params_per_worker(&self) -> usize;

    /// The deterministic policy: an action from one observation per camera of
    /// `ActorPlan`s (CHW floats in [0, 1]), and the attention weights where the method has
    /// them.
    fn act_deterministic(&self, obs: &[Vec<f32>]) -> (Vec<f32>, Vec<f64>);
}

/// What a checkpoint holds of the method. The defaults checkpoint a DDPG-style method's
/// [`Bookkeeping`] (replays and update budget); the on-policy ones have none.
pub trait Checkpointed {
    /// Every network, target network and optimiser state, by name (shares storage).
    fn checkpoint_tensors(&self) -> Vec<(String, Tensor)>;

    /// Load what `checkpoint_tensors` saved into this freshly built method.
    fn load_checkpoint_tensors(&mut self, saved: &HashMap<String, Tensor>) -> Result<()>;

    /// The replay memories, update clock and losses of a DDPG-style method (None for the
    /// on-policy ones).
    fn bookkeeping(&self) -> Option<&Bookkeeping> {
        None
    }

    fn bookkeeping_mut(&mut self) -> Option<&mut Bookkeeping> {
        None
    }

    /// Non-tensor state for the checkpoint (schedule position, exploration levels).
    fn state(&self) -> serde_json::Value {
        self.bookkeeping().map_or(serde_json::Value::Null, |b| serde_json::json!({ "update_budget": b.clock.budget }))
    }

    fn load_state(&mut self, state: serde_json::Value) -> Result<()> {
        if let Some(b) = self.bookkeeping_mut() {
            b.clock.budget = state["update_budget"].as_f64().unwrap_or(0.0);
        }
        Ok(())
    }

    /// The replay memories, in a fixed order (checkpoints with `runtime.checkpoint_replay`).
    fn replays(&self) -> Vec<&Replay> {
        self.bookkeeping().map(|b| b.replays.iter().collect()).unwrap_or_default()
    }

    fn restore_replays(&mut self, replays: Vec<Replay>) -> Result<()> {
        let kept = self.bookkeeping().map_or(0, |b| b.replays.len());
        if replays.len() != kept {
            bail!("the checkpoint holds {} replay memories, this run keeps {kept}", replays.len());
        }
        if let Some(b) = self.bookkeeping_mut() {
            b.replays = replays;
        }
        Ok(())
    }
}

/// What the method adds to the progress line, `metrics/train.jsonl` and `summary.json`.
pub trait Reporting {
    /// The log window since the last call (and start a new one).
    fn log_window(&mut self) -> LogWindow;

    /// Extra fields of `summary.json` (replay sizes, exploration, schedule position).
    fn summary_fields(&self) -> serde_json::Map<String, serde_json::Value> {
        serde_json::Map::new()
    }

    /// A line for the learner's start-up message about its memory.
    fn memory_note(&self) -> String {
        "no replay".into()
    }
}

/// The static side of a method: its actors, and how to build it.
pub trait MethodKind: Method + Sized + 'static {
    /// What actor `actor` of a run with this config runs.
    fn actor_plan(cfg: &Config, actor: usize) -> ActorPlan;

    fn build(ctx: &BuildContext) -> Result<Self>;
}

/// One line of the registry.
pub struct Entry {
    pub algo: Algo,
    build: fn(&BuildContext) -> Result<Box<dyn Method>>,
    plan: fn(&Config, usize) -> ActorPlan,
}

impl Entry {
    const fn of<M: MethodKind>(algo: Algo) -> Entry {
        Entry { algo, build: build_boxed::<M>, plan: M::actor_plan }
    }
}

fn build_boxed<M: MethodKind>(ctx: &BuildContext) -> Result<Box<dyn Method>> {
    Ok(Box::new(M::build(ctx)?))
}

/// `run.algo` -> implementation.
pub const REGISTRY: &[Entry] = &[
    Entry::of::<adrl::Adrl>(Algo::Adrl),
    Entry::of::<ddpg::Ddpg>(Algo::Ddpg),
    Entry::of::<d3pg::D3pg>(Algo::D3pg),
    Entry::of::<ppo::Ppo>(Algo::Ppo),
    Entry::of::<a3c::A3c>(Algo::A3c),
    Entry::of::<act::Act>(Algo::ActAvg),
    Entry::of::<act::Act>(Algo::ActCnt),
    Entry::of::<act::Act>(Algo::ActMjv),
    Entry::of::<ft_comb::FtComb>(Algo::FtComb),
];

fn entry(algo: Algo) -> &'static Entry {
    REGISTRY.iter().find(|e| e.algo == algo).unwrap_or_else(|| panic!("{algo:?} is missing from the registry"))
}

/// Build the method of `cfg.run.algo` for a task of this shape.
pub fn build(cfg: &Config, task: TaskShape, device: Device) -> Result<Box<dyn Method>> {
    (entry(cfg.run.algo).build)(&BuildContext { cfg, task, device })
}

/// What actor `actor` runs under `cfg`.
pub fn actor_plan(cfg: &Config, actor: usize) -> ActorPlan {
    (entry(cfg.run.algo).plan)(cfg, actor)
}

/// The cameras of a run's actors in actor order (the policy's observations, in `adrl eval`).
pub fn cameras(cfg: &Config) -> Vec<usize> {
    (0..cfg.run.actors).map(|a| actor_plan(cfg, a).camera).collect()
}

/// The distinct cameras a method looks at (the single-view baselines: the front one).
pub fn distinct_cameras(cfg: &Config) -> Vec<usize> {
    let mut c = cameras(cfg);
    c.dedup();
    c
}

/// Plans shared by several methods.
pub mod plans {
    use super::*;

    /// Camera w and worker w for actor w (ADRL, ACT-*, FT-COMB), reporting `features`.
    pub fn camera_per_actor(actor: usize, features: FeatureSource) -> ActorPlan {
        ActorPlan { camera: actor, network: Some(actor), features }
    }

    /// The front camera and the one shared network for every actor (DDPG, D3PG).
    pub fn front_shared_network(_cfg: &Config, _actor: usize) -> ActorPlan {
        ActorPlan { camera: 0, network: Some(0), features: FeatureSource::Encoder }
    }

    /// The front camera, actions from the learner (PPO, A3C).
    pub fn front_central_inference(_cfg: &Config, _actor: usize) -> ActorPlan {
        ActorPlan { camera: 0, network: None, features: FeatureSource::Encoder }
    }
}

/// Whether `algo` gives its actors different cameras (ADRL and the multi-view baselines)
/// rather than copies of the front one.
pub fn multi_view(algo: Algo) -> bool {
    let mut cfg = Config::default();
    cfg.run.algo = algo;
    cfg.run.actors = 2;
    distinct_cameras(&cfg).len() > 1
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_algorithm_is_registered_once() {
        for algo in Algo::ALL {
            assert_eq!(REGISTRY.iter().filter(|e| e.algo == algo).count(), 1, "{algo:?}");
        }
        assert_eq!(REGISTRY.len(), Algo::ALL.len());
    }

    #[test]
    fn every_method_has_the_role_of_its_stage_and_a_missing_role_is_refused_in_one_line() {
        let built = |algo: Algo| {
            let mut cfg = Config::default();
            cfg.run.algo = algo;
            cfg.run.actors = if algo == Algo::Ddpg { 1 } else { 2 };
            cfg.env.observation = adrl_common::config::Observation::State;
            cfg.ddpg.replay_capacity = 64;
            let task = TaskShape { action_dim: 3, obs: adrl_common::envs::ObsShape::Vector { dim: 5 } };
            build(&cfg, task, Device::Cpu).unwrap()
        };
        for algo in Algo::ALL {
            let mut m = built(algo);
            let has = match m.stage() {
                Stage::Independent => m.own_episodes_role().is_ok(),
                Stage::Directed => m.own_episodes_role().is_ok() && m.central_inference_role().is_ok(),
                Stage::Lockstep => m.lockstep_role().is_ok(),
            };
            assert!(has, "{algo:?} lacks the role of its first stage {:?}", m.stage());
        }
        let mut m = built(Algo::FtComb);
        let err = m.own_episodes_role().err().expect("FT-COMB has only the lockstep stage").to_string();
        assert_eq!(
            err,
            "FT-COMB has no independent or directed stage, yet its schedule asked for one (a bug in the method's Stages)"
        );
    }

    #[test]
    fn actors_get_the_cameras_and_networks_of_their_method() {
        let plans = |algo: Algo| {
            let mut c = Config::default();
            c.run.algo = algo;
            (0..4).map(|a| actor_plan(&c, a)).collect::<Vec<_>>()
        };
        let cams = |algo| plans(algo).iter().map(|p| p.camera).collect::<Vec<_>>();
        let nets = |algo| plans(algo).iter().map(|p| p.network).collect::<Vec<_>>();
        for algo in [Algo::D3pg, Algo::Ppo, Algo::A3c] {
            assert_eq!(cams(algo), vec![0, 0, 0, 0], "{algo:?}: front camera copies");
        }
        for algo in [Algo::Adrl, Algo::ActAvg, Algo::ActCnt, Algo::ActMjv, Algo::FtComb] {
            assert_eq!(cams(algo), vec![0, 1, 2, 3], "{algo:?}: one camera per actor");
            assert_eq!(nets(algo), vec![Some(0), Some(1), Some(2), Some(3)], "{algo:?}");
        }
        assert_eq!(nets(Algo::D3pg), vec![Some(0); 4], "one shared network");
        assert_eq!(nets(Algo::Ppo), vec![None; 4], "central inference");
        assert!(multi_view(Algo::Adrl) && !multi_view(Algo::D3pg) && !multi_view(Algo::Ddpg));
    }
}
