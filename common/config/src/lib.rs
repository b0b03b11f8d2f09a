//! Typed configuration: the one place every hyper-parameter lives.
//!
//! Defaults of the structs are the paper's values where it gives them (Setup paragraph:
//! 84x84 frames, 3 conv layers of 32 filters, FC 600/400, replay 1e5, gamma 0.99, actor lr
//! 1e-4, critic lr 1e-3, batch 32, M = 100, gamma_r = 0.1, T_w = 1000). `configs/paper.toml`
//! spells them out; `configs/default.toml` (embedded in the binary) is the CPU-sized run.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

/// Car-Track's tracks as the config checks `env.track` against them (`envs::car` builds
/// them): six seeded loops, the last held out for testing.
pub mod car_tracks {
    pub const TRACKS: usize = 6;
    pub const TEST_TRACK: usize = 5;
    pub const TRAINING_TRACKS: usize = 5;
}

/// Check an endpoint the way the config and the command line take it: `tcp/HOST:PORT`
/// (or `tls/HOST:PORT`).
pub fn check_endpoint(endpoint: &str) -> Result<(), String> {
    let Some(addr) = endpoint.strip_prefix("tcp/").or_else(|| endpoint.strip_prefix("tls/")) else {
        return Err(format!(
            "'{endpoint}' is not a TCP endpoint; write tcp/HOST:PORT (e.g. tcp/0.0.0.0:7447), or tls/HOST:PORT encrypted"
        ));
    };
    match addr.rsplit_once(':') {
        Some((host, port)) if !host.is_empty() && port.parse::<u16>().is_ok_and(|p| p > 0) => Ok(()),
        _ => {
            Err(format!("'{endpoint}' has no HOST:PORT after its scheme; write tcp/HOST:PORT (e.g. tcp/10.0.0.1:7447)"))
        }
    }
}

/// The CPU-sized default run, embedded so `adrl train` works without any file.
pub const DEFAULT_CONFIG_TOML: &str = include_str!("../../../configs/default.toml");

/// Largest number of views (cameras) a task offers; also the protocol's actor-id bound.
pub const MAX_VIEWS: usize = 4;

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub run: RunConfig,
    pub env: EnvConfig,
    pub net: NetConfig,
    pub returns: ReturnsConfig,
    pub exploration: ExplorationConfig,
    pub ddpg: DdpgConfig,
    pub adrl: AdrlConfig,
    pub ppo: PpoConfig,
    pub a3c: A3cConfig,
    pub eval: EvalConfig,
    pub runtime: RuntimeConfig,
}

/// The learning algorithm of a run: ADRL or one of the paper's baselines (section
/// "Baselines"). All share the actors, transport, networks, replay and evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Algo {
    /// Attention over the workers' views, two-stage training (the paper's method).
    Adrl,
    /// One DDPG worker on the front view.
    Ddpg,
    /// Distributed DDPG: every actor on the front view of its own world, one shared replay,
    /// one network.
    D3pg,
    /// PPO (clipped surrogate, GAE), Gaussian policy, front view, one world per actor.
    Ppo,
    /// Advantage actor-critic with n-step returns, Gaussian policy, front view, one world per
    /// actor; run synchronously by the central learner (the A2C form of A3C).
    A3c,
    /// One DDPG worker per view; the applied action is the workers' average.
    ActAvg,
    /// ... the worker action with the least total Euclidean distance to the others.
    ActCnt,
    /// ... per dimension the centre of the most populated of 10 equal bins.
    ActMjv,
    /// One DDPG on the concatenated features of all views.
    FtComb,
}

/// Every algorithm: its name in configs (`run.algo`, as serde spells the variant; a test
/// checks the two agree) and its label as the paper's tables print it. A new method is a
/// variant above and one row here.
const ALGOS: [(Algo, &str, &str); 9] = [
    (Algo::Adrl, "adrl", "ADRL"),
    (Algo::Ddpg, "ddpg", "DDPG"),
    (Algo::D3pg, "d3pg", "D3PG"),
    (Algo::Ppo, "ppo", "PPO"),
    (Algo::A3c, "a3c", "A3C"),
    (Algo::ActAvg, "act-avg", "ACT-AVG"),
    (Algo::ActCnt, "act-cnt", "ACT-CNT"),
    (Algo::ActMjv, "act-mjv", "ACT-MJV"),
    (Algo::FtComb, "ft-comb", "FT-COMB"),
];

impl Algo {
    pub const ALL: [Algo; ALGOS.len()] = {
        let mut all = [Algo::Adrl; ALGOS.len()];
        let mut i = 0;
        while i < ALGOS.len() {
            all[i] = ALGOS[i].0;
            i += 1;
        }
        all
    };

    fn row(self) -> &'static (Algo, &'static str, &'static str) {
        ALGOS.iter().find(|r| r.0 == self).expect("every Algo has a row in ALGOS")
    }

    pub fn name(self) -> &'static str {
        self.row().1
    }

    /// The name as the paper's tables print it.
    pub fn label(self) -> &'static str {
        self.row().2
    }

    pub fn parse(s: &str) -> Result<Algo, String> {
        Algo::ALL.into_iter().find(|a| a.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Algo::ALL.iter().map(|a| a.name()).collect();
            format!("unknown algorithm '{s}'; use one of {}", names.join(", "))
        })
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Task {
    HopperStairs,
    WalkerWall,
    AntMaze,
    /// The standard flat-ground hopper with gymnasium's Hopper-v4/v5 rules: the DDPG
    /// correctness anchor (`configs/anchor-hopper-ddpg.toml`).
    Hopper,
    /// A car on six generated closed tracks: the paper's TORCS experiment in MuJoCo.
    CarTrack,
}

impl Task {
    pub const ALL: [Task; 5] = [Task::HopperStairs, Task::WalkerWall, Task::AntMaze, Task::Hopper, Task::CarTrack];
    /// The paper's multi-view tasks (rendered in `adrl render --task all`).
    pub const PAPER: [Task; 4] = [Task::HopperStairs, Task::WalkerWall, Task::AntMaze, Task::CarTrack];

    pub fn name(self) -> &'static str {
        match self {
            Task::HopperStairs => "hopper-stairs",
            Task::WalkerWall => "walker-wall",
            Task::AntMaze => "ant-maze",
            Task::Hopper => "hopper",
            Task::CarTrack => "car-track",
        }
    }

    pub fn parse(s: &str) -> Result<Task, String> {
        Task::ALL.into_iter().find(|t| t.name() == s).ok_or_else(|| {
            let names: Vec<&str> = Task::ALL.iter().map(|t| t.name()).collect();
            format!("unknown task '{s}'; use one of {}", names.join(", "))
        })
    }
}

/// What a view observes (`env.observation`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Observation {
    /// The camera's rendered RGB frame (the paper); conv encoder.
    Pixels,
    /// The camera's 2D projections of the robot's points and the task's landmarks, with
    /// visibility; MLP encoder.
    Keypoints,
    /// Low-dimensional proprioception (qpos without the root's x (and y), qvel clipped to
    /// +-10), the same for every view; MLP. The DDPG anchor's observation.
    State,
}

impl Observation {
    pub fn name(self) -> &'static str {
        match self {
            Observation::Pixels => "pixels",
            Observation::Keypoints => "keypoints",
            Observation::State => "state",
        }
    }
}

/// How ADRL's global stage reaches the workers (`adrl.global_stage`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GlobalStage {
    /// The paper (Method section): x^(w) is the output of worker w's task-dependent FC
    /// layers (its actor's hidden layers); the global critic loss, on r^c, trains those
    /// layers, Q^c and g; the global actor loss trains mu^c only (the paper's sampled policy
    /// gradient is taken with respect to theta^{mu^c}), and each worker's own losses in this
    /// stage use r^c too. Each worker's encoder (conv) gets gradients only from its own loss.
    Paper,
    /// The paper's routing as this code first read it, kept for comparison: the global
    /// actor loss -Q^c(x, mu^c(x)) also moves x, the workers' actor FC layers, so mu^c can
    /// raise Q^c by moving its own input (suspected in the global policy's collapse on
    /// keypoint views, results/keypoints/).
    PaperActorThroughX,
    /// The earlier routing, kept for comparison: x^(w) is the encoder's output (detached),
    /// the global losses reach the workers only through f_w into their critics' FC layers,
    /// and the workers' own losses use r.
    Encoder,
    /// Not the paper's, the control for a moving input: x^(w) as under `Paper`, but the
    /// global stage trains Q^c, mu^c and g only; the workers, their targets and their
    /// input statistics hold still until the next workers' stage, so the global network
    /// learns on a stationary x_k (results/ladder/: mu^c and Q^c chase an input the joint
    /// update moves at every step).
    FrozenWorkers,
}

/// Car-Track's pedals from the actions (`env.car_pedals`); the paper (TORCS) gives the
/// pedals in [0, 1] and no mapping from a tanh policy's [-1, 1].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CarPedals {
    /// (a + 1) / 2: a zero action, and a fresh tanh policy, holds both pedals half down.
    Shifted,
    /// max(a, 0): a zero action presses neither pedal, as gym_torcs's DDPG kept braking out
    /// of its first exploration.
    Rectified,
    /// Two actions, not three: one pedal axis (a > 0 the throttle at a, a < 0 the brake at
    /// -a) and the steering, as many TORCS DDPG agents drive. Both pedals at once, how the
    /// two-pedal policies crawled (results/car-track/), cannot be expressed; a zero action
    /// presses neither. Measured: DDPG still falls back to a crawl, the brake held alone.
    OneAxis,
}

/// ADRL's attention (`adrl.attention`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum AttentionMode {
    /// eq:pool with g learnt (the paper).
    Learned,
    /// The control that isolates eq:pool: p^(w) = 1 / (live views), g never used, the
    /// rest of ADRL unchanged.
    Uniform,
}

impl GlobalStage {
    /// Whether x^(w) is the workers' actor hidden layers (the paper's routings) rather than
    /// their encoders' output.
    pub fn pools_actor_hidden(self) -> bool {
        matches!(self, GlobalStage::Paper | GlobalStage::PaperActorThroughX | GlobalStage::FrozenWorkers)
    }
}

/// Keys added after run folders were written, whose default is not what those runs did:
/// (key, the value the code behaved as before the key existed). A run's saved config
/// without the key is read with this value ([`Config::load_run`]), so an archived run is
/// evaluated, resumed and matched as it ran.
pub const DEFAULTS_BEFORE_THE_KEY: [(&str, &str); 1] = [
    // The default became "rectified" on 2026-12-24 (results/car-track/); before the key,
    // the pedals were shifted.
    ("env.car_pedals", "\"shifted\""),
];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Folder under which each run gets `<out_dir>/<run_id>/`.
    pub out_dir: PathBuf,
    pub seed: u64,
    /// ADRL or a baseline: adrl, ddpg, d3pg, ppo, a3c, act-avg, act-cnt, act-mjv, ft-comb.
    pub algo: Algo,
    /// Number of actor processes = number of views N_w (at most the task's cameras); the
    /// single-view baselines run this many copies of the front view.
    pub actors: usize,
    /// Budget in environment steps: a lockstep tick is one step of the shared world, an
    /// independent or directed tick one step per actor that stepped. Every method of an
    /// experiment gets the same budget; ADRL spreads its M iterations over it.
    pub total_steps: u64,
    /// Print a progress line every this many ticks.
    pub log_every: u64,
    /// A name for runs that change a method's settings (an ablation or a control, e.g.
    /// "eps0.1"); empty for the method as it is. Experiments put it in the run id, and
    /// reports keep such runs apart from the method's own ("ADRL [eps0.1]").
    pub variant: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    pub task: Task,
    /// What each view observes: "pixels" (the paper), "keypoints" or "state".
    pub observation: Observation,
    /// Side of the square RGB frame fed to the networks (paper: 84).
    pub frame_size: usize,
    /// Render at `frame_size * render_scale` and average down (1 = render at frame size).
    pub render_scale: usize,
    pub frame_stack: usize,
    pub action_repeat: usize,
    /// Episode time limit in agent steps (each `action_repeat` physics steps).
    pub max_episode_steps: usize,
    /// sigma_E^2: variance of Gaussian noise added to every view (on [0,1] pixels).
    pub env_noise_var: f64,
    /// sigma_P^2: variance of the extra noise on the perturbed view (0 = none).
    pub perturbed_view_var: f64,
    /// Which camera is perturbed; absent = chosen from the run seed.
    pub perturbed_view: Option<usize>,
    /// How many cameras are turned away from the robot (irrelevant views), last first.
    pub irrelevant_views: usize,
    /// Car-Track: the track of every episode (0-4 train, 5 is the held-out test track);
    /// absent: each episode drives one of the five training tracks, chosen by its seed.
    pub track: Option<usize>,
    /// Car-Track: `env.track = 5` (the held-out test track) trains on the track the
    /// evaluations drive; refused unless this says it is meant.
    pub train_on_test_track: bool,
    /// Car-Track, gym_torcs's rules (Lillicrap et al.'s TORCS runs): the reward of the block
    /// in which the car leaves the road (its centre past the edge), which ends the episode
    /// (gym_torcs: -1);
    pub car_off_track_reward: f64,
    /// and after this many seconds of an episode (gym_torcs: 500 steps of 20 ms), a block
    /// whose speed along the track is under `car_min_progress_kmh` (gym_torcs: 5 km/h) ends
    /// it: a stopped car does not live out the time limit.
    pub car_stall_after_s: f64,
    pub car_min_progress_kmh: f64,
    /// Car-Track: how the acceleration and braking actions (each in [-1, 1]) become pedal
    /// positions in [0, 1] (`CarPedals`; "one-axis" makes them one action). Default
    /// "rectified": every run that lapped the test track used it; with "shifted" every
    /// learner from state fell back to a car braking against its throttle (results/car-track/).
    pub car_pedals: CarPedals,
    /// Car-Track, state observations: one more float, the share of `car_stall_after_s`
    /// still to run (1 at the start, 0 once the stall rule applies). Without it the stall
    /// rule ends episodes at a time the observation does not hold, and a critic cannot tell
    /// a standing car that goes on from one the rule is about to end. false: the layout
    /// of the runs before 2026-12-24. Measured (results/car-track/): it did not remove the
    /// fall back to a standing car, and lowered the late return on three of three seeds.
    pub car_observe_stall_clock: bool,
    /// Keypoint views: each step also carries every point's image velocity (du/dt, dv/dt
    /// in frame heights per second, from this step's and the previous step's noisy
    /// projections; 0 where the point was not visible in both). Motion read from a stack
    /// of positions is ~0.004 frame heights per step per m/s, below what an MLP on raw
    /// coordinates picks up (results/ladder/). false: positions only (the layout before).
    pub keypoint_velocity: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetConfig {
    /// Conv layers of the view-dependent encoder: one stride per layer (paper: 3 layers).
    pub conv_strides: Vec<i64>,
    pub conv_filters: i64,
    pub conv_kernel: i64,
    /// Linear + LayerNorm + tanh bottleneck after the convs (or the vector encoder's hidden
    /// layers); 0 = paper (flatten feeds FC) / the vector itself.
    pub bottleneck: i64,
    /// Hidden layers (ReLU) of the view-dependent encoder of vector observations
    /// (keypoints, state); empty = none.
    pub vector_encoder: Vec<i64>,
    /// Task-dependent FC layers of every actor and critic (paper: 600, 400).
    pub fc: Vec<i64>,
    /// Where the learner trains: "cpu", or "cuda" (the first GPU; needs the CUDA build,
    /// `. launch/setup.sh --cuda`, and refuses to start in one line without it or without a
    /// device). The actors always act on the CPU.
    pub device: TrainingDevice,
    /// Intra-op threads of libtorch in the learner (actors always use 1); 0 = one per CPU
    /// core: the learner's update runs while the actors wait for the next control, so the
    /// cores they leave idle then are the learner's (docs/bench.md).
    pub learner_threads: i32,
    /// How the workers' updates use those threads: "members" (each thread updates its own
    /// group of workers with one libtorch thread) or "intra-op" (all workers in the same
    /// kernels, each kernel split over the threads by libtorch). The same computation
    /// either way; which is faster depends on what the actors leave idle (docs/bench.md).
    pub learner_parallelism: LearnerParallelism,
    /// Intra-op threads of the updates that run while the actors wait for a lockstep
    /// action (ADRL's joint update, FT-COMB's); 0 = `learner_threads`. Default 1: two
    /// threads made the joint update alone 1.26x faster, but a real 100k run's lockstep
    /// stage ran at 7.7-16 ticks/s with them against 14-29 with one (docs/bench.md). Under
    /// `learner_parallelism = "members"` ADRL's joint update spreads its workers over the
    /// learner's threads instead, each group on one libtorch thread, and this applies to
    /// FT-COMB's and to the joint update under `adrl.global_stage = "paper-actor-through-x"`.
    pub lockstep_update_threads: i32,
    /// Vector views (keypoints, state): standardise every input dimension with its running
    /// mean and standard deviation over the training batches (clipped to +-10), as
    /// state-based RL libraries normalise observations. The statistics are part of the
    /// worker's parameters: saved in checkpoints, sent to the actors with the weights, and
    /// fixed in evaluation. false: raw inputs (the paper's pixels are already in [0, 1]).
    pub input_norm: bool,
}

/// `net.device`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrainingDevice {
    Cpu,
    Cuda,
}

/// `net.learner_parallelism`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LearnerParallelism {
    Members,
    IntraOp,
}

impl Config {
    /// The first setting (as "key = value here / there") in which `other` would train
    /// differently; None when only how the run is executed differs: the learner's threads
    /// and how the workers' update uses them, where the actors run and where the run
    /// folder is (a run resumed by a newer build, on another machine or in another
    /// checkout, is the same run).
    pub fn learning_difference(&self, other: &Config) -> Option<String> {
        let normal = |c: &Config| {
            let mut c = c.clone();
            // Where the run folder lives: a run archived in one checkout and read in another.
            c.run.out_dir = PathBuf::new();
            c.net.learner_threads = 0;
            c.net.learner_parallelism = LearnerParallelism::Members;
            c.net.lockstep_update_threads = 1;
            c.runtime.start_wait_ms = 0;
            c.runtime.listen = None;
            c.runtime.tls_certificate = None;
            c.runtime.tls_private_key = None;
            c.runtime.remote_views.clear();
            c.runtime.zenoh_config = None;
            c.runtime.insecure = false;
            // Car-Track's own rules do nothing on the other tasks: a default changed since
            // (car_pedals, 2026-12-24) must not make an archived hopper run another run.
            if c.env.task != Task::CarTrack {
                let d = EnvConfig::default();
                c.env.track = d.track;
                c.env.train_on_test_track = d.train_on_test_track;
                c.env.car_off_track_reward = d.car_off_track_reward;
                c.env.car_stall_after_s = d.car_stall_after_s;
                c.env.car_min_progress_kmh = d.car_min_progress_kmh;
                c.env.car_pedals = d.car_pedals;
                c.env.car_observe_stall_clock = d.car_observe_stall_clock;
            }
            c
        };
        let (a, b) = (normal(self), normal(other));
        if a == b {
            return None;
        }
        let (ta, tb) = (a.to_toml(), b.to_toml());
        let mut section = String::new();
        for (la, lb) in ta.lines().zip(tb.lines()) {
            if la.starts_with('[') {
                section = la.trim_matches(|c| c == '[' || c == ']').to_string();
            }
            if la != lb {
                return Some(format!("{section}: {} / {}", la.trim(), lb.trim()));
            }
        }
        Some("a setting differs".into())
    }
}

impl NetConfig {
    /// `learner_threads` with 0 resolved to this machine's cores.
    pub fn learner_threads(&self) -> i32 {
        match self.learner_threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get() as i32),
            n => n,
        }
    }

    /// libtorch's intra-op threads in the learner: 1 where the workers' updates spread over
    /// threads of their own ("members"), the learner's threads otherwise. Measured on the
    /// keypoint DDPG run (one network, batch 100): 100 updates/s on one intra-op thread
    /// against 61 on two, whose OpenMP wake-ups took a fifth of the learner's CPU (perf).
    pub fn intra_op_threads(&self) -> i32 {
        match self.learner_parallelism {
            LearnerParallelism::Members => 1,
            LearnerParallelism::IntraOp => self.learner_threads(),
        }
    }

    /// `lockstep_update_threads` with 0 resolved to `learner_threads()`.
    pub fn lockstep_threads(&self) -> i32 {
        match self.lockstep_update_threads {
            0 => self.learner_threads(),
            n => n,
        }
    }

    /// Threads the workers' update spreads its members over (`learner_parallelism`).
    pub fn member_threads(&self) -> usize {
        match self.learner_parallelism {
            LearnerParallelism::Members => self.learner_threads() as usize,
            LearnerParallelism::IntraOp => 1,
        }
    }
}

/// What every method maximises: the discounted return.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ReturnsConfig {
    /// The discount of every method's returns (the critics' targets, GAE, the Monte-Carlo
    /// returns the diagnostics compare Q with).
    pub gamma: f64,
}

impl Default for ReturnsConfig {
    fn default() -> Self {
        ReturnsConfig { gamma: 0.99 }
    }
}

/// How every off-policy method explores (DDPG, D3PG, ACT-*, FT-COMB, ADRL), in the actor
/// process and in the learner's central inference alike: the first `random_steps` act
/// uniformly at random, then a = mu(s) + eps N(0, 1), clamped to [-1, 1], with eps =
/// `noise_std` (ADRL: eps^(w) of its deviation rule, `noise_std` until one is measured).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExplorationConfig {
    /// eps of the DDPG-style methods; ADRL's eps^(w) before any deviation has been
    /// measured and with fewer than two live views.
    pub noise_std: f64,
    /// The first this many environment steps act uniformly at random (warm-up data).
    pub random_steps: u64,
    /// Whether the networks may train while the actors still act at random (the first
    /// `random_steps`). false: the first update waits for the end of the random steps
    /// (and for `ddpg.warmup` stored transitions), so no network trains for thousands of
    /// updates on data its policy never produced; true: only `ddpg.warmup` gates them (the
    /// behaviour of the runs before 2026-12-20).
    pub update_during_random: bool,
}

impl Default for ExplorationConfig {
    fn default() -> Self {
        ExplorationConfig { noise_std: 0.3, random_steps: 0, update_during_random: true }
    }
}

/// Keys that moved to another section, as (old, new). A run folder written before the move
/// (an archive, a run to resume) is read with each old key under its new name; a `--set`
/// of an old key is refused with the new name.
pub const MOVED_KEYS: [(&str, &str); 4] = [
    ("ddpg.gamma", "returns.gamma"),
    ("adrl.eps_init", "exploration.noise_std"),
    ("ddpg.random_steps", "exploration.random_steps"),
    ("ddpg.update_during_random", "exploration.update_during_random"),
];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DdpgConfig {
    pub replay_capacity: usize,
    pub actor_lr: f64,
    pub critic_lr: f64,
    pub batch_size: usize,
    /// Soft target update rate.
    pub tau: f64,
    /// Transitions in a replay before its network starts training.
    pub warmup: usize,
    /// Gradient updates per network per environment tick.
    pub updates_per_tick: f64,
    /// lambda of lambda * mean(u^2) over a deterministic actor's pre-tanh outputs u, added
    /// to its loss: every DDPG-family actor (DDPG, D3PG, the workers of ACT-* and ADRL,
    /// ADRL's mu^c, FT-COMB's actor). 0 is the paper's DDPG. Why it exists: Adam divides
    /// out the shrinking gradient of a saturating tanh, so an actor whose critic favours a
    /// bound pushes |u| on; past |u| ~ 9, tanh'(u) is 0 in f32 and the actor gets no
    /// gradient at all, stuck at the bounds (results/keypoints: mean |u| of 20 to 170).
    pub pre_tanh_penalty: f64,
    /// DDPG's and D3PG's network: the actor's passes on a second core beside the critic's,
    /// its loss on the critic from before this update's step (one update of staleness; the
    /// critic's TD target is unchanged), so that an update of one network takes about the
    /// longer of the two passes, not their sum (docs/bench.md). false: the actor loss reads
    /// the stepped critic (Lillicrap et al.). CPU only; elsewhere the two run in order.
    pub actor_beside_critic: bool,
    /// DDPG's and D3PG's network: TD3's three changes (Fujimoto et al. 2018) instead of
    /// Lillicrap et al.'s update: a second critic, the TD target on the smaller of the two
    /// target critics at a smoothed target action, and the actor and every target updated
    /// once per `td3_policy_delay` critic updates. false: DDPG (the paper's baselines).
    /// Why it exists: DDPG from state on Car-Track falls back to a standing car with its
    /// critic 2-5x over the return; with TD3 no late evaluation stood and Q met the return
    /// (0.98-1.26x) on three seeds (results/car-track/).
    pub td3: bool,
    /// TD3's target action: mu'(s') + clip(N(0, td3_target_noise^2), +-td3_noise_clip),
    /// clipped to [-1, 1] (TD3: 0.2 and 0.5) ...
    pub td3_target_noise: f64,
    pub td3_noise_clip: f64,
    /// ... and its critic updates per actor update (TD3: 2).
    pub td3_policy_delay: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdrlConfig {
    /// M: iterations of (workers' stage, global stage), spread over `run.total_steps`.
    pub iterations: usize,
    /// M_w / M_c at the first iteration (paper: 10) ...
    pub stage_ratio_first: f64,
    /// ... and at the last (paper: 0.1); geometric in between.
    pub stage_ratio_last: f64,
    /// gamma_r of eq:r_c.
    pub deviation_weight: f64,
    /// Initial value of every attention parameter g_w of eq:pool (the paper gives none;
    /// small, so that early critic values do not saturate the softmax).
    pub attention_init: f64,
    /// T_w: window of delta^(w) averaged for eps^(w).
    pub eps_window: usize,
    /// eps^(w) = eps_scale * mean_T(delta^(w)) / dim(a), clamped to [eps_min, eps_max]:
    /// linear in the mean deviation (paper), per action dimension so that one scale fits
    /// every task (delta^(w) / dim(a) is a mean squared disagreement in [0, 4]).
    pub eps_scale: f64,
    pub eps_min: f64,
    pub eps_max: f64,
    /// How the global stage trains the workers: "paper", "paper-actor-through-x",
    /// "encoder" or "frozen-workers" (see `GlobalStage`).
    pub global_stage: GlobalStage,
    /// The global network's warm-up: its first this many lockstep steps act uniformly at
    /// random (0: none, the paper's). `exploration.random_steps` gives the workers' replays their
    /// random-action cover; the global replay only ever holds lockstep steps, which come
    /// after it, so without this mu^c's critic sees nothing but its own first policy.
    pub global_random_steps: u64,
    /// "learned" (eq:pool, the paper) or "uniform" (p = 1/N: the control that isolates
    /// the attention).
    pub attention: AttentionMode,
    /// x_k standardised over its components (a LayerNorm without parameters) before Q^c and
    /// mu^c read it. Not the paper's (false): x_k is a sum of the workers' unnormalised ReLU
    /// activations, and with the workers frozen in the global stage Q^c diverged on it
    /// (results/ladder/).
    pub pooled_norm: bool,
    /// Not the paper's (false: the global network trains in its own stage only): every
    /// update of the workers' stage is followed by one of Q^c, mu^c and g alone on a batch
    /// of the global replay (the workers held, as under `GlobalStage::FrozenWorkers`), so the
    /// global network gets more of the run's updates (~55k of 100k steps under ratio1,
    /// against ~41k). Measured (results/ladder/, 3 seeds): late mean 536.8 against 414.7
    /// without it.
    pub global_trains_in_workers_stage: bool,
    /// Updates of the global network per due tick (paper: 1). Above 1, the tick's update
    /// (the joint one in the global stage; with `global_trains_in_workers_stage`, the
    /// global-only one in the workers' stage) is followed by more of Q^c, mu^c and g alone,
    /// each on a fresh batch of the global replay, the workers held. Not the paper's: the
    /// ladder's A/Bs point at the global network's share of the updates.
    pub global_updates_per_tick: usize,
}

/// PPO (Schulman et al. 2017); the paper gives no values, these are the usual MuJoCo ones.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Steps each actor collects before an update.
    pub rollout_steps: usize,
    pub epochs: usize,
    pub minibatch_size: usize,
    pub lr: f64,
    pub clip: f64,
    pub gae_lambda: f64,
    pub value_coef: f64,
    pub entropy_coef: f64,
    /// log sigma of the Gaussian policy at the start (learned, state-independent).
    pub init_log_std: f64,
    pub max_grad_norm: f64,
}

/// A3C (Mnih et al. 2016): n-step returns, one gradient step per rollout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct A3cConfig {
    /// t_max: steps each actor collects before an update.
    pub n_steps: usize,
    pub lr: f64,
    pub value_coef: f64,
    pub entropy_coef: f64,
    pub init_log_std: f64,
    pub max_grad_norm: f64,
}

/// `adrl eval`: the paper's evaluation protocol (section "Comparison with Baselines").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Episodes with the deterministic policy (paper: 100).
    pub episodes: usize,
    /// sigma_E^2 added to all views during evaluation (paper: 0.01).
    pub env_noise_var: f64,
    /// Reset seeds of evaluation episodes start here (apart from training's).
    pub seed: u64,
    /// During training: evaluate the deterministic policy every this many environment
    /// steps in the learner (0 = never), into `metrics/eval.jsonl`.
    pub every_steps: u64,
    /// ... with this many episodes each time.
    pub during_training_episodes: usize,
    /// In the late window (the last `LATE_SHARE` of `run.total_steps`, whose evaluations
    /// make a run's late mean), evaluate every this many steps instead (0 = every_steps).
    /// More policies in the window narrow a seed's late mean without changing what it
    /// estimates: a DDPG-family policy's return swings by hundreds between evaluations.
    pub late_every_steps: u64,
    /// Car-Track: the track every evaluation drives (default: the held-out test track 5,
    /// as the paper tested on a track it did not train on).
    pub track: Option<usize>,
}

/// The share of the budget whose in-training evaluations make a run's late mean (the
/// report's "late mean": at 100k steps, the evaluations due at 80k-100k).
pub const LATE_SHARE: f64 = 0.2;

/// The first step of the late window of a run of `total_steps`.
pub fn late_window_start(total_steps: u64) -> u64 {
    ((1.0 - LATE_SHARE) * total_steps as f64).round() as u64
}

impl EvalConfig {
    /// The step the in-training evaluation after `env_steps` is due at (u64::MAX: none),
    /// on the grid of `every_steps`, and in the late window on `late_every_steps`'s.
    pub fn next_due(&self, env_steps: u64, total_steps: u64) -> u64 {
        let after = |k: u64| (env_steps / k + 1) * k;
        let regular = match self.every_steps {
            0 => return u64::MAX,
            k => after(k),
        };
        match self.late_every_steps {
            0 => regular,
            k => regular.min(after(k).max(late_window_start(total_steps))),
        }
    }

    /// Car-Track: the track evaluations drive.
    pub fn track(&self) -> usize {
        self.track.unwrap_or(crate::car_tracks::TEST_TRACK)
    }

    /// The environment settings of an evaluation: training's, on the evaluation track.
    pub fn env(&self, env: &EnvConfig) -> EnvConfig {
        let mut e = env.clone();
        if e.task == Task::CarTrack {
            e.track = Some(self.track());
        }
        e
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    /// Publish worker parameters to the actors every K learner updates.
    pub param_every_updates: u64,
    /// An actor silent for this long is treated as dead (its view masked).
    pub actor_deadline_ms: u64,
    /// Before its first tick the learner waits this long for every view's actor to say
    /// hello, then starts with those there (the others join when they come). Without it a
    /// fast run trains its first hundreds of ticks on whichever view started first.
    pub start_wait_ms: u64,
    /// How long an actor waits for the learner before it gives up and exits: long enough
    /// for a learner restart to load its networks. While the learner evaluates, or writes
    /// the replay memories into a checkpoint or reads them back on resume, it sends
    /// keep-alives, so those may take longer.
    pub learner_deadline_ms: u64,
    /// The same for an actor on another host (`adrl actor --connect`): it has no supervisor
    /// to start it again, so it waits out a learner restart or a partition longer (zenoh
    /// reconnects by itself when the link returns) and says what it waits for meanwhile.
    pub remote_learner_deadline_ms: u64,
    /// Checkpoint every this many ticks (0 = only at the end).
    pub checkpoint_every_ticks: u64,
    /// Keep the replay memories in checkpoints (large at paper scale).
    pub checkpoint_replay: bool,
    /// In an independent stage, the ticks go on while an update runs (for at most one
    /// update's worth of `ddpg.updates_per_tick`); false: each tick waits for the updates
    /// due before it (the update of one tick still overlaps the actors' next step).
    pub overlap_updates: bool,
    /// Runs that repeat exactly: a fixed `run.seed` gives the same episodes, updates and
    /// evaluations, run after run. The ticks wait for the updates due before them (as
    /// `overlap_updates = false`), parameters go out before the tick that uses them and
    /// the actors wait for them, at some cost in speed. An actor that misses its deadline
    /// (masked) or restarts still changes the run.
    pub deterministic: bool,
    /// Endpoint (`tcp/HOST:PORT`, or `tls/HOST:PORT` encrypted) the learner listens on for
    /// actors on other hosts, over zenoh; absent = no port is opened (all actors local,
    /// over iceoryx2).
    pub listen: Option<String>,
    /// A `tls/` listen endpoint's certificate (PEM; its subject names the learner's host as
    /// the actors connect to it) and private key (PEM). Actors check it with
    /// `adrl actor --tls-root-ca` (the CA that signed it).
    pub tls_certificate: Option<PathBuf>,
    pub tls_private_key: Option<PathBuf>,
    /// Views whose actors run on other hosts (`adrl actor --connect`): the supervisor does
    /// not start them here. Needs `listen`.
    pub remote_views: Vec<usize>,
    /// A zenoh config file (JSON5) for the learner's session: TLS, user/password
    /// authentication, interfaces. The endpoint and scouting settings are ours.
    pub zenoh_config: Option<PathBuf>,
    /// Listen beyond loopback without authenticating the actors. Off by default: a
    /// `listen` address other hosts can reach needs credentials (`ADRL_ZENOH_CREDENTIALS`,
    /// never this file, which the learner serves to its actors) or this set to true.
    pub insecure: bool,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            out_dir: PathBuf::from("runs"),
            seed: 1,
            algo: Algo::Adrl,
            actors: 4,
            total_steps: 30_000_000,
            log_every: 1000,
            variant: String::new(),
        }
    }
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            task: Task::HopperStairs,
            observation: Observation::Pixels,
            frame_size: 84,
            render_scale: 1,
            frame_stack: 3,
            action_repeat: 4,
            max_episode_steps: 1000,
            env_noise_var: 0.0,
            perturbed_view_var: 0.0,
            perturbed_view: None,
            irrelevant_views: 0,
            track: None,
            train_on_test_track: false,
            car_off_track_reward: -1.0,
            car_stall_after_s: 10.0,
            car_min_progress_kmh: 5.0,
            car_pedals: CarPedals::Rectified,
            car_observe_stall_clock: false,
            keypoint_velocity: false,
        }
    }
}

impl Default for NetConfig {
    fn default() -> Self {
        NetConfig {
            conv_strides: vec![2, 1, 1],
            conv_filters: 32,
            conv_kernel: 3,
            bottleneck: 0,
            vector_encoder: Vec::new(),
            fc: vec![600, 400],
            device: TrainingDevice::Cpu,
            learner_threads: 0,
            learner_parallelism: LearnerParallelism::Members,
            lockstep_update_threads: 1,
            input_norm: false,
        }
    }
}

impl Default for DdpgConfig {
    fn default() -> Self {
        DdpgConfig {
            replay_capacity: 100_000,
            actor_lr: 1e-4,
            critic_lr: 1e-3,
            batch_size: 32,
            tau: 0.001,
            warmup: 1000,
            updates_per_tick: 1.0,
            pre_tanh_penalty: 0.0,
            actor_beside_critic: false,
            td3: false,
            td3_target_noise: 0.2,
            td3_noise_clip: 0.5,
            td3_policy_delay: 2,
        }
    }
}

impl Default for AdrlConfig {
    fn default() -> Self {
        AdrlConfig {
            iterations: 100,
            stage_ratio_first: 10.0,
            stage_ratio_last: 0.1,
            deviation_weight: 0.1,
            attention_init: 0.1,
            eps_window: 1000,
            eps_scale: 1.0,
            eps_min: 0.05,
            eps_max: 0.5,
            global_stage: GlobalStage::Paper,
            global_random_steps: 0,
            attention: AttentionMode::Learned,
            pooled_norm: false,
            global_trains_in_workers_stage: false,
            global_updates_per_tick: 1,
        }
    }
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            rollout_steps: 512,
            epochs: 10,
            minibatch_size: 64,
            lr: 3e-4,
            clip: 0.2,
            gae_lambda: 0.95,
            value_coef: 0.5,
            entropy_coef: 0.0,
            init_log_std: -0.5,
            max_grad_norm: 0.5,
        }
    }
}

impl Default for A3cConfig {
    fn default() -> Self {
        A3cConfig {
            n_steps: 20,
            lr: 1e-4,
            value_coef: 0.5,
            entropy_coef: 1e-4,
            init_log_std: -0.5,
            max_grad_norm: 40.0,
        }
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            episodes: 100,
            env_noise_var: 0.01,
            seed: 1_000_000,
            every_steps: 0,
            during_training_episodes: 10,
            late_every_steps: 0,
            track: None,
        }
    }
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        RuntimeConfig {
            param_every_updates: 100,
            actor_deadline_ms: 3000,
            start_wait_ms: 30_000,
            learner_deadline_ms: 60_000,
            remote_learner_deadline_ms: 600_000,
            checkpoint_every_ticks: 10_000,
            checkpoint_replay: false,
            overlap_updates: true,
            deterministic: false,
            listen: None,
            tls_certificate: None,
            tls_private_key: None,
            remote_views: Vec::new(),
            zenoh_config: None,
            insecure: false,
        }
    }
}

/// The message of the first failed check.
fn first_failed<const N: usize>(checks: [(bool, String); N]) -> Option<String> {
    checks.into_iter().find(|(ok, _)| !ok).map(|(_, msg)| msg)
}

/// A config error: one line naming the problem and the fix.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ConfigError(pub String);

impl Config {
    /// Parse TOML text (unknown keys and wrong types are errors), then validate ranges.
    pub fn from_toml(text: &str, origin: &str) -> Result<Config, ConfigError> {
        if let Some(moved) = with_moved_keys_renamed(text) {
            return Config::from_toml(&moved, origin);
        }
        let cfg: Config = toml::from_str(text).map_err(|e| {
            let msg = e.message().trim().to_string();
            let at = e
                .span()
                .map(|s| {
                    let line = text[..s.start.min(text.len())].matches('\n').count() + 1;
                    match key_at(text, s.start) {
                        Some(key) => format!(" at line {line} (key {key})"),
                        None => format!(" at line {line}"),
                    }
                })
                .unwrap_or_default();
            ConfigError(format!("config {origin}{at}: {msg} (see configs/paper.toml for every key and its type)"))
        })?;
        cfg.validate().map_err(|e| ConfigError(format!("config {origin}: {e}")))?;
        Ok(cfg)
    }

    /// Load `path` (or the embedded default) and apply `key.path=value` overrides.
    pub fn load(path: Option<&Path>, overrides: &[String]) -> Result<Config, ConfigError> {
        let (text, origin) = match path {
            Some(p) => (
                std::fs::read_to_string(p).map_err(|e| {
                    ConfigError(format!(
                        "cannot read config file {}: {e}; pass an existing file to --config",
                        p.display()
                    ))
                })?,
                p.display().to_string(),
            ),
            None => (DEFAULT_CONFIG_TOML.to_string(), "(embedded default)".to_string()),
        };
        if overrides.is_empty() {
            return Config::from_toml(&text, &origin);
        }
        let doc: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| ConfigError(format!("config {origin}: {}", e.message().trim())))?;
        overridden(doc, overrides, &format!("{origin} with --set"))
    }

    /// A run folder's own `config.toml`, keys it predates read as the run ran
    /// ([`DEFAULTS_BEFORE_THE_KEY`]); every reader of a run's config goes through here.
    pub fn load_run(run_dir: &Path) -> Result<Config, ConfigError> {
        let path = run_dir.join("config.toml");
        let text = std::fs::read_to_string(&path).map_err(|e| {
            ConfigError(format!("cannot read {}: {e}; is {} a run folder?", path.display(), run_dir.display()))
        })?;
        let origin = path.display().to_string();
        let mut doc: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| ConfigError(format!("config {origin}: {}", e.message().trim())))?;
        for (key, before) in DEFAULTS_BEFORE_THE_KEY {
            let (section, name) = key.split_once('.').expect("section.key");
            let value: toml::Value = format!("v = {before}").parse::<toml::Table>().expect("a TOML value")["v"].clone();
            if let Some(t) = doc.get_mut(section).and_then(|t| t.as_table_mut()) {
                t.entry(name).or_insert(value);
            }
        }
        Config::from_toml(&toml::to_string(&doc).expect("a parsed table serialises"), &origin)
    }

    /// This config with `key.path=value` overrides (a user's `--set` or an experiment file's
    /// `set` lists) applied on top, checked as a whole; `origin` names them in errors.
    pub fn with_overrides(&self, overrides: &[String], origin: &str) -> Result<Config, ConfigError> {
        if overrides.is_empty() {
            return Ok(self.clone());
        }
        overridden(toml::Table::try_from(self).expect("a config serialises to a table"), overrides, origin)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("config serialises")
    }

    /// Range checks serde cannot express. Each message says which key and what is allowed.
    pub fn validate(&self) -> Result<(), String> {
        if let Some(msg) = self.range_error().or_else(|| self.env_error()).or_else(|| self.method_error()) {
            return Err(msg);
        }
        self.runtime_error()?;
        let (e, n) = (&self.env, &self.net);
        // The encoder must leave at least one pixel.
        if e.observation == Observation::Pixels && self.conv_output_side() < 1 {
            return Err(format!(
                "net.conv_strides {:?} with kernel {} shrink a {}x{} frame to nothing; use a larger env.frame_size or smaller strides",
                n.conv_strides, n.conv_kernel, e.frame_size, e.frame_size
            ));
        }
        Ok(())
    }

    /// The first count, size, interval, deadline or rate out of its range.
    fn range_error(&self) -> Option<String> {
        let (r, e, n, d, a) = (&self.run, &self.env, &self.net, &self.ddpg, &self.adrl);
        let (p, a3, ev, rt) = (&self.ppo, &self.a3c, &self.eval, &self.runtime);
        // Every count, size, interval, deadline and rate: (key, value, what it must be).
        let mut v = Checks::default();
        v.at_least("run.actors", r.actors, 1);
        v.at_least("run.total_steps", r.total_steps, 1);
        v.at_least("run.log_every", r.log_every, 1);
        v.within("env.frame_size", e.frame_size, 8, 512);
        v.within("env.render_scale", e.render_scale, 1, 8);
        v.within("env.frame_stack", e.frame_stack, 1, 16);
        v.at_least("env.action_repeat", e.action_repeat, 1);
        v.at_least("env.max_episode_steps", e.max_episode_steps, 1);
        v.non_negative("env.env_noise_var", e.env_noise_var);
        v.non_negative("env.perturbed_view_var", e.perturbed_view_var);
        v.finite("env.car_off_track_reward", e.car_off_track_reward);
        v.non_negative("env.car_stall_after_s", e.car_stall_after_s);
        v.non_negative("env.car_min_progress_kmh", e.car_min_progress_kmh);
        v.at_least("net.conv_filters", n.conv_filters, 1);
        v.at_least("net.conv_kernel", n.conv_kernel, 1);
        v.at_least("net.bottleneck", n.bottleneck, 0);
        v.at_least("net.learner_threads", n.learner_threads, 0);
        v.at_least("net.lockstep_update_threads", n.lockstep_update_threads, 0);
        v.positive("ddpg.actor_lr", d.actor_lr);
        v.positive("ddpg.critic_lr", d.critic_lr);
        v.in_unit("returns.gamma", self.returns.gamma);
        v.in_unit("ddpg.tau", d.tau);
        v.at_least("ddpg.batch_size", d.batch_size, 1);
        v.non_negative("ddpg.updates_per_tick", d.updates_per_tick);
        v.non_negative("ddpg.pre_tanh_penalty", d.pre_tanh_penalty);
        v.non_negative("ddpg.td3_target_noise", d.td3_target_noise);
        v.non_negative("ddpg.td3_noise_clip", d.td3_noise_clip);
        v.at_least("ddpg.td3_policy_delay", d.td3_policy_delay, 1);
        v.at_least("adrl.iterations", a.iterations, 1);
        v.positive("adrl.stage_ratio_first", a.stage_ratio_first);
        v.positive("adrl.stage_ratio_last", a.stage_ratio_last);
        v.non_negative("adrl.deviation_weight", a.deviation_weight);
        v.finite("adrl.attention_init", a.attention_init);
        v.at_least("adrl.eps_window", a.eps_window, 1);
        v.at_least("adrl.global_updates_per_tick", a.global_updates_per_tick, 1);
        v.non_negative("adrl.eps_scale", a.eps_scale);
        v.non_negative("adrl.eps_min", a.eps_min);
        v.non_negative("adrl.eps_max", a.eps_max);
        v.non_negative("exploration.noise_std", self.exploration.noise_std);
        v.at_least("ppo.rollout_steps", p.rollout_steps, 1);
        v.at_least("ppo.epochs", p.epochs, 1);
        v.at_least("ppo.minibatch_size", p.minibatch_size, 1);
        v.positive("ppo.lr", p.lr);
        v.positive("ppo.clip", p.clip);
        v.non_negative("ppo.gae_lambda", p.gae_lambda);
        v.non_negative("ppo.value_coef", p.value_coef);
        v.non_negative("ppo.entropy_coef", p.entropy_coef);
        v.finite("ppo.init_log_std", p.init_log_std);
        v.positive("ppo.max_grad_norm", p.max_grad_norm);
        v.at_least("a3c.n_steps", a3.n_steps, 1);
        v.positive("a3c.lr", a3.lr);
        v.non_negative("a3c.value_coef", a3.value_coef);
        v.non_negative("a3c.entropy_coef", a3.entropy_coef);
        v.finite("a3c.init_log_std", a3.init_log_std);
        v.positive("a3c.max_grad_norm", a3.max_grad_norm);
        v.at_least("eval.episodes", ev.episodes, 1);
        v.non_negative("eval.env_noise_var", ev.env_noise_var);
        v.at_least("eval.during_training_episodes", ev.during_training_episodes, 1);
        v.at_least("runtime.param_every_updates", rt.param_every_updates, 1);
        v.at_least("runtime.actor_deadline_ms", rt.actor_deadline_ms, 1);
        v.at_least("runtime.learner_deadline_ms", rt.learner_deadline_ms, 1);
        v.at_least("runtime.remote_learner_deadline_ms", rt.remote_learner_deadline_ms, 1);
        v.first
    }

    /// The first rule of the views and the tasks a config breaks.
    fn env_error(&self) -> Option<String> {
        let (e, ev) = (&self.env, &self.eval);
        let checks: [(bool, String); 7] = [
            (
                !e.keypoint_velocity || e.observation == Observation::Keypoints,
                "env.keypoint_velocity is for keypoint views: set env.observation = \"keypoints\" or leave it false"
                    .into(),
            ),
            (
                e.perturbed_view.is_none_or(|v| v < MAX_VIEWS),
                format!("env.perturbed_view must be a camera index 0..{MAX_VIEWS}"),
            ),
            (
                e.irrelevant_views < MAX_VIEWS,
                format!("env.irrelevant_views must leave one relevant camera: use 0..{}", MAX_VIEWS - 1),
            ),
            (
                e.track.is_none_or(|t| t < crate::car_tracks::TRACKS),
                format!("env.track must be a track index 0..{} (5 is the test track)", crate::car_tracks::TRACKS),
            ),
            (
                e.task != Task::CarTrack || e.track != Some(crate::car_tracks::TEST_TRACK) || e.train_on_test_track,
                format!(
                    "env.track = {} is the held-out test track the evaluations drive: train on 0-{} (or leave env.track out), or set env.train_on_test_track = true if that is meant",
                    crate::car_tracks::TEST_TRACK,
                    crate::car_tracks::TRAINING_TRACKS - 1
                ),
            ),
            (
                ev.track.is_none_or(|t| t < crate::car_tracks::TRACKS),
                format!("eval.track must be a track index 0..{} (5 is the test track)", crate::car_tracks::TRACKS),
            ),
            (
                ev.late_every_steps == 0 || ev.every_steps > 0,
                "eval.late_every_steps densifies the in-training evaluations of eval.every_steps: set eval.every_steps > 0 too (or leave eval.late_every_steps at 0)".into(),
            ),
        ];
        first_failed(checks)
    }

    /// The first rule of the networks and the methods a config breaks.
    fn method_error(&self) -> Option<String> {
        let (r, e, n, d, a, p) = (&self.run, &self.env, &self.net, &self.ddpg, &self.adrl, &self.ppo);
        let checks: [(bool, String); 11] = [
            (
                !n.input_norm || e.observation != Observation::Pixels,
                "net.input_norm is for vector views (keypoints, state); pixels are already in [0, 1]".into(),
            ),
            (
                r.variant.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '.' || c == '-'),
                format!("run.variant = '{}': use lowercase letters, digits, '.' and '-' (it names folders)", r.variant),
            ),
            (
                r.actors <= MAX_VIEWS,
                format!("run.actors = {} but a task has only {MAX_VIEWS} cameras; use 1 to {MAX_VIEWS}", r.actors),
            ),
            (
                !n.conv_strides.is_empty() && n.conv_strides.iter().all(|&s| s >= 1),
                "net.conv_strides needs >= 1 layer, each stride >= 1".into(),
            ),
            (
                !n.fc.is_empty() && n.fc.iter().all(|&u| u >= 1) && n.vector_encoder.iter().all(|&u| u >= 1),
                "net.fc needs >= 1 layer, and every layer of net.fc and net.vector_encoder >= 1 unit".into(),
            ),
            (
                d.replay_capacity >= d.batch_size,
                format!(
                    "ddpg.replay_capacity = {} must hold at least one batch (ddpg.batch_size = {})",
                    d.replay_capacity, d.batch_size
                ),
            ),
            (
                a.eps_min <= a.eps_max,
                format!("adrl.eps_min = {} must not exceed adrl.eps_max = {}", a.eps_min, a.eps_max),
            ),
            (
                r.algo != Algo::Ddpg || r.actors == 1,
                format!(
                    "run.algo = \"ddpg\" is one worker on the front view: set run.actors = 1 (d3pg runs {} copies)",
                    r.actors
                ),
            ),
            (p.gae_lambda <= 1.0, format!("ppo.gae_lambda = {} must be in [0, 1]", p.gae_lambda)),
            (
                !d.td3 || matches!(r.algo, Algo::Ddpg | Algo::D3pg),
                format!("ddpg.td3 is for run.algo = \"ddpg\" or \"d3pg\", not \"{}\"", r.algo.name()),
            ),
            (
                !(d.td3 && d.actor_beside_critic),
                "ddpg.td3 and ddpg.actor_beside_critic cannot be combined: set one of them to false".into(),
            ),
        ];
        first_failed(checks)
    }

    /// The remote actors' endpoint, TLS and views.
    fn runtime_error(&self) -> Result<(), String> {
        let (r, rt) = (&self.run, &self.runtime);
        if let Some(l) = &rt.listen {
            check_endpoint(l).map_err(|e| format!("runtime.listen: {e}"))?;
        }
        let tls_listen = rt.listen.as_deref().is_some_and(|l| l.starts_with("tls/"));
        match (&rt.tls_certificate, &rt.tls_private_key) {
            (Some(_), Some(_)) if !tls_listen => {
                return Err("runtime.tls_certificate is set but runtime.listen is not a tls/HOST:PORT endpoint: write tls/ there, or leave the TLS keys out".into());
            }
            (None, None) if tls_listen && rt.zenoh_config.is_none() => {
                return Err("runtime.listen is a tls/ endpoint: set runtime.tls_certificate and runtime.tls_private_key (PEM files), or give them in runtime.zenoh_config".into());
            }
            (Some(_), None) | (None, Some(_)) => {
                return Err(
                    "runtime.tls_certificate and runtime.tls_private_key go together: set both or neither".into()
                );
            }
            _ => {}
        }
        if let Some(&v) = rt.remote_views.iter().find(|&&v| v >= r.actors) {
            return Err(format!("runtime.remote_views has view {v}, but the run has views 0..{}", r.actors));
        }
        if !rt.remote_views.is_empty() && rt.listen.is_none() {
            return Err(
                "runtime.remote_views needs runtime.listen (the endpoint remote actors connect to), e.g. \"tcp/0.0.0.0:7447\""
                    .into(),
            );
        }
        Ok(())
    }

    /// Side of the encoder's output feature map.
    pub fn conv_output_side(&self) -> i64 {
        let mut side = self.env.frame_size as i64;
        for &s in &self.net.conv_strides {
            side = (side - self.net.conv_kernel) / s + 1;
        }
        side
    }

    /// The camera that gets sigma_P^2 noise, if any.
    pub fn perturbed_camera(&self) -> Option<usize> {
        if self.env.perturbed_view_var <= 0.0 {
            return None;
        }
        Some(self.env.perturbed_view.unwrap_or((self.run.seed as usize * 7919) % self.run.actors.max(1)))
    }
}

/// Range checks of config values; keeps the first failure, a line naming the key.
#[derive(Default)]
struct Checks {
    first: Option<String>,
}

impl Checks {
    fn fail(&mut self, msg: String) {
        if self.first.is_none() {
            self.first = Some(msg);
        }
    }

    fn at_least<T: PartialOrd + std::fmt::Display>(&mut self, key: &str, v: T, min: T) {
        if v < min {
            self.fail(format!("{key} = {v}: must be at least {min}"));
        }
    }

    fn within<T: PartialOrd + std::fmt::Display>(&mut self, key: &str, v: T, lo: T, hi: T) {
        if v < lo || v > hi {
            self.fail(format!("{key} = {v}: must be in {lo}..={hi}"));
        }
    }

    fn finite(&mut self, key: &str, v: f64) {
        if !v.is_finite() {
            self.fail(format!("{key} = {v}: must be a finite number"));
        }
    }

    fn positive(&mut self, key: &str, v: f64) {
        if !(v.is_finite() && v > 0.0) {
            self.fail(format!("{key} = {v}: must be a finite number > 0"));
        }
    }

    fn non_negative(&mut self, key: &str, v: f64) {
        if !(v.is_finite() && v >= 0.0) {
            self.fail(format!("{key} = {v}: must be a finite number >= 0"));
        }
    }

    /// (0, 1].
    fn in_unit(&mut self, key: &str, v: f64) {
        if !(v.is_finite() && v > 0.0 && v <= 1.0) {
            self.fail(format!("{key} = {v}: must be in (0, 1]"));
        }
    }
}

/// "section.key" of the line holding byte `offset` of a TOML text, if it is a key line.
fn key_at(text: &str, offset: usize) -> Option<String> {
    let offset = offset.min(text.len());
    let line_start = text[..offset].rfind('\n').map_or(0, |i| i + 1);
    let line = text[line_start..].lines().next()?;
    let key = line.split_once('=')?.0.trim();
    let section = text[..line_start].lines().rev().find_map(|l| {
        let l = l.trim();
        (l.starts_with('[') && l.ends_with(']')).then(|| l.trim_matches(|c| c == '[' || c == ']').to_string())
    });
    Some(match section {
        Some(sec) => format!("{sec}.{key}"),
        None => key.to_string(),
    })
}

/// `text` with every key of [`MOVED_KEYS`] under its new name, if it has any (and the new
/// name is not set too); None when nothing moved or the text is not TOML (the caller
/// reports that).
fn with_moved_keys_renamed(text: &str) -> Option<String> {
    let mut doc: toml::Table = text.parse().ok()?;
    let mut moved = false;
    for (old, new) in MOVED_KEYS {
        let (old_section, old_key) = old.split_once('.').expect("section.key");
        let (new_section, new_key) = new.split_once('.').expect("section.key");
        let Some(value) = doc.get_mut(old_section).and_then(|t| t.as_table_mut()).and_then(|t| t.remove(old_key))
        else {
            continue;
        };
        moved = true;
        let target = doc.entry(new_section).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        if let Some(t) = target.as_table_mut() {
            t.entry(new_key).or_insert(value);
        }
    }
    moved.then(|| toml::to_string(&doc).expect("a parsed table serialises"))
}

/// The config of `doc` with `overrides` applied, checked as a whole.
fn overridden(mut doc: toml::Table, overrides: &[String], origin: &str) -> Result<Config, ConfigError> {
    for ov in overrides {
        apply_override(&mut doc, ov)?;
    }
    Config::from_toml(&toml::to_string(&doc).expect("a parsed table serialises"), origin)
}

fn apply_override(doc: &mut toml::Table, ov: &str) -> Result<(), ConfigError> {
    let (key, value) = ov.split_once('=').ok_or_else(|| {
        ConfigError(format!("--set '{ov}': expected section.key=value, e.g. --set ddpg.batch_size=64"))
    })?;
    if let Some((old, new)) = MOVED_KEYS.iter().find(|(old, _)| *old == key.trim()) {
        return Err(ConfigError(format!("--set '{ov}': {old} is now {new}; write --set {new}={}", value.trim())));
    }
    let value: toml::Value = match format!("v = {value}").parse::<toml::Table>() {
        Ok(mut t) => t.remove("v").expect("just inserted"),
        Err(_) => toml::Value::String(value.to_string()),
    };
    let parts: Vec<&str> = key.trim().split('.').collect();
    let mut table = doc;
    for p in &parts[..parts.len() - 1] {
        table = table
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| ConfigError(format!("--set '{ov}': '{p}' is not a section")))?;
    }
    table.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_config_written_before_keys_moved_is_read_with_them_in_their_new_place() {
        let old = "[ddpg]\ngamma = 0.95\nrandom_steps = 700\nupdate_during_random = false\nbatch_size = 64\n[adrl]\neps_init = 0.1\n";
        let c = Config::from_toml(old, "old.toml").unwrap();
        assert_eq!((c.returns.gamma, c.exploration.noise_std), (0.95, 0.1));
        assert_eq!(
            (c.exploration.random_steps, c.exploration.update_during_random, c.ddpg.batch_size),
            (700, false, 64)
        );
        // The new name wins where a file has both (a --set over an old file).
        let both = format!("{old}[returns]\ngamma = 0.9\n");
        assert_eq!(Config::from_toml(&both, "both.toml").unwrap().returns.gamma, 0.9);
        // Written again, it has the new keys alone.
        let again = c.to_toml();
        assert!(again.contains("[exploration]") && !again.contains("eps_init"), "{again}");
        assert_eq!(Config::from_toml(&again, "again.toml").unwrap(), c);
    }

    #[test]
    fn a_set_of_a_moved_key_names_its_new_place() {
        let err = Config::load(None, &["adrl.eps_init=0.2".into()]).unwrap_err().to_string();
        assert!(
            err.contains("adrl.eps_init is now exploration.noise_std; write --set exploration.noise_std=0.2"),
            "{err}"
        );
        let c = Config::load(None, &["exploration.noise_std=0.2".into()]).unwrap();
        assert_eq!(c.exploration.noise_std, 0.2);
    }

    #[test]
    fn every_config_file_loads_and_validates() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap().flatten() {
            let p = e.path();
            if p.extension().is_some_and(|x| x == "toml") {
                Config::load(Some(&p), &[]).unwrap_or_else(|err| panic!("{}: {err}", p.display()));
                n += 1;
            }
        }
        assert!(n >= 6, "only {n} configs in {}", dir.display());
    }

    #[test]
    fn embedded_default_loads_and_paper_config_matches_struct_defaults() {
        Config::load(None, &[]).unwrap();
        let paper = Config::from_toml(include_str!("../../../configs/paper.toml"), "paper.toml").unwrap();
        let defaults = Config::default();
        // The one difference: the paper's scale is a GPU run, the defaults train anywhere.
        assert_eq!(paper.net.device, TrainingDevice::Cuda);
        assert_eq!(defaults.net.device, TrainingDevice::Cpu);
        assert_eq!(NetConfig { device: TrainingDevice::Cpu, ..paper.net.clone() }, defaults.net);
        assert_eq!(paper.ddpg, defaults.ddpg);
        assert_eq!(paper.adrl, defaults.adrl);
        assert_eq!(paper.env, defaults.env);
        assert_eq!(paper.ppo, defaults.ppo);
        assert_eq!(paper.a3c, defaults.a3c);
        assert_eq!(paper.eval, defaults.eval);
        assert_eq!(paper.run.algo, Algo::Adrl);
    }

    #[test]
    fn every_algorithm_has_one_row_of_names() {
        use Algo::*;
        let variants = [Adrl, Ddpg, D3pg, Ppo, A3c, ActAvg, ActCnt, ActMjv, FtComb];
        for v in variants {
            // Exhaustive: a new variant stops this compiling until it is listed here and in ALGOS.
            match v {
                Adrl | Ddpg | D3pg | Ppo | A3c | ActAvg | ActCnt | ActMjv | FtComb => {}
            }
            assert_eq!(Algo::ALL.iter().filter(|a| **a == v).count(), 1, "{v:?} needs exactly one row in ALGOS");
        }
        assert_eq!(Algo::ALL.len(), variants.len());
        let names: std::collections::BTreeSet<&str> = Algo::ALL.iter().map(|a| a.name()).collect();
        let labels: std::collections::BTreeSet<&str> = Algo::ALL.iter().map(|a| a.label()).collect();
        assert_eq!((names.len(), labels.len()), (variants.len(), variants.len()), "names and labels are unique");
    }

    #[test]
    fn algorithms_parse_and_ddpg_needs_one_actor() {
        for a in Algo::ALL {
            let c = Config::load(None, &[format!("run.algo=\"{}\"", a.name()), "run.actors=1".into()]).unwrap();
            assert_eq!(c.run.algo, a);
            assert_eq!(Algo::parse(a.name()), Ok(a));
        }
        let err = Config::load(None, &["run.algo=\"ddpg\"".into()]).unwrap_err().to_string();
        assert!(err.contains("run.actors = 1"), "{err}");
        let err = Config::load(None, &["run.algo=\"sac\"".into()]).unwrap_err().to_string();
        assert!(err.contains("unknown variant") && err.contains("run.algo"), "{err}");
    }

    #[test]
    fn unknown_key_is_named_with_its_line() {
        let err = Config::from_toml("[ddpg]\nbatch_sise = 3\n", "x.toml").unwrap_err().to_string();
        assert!(err.contains("batch_sise") && err.contains("line 2"), "{err}");
    }

    #[test]
    fn wrong_type_and_out_of_range_are_rejected() {
        let err = Config::from_toml("[ddpg]\nactor_lr = \"fast\"\n", "x").unwrap_err().to_string();
        assert!(err.contains("key ddpg.actor_lr") && err.contains("invalid type"), "{err}");
        for (text, key) in [
            ("[ddpg]\nactor_lr = -1e-4\n", "actor_lr"),
            ("[run]\nactors = 0\n", "run.actors"),
            ("[run]\nactors = 5\n", "run.actors"),
            ("[env]\nframe_size = 0\n", "env.frame_size"),
            ("[env]\ntask = \"cartpole\"\n", "unknown variant"),
        ] {
            let err = Config::from_toml(text, "x").unwrap_err().to_string();
            assert!(err.contains(key), "{text}: {err}");
        }
    }

    #[test]
    fn runs_differ_in_what_they_learn_not_in_where_they_run() {
        let a = Config::default();
        let mut b = a.clone();
        b.net.learner_threads = 1;
        b.runtime.listen = Some("tcp/10.0.0.1:7447".into());
        b.runtime.remote_views = vec![2];
        // An archive of the run read in another checkout.
        b.run.out_dir = "/elsewhere/runs/ladder".into();
        assert_eq!(a.learning_difference(&b), None);
        b.ddpg.batch_size = 64;
        let d = a.learning_difference(&b).expect("a learning setting differs");
        assert!(d.contains("ddpg") && d.contains("batch_size"), "{d}");
    }

    #[test]
    fn a_run_folder_written_before_a_key_is_read_as_it_ran() {
        let dir = std::env::temp_dir().join(format!("adrl-load-run-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut c = Config::default();
        c.env.task = Task::CarTrack;
        let without_pedals: String =
            c.to_toml().lines().filter(|l| !l.starts_with("car_pedals")).map(|l| format!("{l}\n")).collect();
        std::fs::write(dir.join("config.toml"), &without_pedals).unwrap();
        assert_eq!(Config::load_run(&dir).unwrap().env.car_pedals, CarPedals::Shifted, "before the key: shifted");
        assert_eq!(Config::from_toml(&without_pedals, "x").unwrap().env.car_pedals, CarPedals::Rectified);
        std::fs::write(dir.join("config.toml"), c.to_toml()).unwrap();
        assert_eq!(Config::load_run(&dir).unwrap().env.car_pedals, c.env.car_pedals, "named: as named");
        let err = Config::load_run(&dir.join("nothing")).unwrap_err().to_string();
        assert!(err.contains("is") && err.contains("a run folder?"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn car_tracks_rules_tell_runs_apart_on_car_track_alone() {
        let mut a = Config::default();
        a.env.task = Task::HopperStairs;
        let mut b = a.clone();
        b.env.car_pedals = CarPedals::Shifted;
        b.env.car_stall_after_s += 1.0;
        assert_eq!(a.learning_difference(&b), None, "a hopper has no pedals");
        a.env.task = Task::CarTrack;
        b.env.task = Task::CarTrack;
        let d = a.learning_difference(&b).expect("a car's pedals change what it learns");
        assert!(d.contains("car_"), "{d}");
    }

    #[test]
    fn a_tls_endpoint_and_its_certificate_go_together() {
        let load = |sets: &[&str]| Config::load(None, &sets.iter().map(|s| s.to_string()).collect::<Vec<_>>());
        let (cert, key) = ("runtime.tls_certificate=\"c.pem\"", "runtime.tls_private_key=\"k.pem\"");
        let tls = "runtime.listen=\"tls/127.0.0.1:7447\"";
        assert!(load(&[tls, cert, key]).is_ok());
        for (sets, needle) in [
            (vec![tls], "runtime.tls_certificate"),
            (vec!["runtime.listen=\"tcp/127.0.0.1:7447\"", cert, key], "tls/HOST:PORT"),
            (vec![tls, cert], "set both or neither"),
        ] {
            let err = load(&sets).unwrap_err().to_string();
            assert!(err.contains(needle) && err.lines().count() == 1, "{sets:?}: {err}");
        }
    }

    #[test]
    fn late_evaluations_densify_only_the_late_window() {
        let ev = EvalConfig { every_steps: 5000, late_every_steps: 1000, ..EvalConfig::default() };
        let dues = |ev: &EvalConfig| {
            let mut out = vec![ev.next_due(0, 100_000)];
            while out.len() < 40 && *out.last().unwrap() <= 100_000 {
                // A tick may overshoot its due step: the next one is counted from where it ran.
                out.push(ev.next_due(out.last().unwrap() + 7, 100_000));
            }
            out.into_iter().filter(|&d| d <= 100_000).collect::<Vec<_>>()
        };
        let dense = dues(&ev);
        let expected: Vec<u64> = (1..=16).map(|k| k * 5000).chain((81..=100).map(|k| k * 1000)).collect();
        assert_eq!(dense, expected);
        let regular = dues(&EvalConfig { late_every_steps: 0, ..ev.clone() });
        assert_eq!(regular, (1..=20).map(|k| k * 5000).collect::<Vec<_>>());
        assert_eq!(EvalConfig { every_steps: 0, ..ev.clone() }.next_due(0, 100_000), u64::MAX);
        let load = |sets: &[&str]| Config::load(None, &sets.iter().map(|s| s.to_string()).collect::<Vec<_>>());
        let err = load(&["eval.late_every_steps=1000"]).unwrap_err().to_string();
        assert!(err.contains("eval.every_steps") && err.lines().count() == 1, "{err}");
        assert!(load(&["eval.late_every_steps=1000", "eval.every_steps=5000"]).is_ok());
    }

    #[test]
    fn td3_is_for_the_one_network_methods_and_not_beside_the_actor_split() {
        let load = |sets: &[&str]| Config::load(None, &sets.iter().map(|s| s.to_string()).collect::<Vec<_>>());
        assert!(load(&["run.algo=\"ddpg\"", "run.actors=1", "ddpg.td3=true"]).is_ok());
        for (sets, needle) in [
            (vec!["run.algo=\"adrl\"", "ddpg.td3=true"], "not \"adrl\""),
            (vec!["run.algo=\"d3pg\"", "ddpg.td3=true", "ddpg.actor_beside_critic=true"], "cannot be combined"),
        ] {
            let err = load(&sets).unwrap_err().to_string();
            assert!(err.contains(needle) && err.lines().count() == 1, "{sets:?}: {err}");
        }
    }

    #[test]
    fn zero_negative_and_non_finite_sizes_rates_and_deadlines_are_refused_by_key() {
        for (set, key) in [
            ("runtime.actor_deadline_ms=0", "runtime.actor_deadline_ms"),
            ("runtime.learner_deadline_ms=0", "runtime.learner_deadline_ms"),
            ("runtime.param_every_updates=0", "runtime.param_every_updates"),
            ("runtime.listen=\"10.0.0.1:7447\"", "runtime.listen"),
            ("runtime.remote_views=[9]", "runtime.remote_views"),
            ("run.total_steps=0", "run.total_steps"),
            ("ddpg.actor_lr=nan", "ddpg.actor_lr"),
            ("ddpg.critic_lr=inf", "ddpg.critic_lr"),
            ("ddpg.updates_per_tick=-1.0", "ddpg.updates_per_tick"),
            ("ddpg.tau=0.0", "ddpg.tau"),
            ("adrl.stage_ratio_first=inf", "adrl.stage_ratio_first"),
            ("adrl.eps_scale=-0.5", "adrl.eps_scale"),
            ("env.env_noise_var=nan", "env.env_noise_var"),
            ("ppo.lr=0.0", "ppo.lr"),
            ("a3c.max_grad_norm=-1.0", "a3c.max_grad_norm"),
            ("eval.during_training_episodes=0", "eval.during_training_episodes"),
            ("net.learner_threads=-1", "net.learner_threads"),
            ("net.vector_encoder=[0]", "net.vector_encoder"),
            ("env.track=6", "env.track"),
            ("env.car_stall_after_s=-1.0", "env.car_stall_after_s"),
            ("eval.track=9", "eval.track"),
            ("ddpg.td3_policy_delay=0", "ddpg.td3_policy_delay"),
            ("ddpg.td3_target_noise=-0.1", "ddpg.td3_target_noise"),
        ] {
            let err = Config::load(None, &[set.to_string()]).unwrap_err().to_string();
            assert!(err.contains(key) && err.lines().count() == 1, "{set}: {err}");
        }
    }

    #[test]
    fn overrides_apply_and_bad_override_is_explained() {
        let c = Config::load(None, &["ddpg.batch_size=7".into(), "env.task=walker-wall".into()]).unwrap();
        assert_eq!(c.ddpg.batch_size, 7);
        assert_eq!(c.env.task, Task::WalkerWall);
        assert!(Config::load(None, &["nonsense".into()]).unwrap_err().to_string().contains("section.key=value"));
    }

    #[test]
    fn encoder_that_shrinks_the_frame_to_nothing_is_rejected() {
        let err = Config::from_toml("[env]\nframe_size = 8\n[net]\nconv_strides = [2, 2, 2]\n", "x").unwrap_err();
        assert!(err.to_string().contains("shrink"), "{err}");
    }

    #[test]
    fn training_on_the_test_track_is_refused_unless_meant() {
        let on_test = ["env.task=car-track".to_string(), "env.track=5".into()];
        let err = Config::load(None, &on_test).unwrap_err().to_string();
        assert!(err.contains("env.train_on_test_track") && err.lines().count() == 1, "{err}");
        let meant = [on_test[0].clone(), on_test[1].clone(), "env.train_on_test_track=true".into()];
        assert_eq!(Config::load(None, &meant).unwrap().env.track, Some(crate::car_tracks::TEST_TRACK));
        assert!(Config::load(None, &[on_test[0].clone(), "env.track=4".into()]).is_ok());
    }

    #[test]
    fn car_track_evaluates_on_the_test_track_unless_told_otherwise() {
        let c = Config::load(None, &["env.task=car-track".into()]).unwrap();
        assert_eq!(c.env.track, None, "training cycles over the five training tracks");
        assert_eq!(c.eval.env(&c.env).track, Some(crate::car_tracks::TEST_TRACK));
        let c = Config::load(None, &["env.task=car-track".into(), "eval.track=2".into()]).unwrap();
        assert_eq!(c.eval.env(&c.env).track, Some(2));
        let hopper = Config::load(None, &[]).unwrap();
        assert_eq!(hopper.eval.env(&hopper.env), hopper.env, "other tasks have no tracks");
    }
}
