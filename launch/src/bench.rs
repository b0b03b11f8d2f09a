//! `adrl bench`: what the parts of the system cost on this machine, each timed over several
//! repetitions (median and spread), written as JSON and a markdown table.
//!
//! Sections: MuJoCo physics per task; physics + rendering per task and number of views;
//! the worker network's acting forward (batch 1) and train step (batch 32); and the
//! resulting best possible 4-view step rate on one core.

use std::path::{Path, PathBuf};
use std::time::Instant;

use adrl_common::config::{Config, LearnerParallelism, Task};
use adrl_common::envs::{MultiViewEnv, ObsShape, TaskShape};
use adrl_common::nets::{FeatureSource, NetSpec, WorkerNet};
use adrl_learner::algorithms::adrl::global::AttentionGlobal;
use adrl_learner::records::{ProgressLine, read_lines};
use adrl_learner::replay::{Arrival, Replay};
use adrl_learner::training::{GroupBatch, Workers};
use anyhow::Result;
use serde::Serialize;

#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    /// A few seconds per measurement instead of the full counts.
    #[arg(long)]
    pub quick: bool,
    /// Also time the paper-sized network (84x84, 53M parameters: slow on a CPU).
    #[arg(long)]
    pub paper_net: bool,
    #[arg(long, default_value = "bench-out")]
    pub out: PathBuf,
    /// Repetitions of each measurement.
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Skip the system section (whole trainings with 1, 2 and 4 actors).
    #[arg(long)]
    pub no_system: bool,
    /// Also run the Python peer (mujoco + torch + multiprocessing) side by side with the
    /// system section; installs its venv on first use (launch/setup-peer.sh, ~2.7 GB).
    #[arg(long)]
    pub peer: bool,
    /// Only the experiment section: the experiments' runs (the state anchor, DDPG and ADRL
    /// on keypoints) against their update alone and, with --peer, the same update in
    /// PyTorch (`--quick` runs this section too, shorter, after the others).
    #[arg(long)]
    pub experiment: bool,
}

#[derive(Serialize, Debug, Clone)]
pub struct Measurement {
    pub section: String,
    pub name: String,
    pub unit: String,
    pub median: f64,
    pub min: f64,
    pub max: f64,
}

fn measure(
    section: &str,
    name: &str,
    unit: &str,
    reps: usize,
    mut f: impl FnMut() -> Result<f64>,
) -> Result<Measurement> {
    let v: Vec<f64> = (0..reps.max(1)).map(|_| f()).collect::<Result<_>>()?;
    Ok(summarise(section, name, unit, v))
}

fn cfg_for(task: Task, frame: usize) -> Config {
    let mut c = Config::load(None, &[]).expect("embedded default");
    c.env.task = task;
    c.env.frame_size = frame;
    c.env.max_episode_steps = 1_000_000;
    c
}

/// An actor's step as an actor runs it, alone on this thread: the physics, render and frame
/// stack of camera `view`, then its worker's forward on that stack (`net`: one member).
/// Between two forwards the render passes through the caches, as in an actor; the forward
/// rows above run back to back. Returns (ms per whole step, ms of it in the forward).
fn actor_step_ms(cfg: &Config, net: &WorkerNet, view: usize, steps: usize) -> Result<(f64, f64)> {
    let mut env = MultiViewEnv::new(cfg, &[view])?;
    env.reset(1)?;
    let mut forward = std::time::Duration::ZERO;
    let t0 = Instant::now();
    for k in 0..steps {
        pattern_step(&mut env, k)?;
        let t = Instant::now();
        std::hint::black_box(net.evaluate(&env.observation(0), FeatureSource::ActorHidden));
        forward += t.elapsed();
    }
    let per_step = |d: std::time::Duration| d.as_secs_f64() * 1e3 / steps as f64;
    Ok((per_step(t0.elapsed()), per_step(forward)))
}

/// The `k`-th step of the bench's fixed action pattern, resetting on termination.
fn pattern_step(env: &mut MultiViewEnv, k: usize) -> Result<()> {
    let a: Vec<f32> = (0..env.action_dim()).map(|i| ((k + i) as f32 * 0.37).sin() * 0.5).collect();
    if env.step(&a)?.done() {
        env.reset(k as u64)?;
    }
    Ok(())
}

/// Agent steps per second of `env` with the fixed action pattern.
fn steps_per_s(env: &mut MultiViewEnv, steps: usize) -> Result<f64> {
    env.reset(1)?;
    let t0 = Instant::now();
    for k in 0..steps {
        pattern_step(env, k)?;
    }
    Ok(steps as f64 / t0.elapsed().as_secs_f64())
}

/// A made-up observation of view `w` (pixels: a byte pattern; vectors: floats in [0, 1)).
fn synthetic_observation(obs: ObsShape, w: usize) -> Vec<u8> {
    match obs {
        ObsShape::Pixels { side } => (0..side * side * 3).map(|i| ((i * 7 + w * 31) % 251) as u8).collect(),
        ObsShape::Vector { dim } => {
            let v: Vec<f32> = (0..dim).map(|i| ((i * 7 + w * 31) % 251) as f32 / 251.0).collect();
            adrl_common::envs::f32_bytes(&v)
        }
    }
}

/// `replay_views` views per arrival (1: a worker's replay; 4: a lockstep replay), 512
/// arrivals in episodes of 50.
pub(crate) fn synthetic_replay(cfg: &Config, obs: ObsShape, replay_views: usize, seed: usize) -> Replay {
    let mut r = Replay::new(replay_views, obs, cfg.env.frame_stack, 3, 512);
    let frames: Vec<u8> = (0..replay_views).flat_map(|v| synthetic_observation(obs, seed + v)).collect();
    for k in 0..512 {
        r.push(Arrival {
            frames: &frames,
            live_mask: ((1u32 << replay_views) - 1) as u8,
            flags: if k % 50 == 0 { 1 } else { 0 },
            action: &[0.1, 0.2, 0.3],
            reward: 1.0,
            reward_c: 1.0,
        });
    }
    r
}

/// The learner's cost at `cfg`'s network, for 4 workers (the default's views) on batches of
/// `ddpg.batch_size` from their own replays: one update of all four batched into the same
/// kernels against four updates one after another (same run), and the batched update split
/// into its parts. Returns the batched update's median time (ms) and the rows.
fn learner_rows(
    label: &str,
    cfg: &Config,
    spec: &NetSpec,
    obs: ObsShape,
    reps: usize,
    scale: usize,
    paper: bool,
) -> Result<(UpdateCost, Vec<Measurement>)> {
    use adrl_learner::algorithms::{TrainContext, off_policy::own_batches};
    let views = 4;
    let replays: Vec<Replay> = (0..views).map(|w| synthetic_replay(cfg, obs, 1, w)).collect();
    let d = &cfg.ddpg;
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(1);
    let mut group = Workers::new(spec, views, tch::Device::Cpu, d.actor_lr, d.critic_lr);
    let timer = Timer { n: if paper { 2 } else { 5 * scale }, reps };
    let mut ctx = TrainContext { rng: &mut rng, device: tch::Device::Cpu, ticks: 1 };
    let (batch, _, _) = own_batches(&replays, d.batch_size, 1, false, &mut ctx).expect("filled replays");
    let batched = timer.measure(&format!("{label}: 4 workers, one update each, batched"), &mut || {
        group.update(&batch, cfg.returns.gamma, d.tau, None);
    })?;
    let threaded = threaded_update_rows(label, cfg, &timer, &mut group, &batch)?;
    let mut singles: Vec<Workers> =
        (0..views).map(|_| Workers::new(spec, 1, tch::Device::Cpu, d.actor_lr, d.critic_lr)).collect();
    let one: Vec<GroupBatch> = (0..views).map(|m| batch.member(m)).collect();
    let sequential = timer.measure(&format!("{label}: 4 workers, one update each, one after another"), &mut || {
        for (s, b) in singles.iter_mut().zip(&one) {
            s.update(b, cfg.returns.gamma, d.tau, None);
        }
    })?;
    println!(
        "{:<10} {:<44} {:>12.2} {:<14}",
        "learner",
        "  batched vs one after another",
        sequential.median / batched.median,
        "x"
    );
    let mut rows = update_part_rows(label, cfg, timer.n, &mut group, &batch, &replays, &mut ctx);
    let threads = cfg.net.learner_threads();
    if threads > 1 {
        // The gathers split their samples over the learner's libtorch threads.
        tch::set_num_threads(threads);
        rows.push(timer.measure(&format!("{label}: replay sample (4 batches), {threads} threads"), &mut || {
            std::hint::black_box(own_batches(&replays, d.batch_size, 1, false, &mut ctx));
        })?);
        tch::set_num_threads(1);
    }
    let ups = 1e3 / batched.median;
    rows.push(summarise("learner", &format!("{label}: batched 4-worker updates"), "updates/s", vec![ups]));
    // ADRL's global stage: one joint update of the four workers and the global network on
    // a lockstep batch (eq:pool, eq:r_c), as `AttentionGlobal::update` runs it per tick.
    let lockstep = synthetic_replay(cfg, obs, views, 0);
    let lb = lockstep.sample(d.batch_size, None, ctx.rng, tch::Device::Cpu).expect("filled replay");
    let mut global = AttentionGlobal::new(
        spec,
        views,
        cfg.adrl.attention_init,
        cfg.adrl.global_stage,
        tch::Device::Cpu,
        (d.actor_lr, d.critic_lr),
    );
    rows.push(timer.measure(&format!("{label}: ADRL joint update (4 workers + global)"), &mut || {
        global.update(&mut group, &lb, cfg.returns.gamma, d.tau);
    })?);
    let cost = UpdateCost { one_thread_ms: batched.median, threaded_ms: threaded.first().map(|m| m.median) };
    rows.insert(0, sequential);
    rows.extend(threaded);
    rows.insert(0, batched);
    Ok((cost, rows))
}

/// `reps` measurements of the mean time (ms) of `n` calls.
struct Timer {
    n: usize,
    reps: usize,
}

impl Timer {
    fn measure(&self, name: &str, f: &mut dyn FnMut()) -> Result<Measurement> {
        measure("learner", name, "ms", self.reps, || {
            let t0 = Instant::now();
            for _ in 0..self.n {
                f();
            }
            Ok(t0.elapsed().as_secs_f64() * 1e3 / self.n as f64)
        })
    }
}

/// The batched update with the threads the learner runs on (`net.learner_threads`, 0 = one
/// per core), both ways of using them (`net.learner_parallelism`); the configured one first.
fn threaded_update_rows(
    label: &str,
    cfg: &Config,
    timer: &Timer,
    group: &mut Workers,
    batch: &GroupBatch,
) -> Result<Vec<Measurement>> {
    let (d, threads) = (&cfg.ddpg, cfg.net.learner_threads());
    if threads <= 1 {
        return Ok(Vec::new());
    }
    tch::set_num_threads(threads);
    let intra_op = timer.measure(&format!("{label}: 4 workers, batched, {threads} intra-op threads"), &mut || {
        group.update(batch, cfg.returns.gamma, d.tau, None);
    });
    tch::set_num_threads(1);
    group.set_member_threads(threads as usize);
    let members = timer.measure(&format!("{label}: 4 workers, members on {threads} threads"), &mut || {
        group.update(batch, cfg.returns.gamma, d.tau, None);
    });
    group.set_member_threads(1);
    let (intra_op, members) = (intra_op?, members?);
    println!(
        "{:<10} {:<44} {:>12.2} {:<14}",
        "learner",
        "  members on threads vs intra-op",
        intra_op.median / members.median,
        "x"
    );
    Ok(match cfg.net.learner_parallelism {
        LearnerParallelism::Members => vec![members, intra_op],
        LearnerParallelism::IntraOp => vec![intra_op, members],
    })
}

/// The batched update's parts, as `Workers::update` runs them, `n` times.
fn update_part_rows(
    label: &str,
    cfg: &Config,
    n: usize,
    group: &mut Workers,
    batch: &GroupBatch,
    replays: &[Replay],
    ctx: &mut adrl_learner::algorithms::TrainContext,
) -> Vec<Measurement> {
    let d = &cfg.ddpg;
    let (mut fwd, mut bwd, mut opt, mut target, mut blobs, mut sample) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for _ in 0..n {
        let t = Instant::now();
        let _ = adrl_learner::algorithms::off_policy::own_batches(replays, d.batch_size, 1, false, ctx);
        sample += t.elapsed().as_secs_f64();
        let t = Instant::now();
        group.critic_opt.zero_grad();
        let e = group.encode(batch);
        let lc = group.critic_losses(batch, &e, cfg.returns.gamma).sum(tch::Kind::Float);
        fwd += t.elapsed().as_secs_f64();
        let t = Instant::now();
        lc.backward();
        bwd += t.elapsed().as_secs_f64();
        let t = Instant::now();
        group.critic_opt.step();
        group.actor_opt.zero_grad();
        opt += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let la = group.actor_losses(batch, &e).sum(tch::Kind::Float);
        fwd += t.elapsed().as_secs_f64();
        let t = Instant::now();
        la.backward();
        bwd += t.elapsed().as_secs_f64();
        let t = Instant::now();
        group.actor_opt.step();
        opt += t.elapsed().as_secs_f64();
        let t = Instant::now();
        group.soft_update(d.tau);
        target += t.elapsed().as_secs_f64();
        let t = Instant::now();
        for m in 0..group.members() {
            std::hint::black_box(group.params_of(m));
        }
        blobs += t.elapsed().as_secs_f64();
    }
    let ms = |x: f64| x * 1e3 / n as f64;
    [
        ("replay sample (4 batches)", sample),
        ("forward (encoders, critic and actor losses)", fwd),
        ("backward", bwd),
        ("optimiser (Adam, both stores)", opt),
        ("target update", target),
        ("parameter copy (4 blobs, once per broadcast)", blobs),
    ]
    .into_iter()
    .map(|(part, v)| summarise("learner", &format!("{label}: batched update, {part}"), "ms", vec![ms(v)]))
    .collect()
}

/// One batched 4-worker update: on one thread (its CPU time) and on the learner's threads.
#[derive(Debug, Clone, Copy)]
struct UpdateCost {
    one_thread_ms: f64,
    threaded_ms: Option<f64>,
}

/// Floats in one worker's parameter blob for `cfg` (Hopper-Stairs action size).
fn net_cost_floats(cfg: &Config) -> usize {
    let task = TaskShape { action_dim: 3, obs: ObsShape::Pixels { side: cfg.env.frame_size } };
    adrl_common::nets::WorkerNet::new(&NetSpec::new(cfg, &task), 1, tch::Device::Cpu).num_params()
}

pub fn run(args: BenchArgs) -> Result<()> {
    if args.experiment {
        let (out, ratios) = crate::bench_experiment::run(&args)?;
        return write_results(&args, &out, &ratios.into_iter().collect());
    }
    tch::set_num_threads(1);
    let size = Size { reps: args.reps, scale: if args.quick { 1 } else { 4 } };
    // The embedded CPU-sized config: its frame size, network and training rate.
    let default = Config::load(None, &[])?;
    let mut out = Vec::new();
    println!(
        "{:<10} {:<44} {:>12} {:<14} [min .. max] over {} runs, one thread",
        "section", "what", "median", "unit", size.reps
    );
    let physics_rate = physics_rows(&mut out, size)?;
    render_rows(&mut out, size)?;
    keypoint_rows(&mut out, size)?;
    let render_rate = default_render_rows(&mut out, &default, &physics_rate, size)?;
    let (fwd_ms, update, actor_steps_ms) = network_rows(&mut out, &args, &default, size)?;
    keypoint_network_rows(&mut out, size)?;
    // Transport alone: echo actors, 84x84 frames, iceoryx2 and Unix sockets side by side.
    let blob = net_cost_floats(&default);
    // 1, 2, 4 and 8 echo actors: how the exchange grows with the number of views (the real
    // tasks stop at 4 cameras; the transport does not care).
    for n in [1, 2, 4, 8] {
        out.extend(crate::transport_bench::run(n, 84 * 84 * 3, 200 * size.scale, blob)?);
    }

    let parts = Parts { physics_rate, render_rate, fwd_ms, update, actor_steps_ms };
    limit_rows(&mut out, &default, &parts);
    if !args.no_system {
        let limits: std::collections::BTreeMap<String, f64> = out
            .iter()
            .filter(|m| m.section == "limit" && m.name.starts_with("hopper-stairs"))
            .map(|m| (m.name.clone(), m.median))
            .collect();
        let sys = system(&args, &limits)?;
        // --quick runs the peer too, in its short form.
        if args.peer || args.quick {
            out.extend(peer(&args, &sys)?);
        }
        out.extend(sys);
    }
    let mut ratios = ratios(&out);
    if args.quick {
        let (rows, experiment_ratios) = crate::bench_experiment::run(&args)?;
        out.extend(rows);
        ratios.extend(experiment_ratios);
    }
    write_results(&args, &out, &ratios)
}

/// How long each measurement runs: repetitions, and a multiplier of the counts.
#[derive(Debug, Clone, Copy)]
struct Size {
    reps: usize,
    scale: usize,
}

/// Agent steps per second of each task's physics alone (and mj_step per second).
fn physics_rows(out: &mut Vec<Measurement>, size: Size) -> Result<std::collections::BTreeMap<Task, f64>> {
    let (reps, scale) = (size.reps, size.scale);
    let mut physics_rate = std::collections::BTreeMap::new();
    for task in Task::PAPER {
        let cfg = cfg_for(task, 84);
        let mut env = MultiViewEnv::new(&cfg, &[])?;
        let substeps = (env.scene().frame_skip * cfg.env.action_repeat) as f64;
        let m =
            measure("physics", &format!("{} agent steps (x{substeps} mj_step)", task.name()), "steps/s", reps, || {
                steps_per_s(&mut env, 500 * scale)
            })?;
        physics_rate.insert(task, m.median);
        out.push(Measurement {
            name: format!("{} mj_step", task.name()),
            unit: "mj_step/s".into(),
            median: m.median * substeps,
            min: m.min * substeps,
            max: m.max * substeps,
            ..m.clone()
        });
        out.push(m);
    }
    Ok(physics_rate)
}

/// Each task's steps with 1, 2 and 4 views rendered at 84x84.
fn render_rows(out: &mut Vec<Measurement>, size: Size) -> Result<()> {
    let (reps, scale) = (size.reps, size.scale);
    for task in Task::PAPER {
        for views in [1usize, 2, 4] {
            let cfg = cfg_for(task, 84);
            let v: Vec<usize> = (0..views).collect();
            let mut env = MultiViewEnv::new(&cfg, &v)?;
            let m = measure(
                "render",
                &format!("{} 84x84, {views} view(s) per step", task.name()),
                "steps/s",
                reps,
                || steps_per_s(&mut env, 60 * scale),
            )?;
            out.push(Measurement {
                name: format!("{} 84x84 renders, {views} view(s)", task.name()),
                unit: "renders/s".into(),
                median: m.median * views as f64,
                min: m.min * views as f64,
                max: m.max * views as f64,
                ..m.clone()
            });
            out.push(m);
        }
    }

    Ok(())
}

/// Keypoint views (configs/keypoints.toml): the projections instead of renders.
fn keypoint_rows(out: &mut Vec<Measurement>, size: Size) -> Result<()> {
    let (reps, scale) = (size.reps, size.scale);
    for task in Task::PAPER {
        let mut cfg = cfg_for(task, 84);
        cfg.env.observation = adrl_common::config::Observation::Keypoints;
        let mut env = MultiViewEnv::new(&cfg, &[0, 1, 2, 3])?;
        // Compare with the physics rows: the projections cost less than their noise.
        out.push(measure(
            "keypoints",
            &format!("{} keypoints, 4 views per step", task.name()),
            "steps/s",
            reps,
            || steps_per_s(&mut env, 500 * scale),
        )?);
    }

    Ok(())
}

/// Renders/s at the default config's frame size, for the limit (physics removed).
fn default_render_rows(
    out: &mut Vec<Measurement>,
    default: &Config,
    physics_rate: &std::collections::BTreeMap<Task, f64>,
    size: Size,
) -> Result<std::collections::BTreeMap<Task, f64>> {
    let (reps, scale) = (size.reps, size.scale);
    let mut render_rate = std::collections::BTreeMap::new();
    let default_frame = default.env.frame_size;
    for task in Task::PAPER {
        let cfg = cfg_for(task, default_frame);
        let mut env = MultiViewEnv::new(&cfg, &[0])?;
        let m = measure(
            "render",
            &format!("{} {default_frame}x{default_frame} (default), 1 view", task.name()),
            "steps/s",
            reps,
            || steps_per_s(&mut env, 60 * scale),
        )?;
        let per_step = 1.0 / m.median - 1.0 / physics_rate[&task];
        render_rate.insert(task, 1.0 / per_step.max(1e-9));
        out.push(m);
    }

    Ok(render_rate)
}

/// The default network's (and with --paper-net the paper's) forward, updates and the four
/// cameras' actor steps alone: (the default's forward ms, its update cost, the actor steps' ms).
fn network_rows(
    out: &mut Vec<Measurement>,
    args: &BenchArgs,
    default: &Config,
    size: Size,
) -> Result<(f64, UpdateCost, Option<f64>)> {
    let (reps, scale) = (size.reps, size.scale);
    let mut nets = vec![("default (48x48, bottleneck 50)", default.clone())];
    if args.paper_net {
        nets.push(("paper (84x84, 53M)", Config::default()));
    }
    let mut net_cost = Vec::new();
    // The four cameras' actor steps alone (Hopper-Stairs, default network), for the limit.
    let mut actor_steps_ms = None;
    for (label, cfg) in nets {
        let side = cfg.env.frame_size;
        let spec = NetSpec::new(&cfg, &TaskShape { action_dim: 3, obs: ObsShape::Pixels { side } });
        let learner = Workers::new(&spec, 1, tch::Device::Cpu, 1e-4, 1e-3);
        let obs = vec![0.5f32; spec.input_len()];
        let fwd = measure("network", &format!("{label} act+value forward, batch 1"), "ms", reps, || {
            let n = 50 * scale;
            let t0 = Instant::now();
            for _ in 0..n {
                std::hint::black_box(learner.net.evaluate(&obs, adrl_common::nets::FeatureSource::ActorHidden));
            }
            Ok(t0.elapsed().as_secs_f64() * 1e3 / n as f64)
        })?;
        if net_cost.is_empty() {
            // The default's four cameras on Hopper-Stairs, each as an actor steps it.
            let cfg = cfg_for(Task::HopperStairs, side);
            let names = adrl_common::envs::camera_names(Task::HopperStairs);
            let mut whole = 0.0;
            for (view, name) in names.iter().enumerate().take(4) {
                let mut forward = Vec::new();
                let m = measure(
                    "actor",
                    &format!("hopper-stairs step alone, camera {name} ({side}x{side})"),
                    "ms",
                    reps,
                    || {
                        let (step, fwd) = actor_step_ms(&cfg, &learner.net, view, 60 * scale)?;
                        forward.push(fwd);
                        Ok(step)
                    },
                )?;
                whole += m.median;
                out.push(m);
                out.push(summarise(
                    "actor",
                    &format!("hopper-stairs step alone, camera {name}: of it the forward"),
                    "ms",
                    forward,
                ));
            }
            actor_steps_ms = Some(whole);
        }
        let (train, rows) = learner_rows(
            label,
            &cfg,
            &spec,
            ObsShape::Pixels { side },
            reps,
            scale,
            args.paper_net && label.starts_with("paper"),
        )?;
        out.extend(rows);
        net_cost.push((label, fwd.median, train));
        out.push(fwd);
    }
    let (_, fwd_ms, update) = net_cost[0];
    Ok((fwd_ms, update, actor_steps_ms))
}

/// The keypoint experiments' networks (configs/keypoints.toml) on Hopper-Stairs.
fn keypoint_network_rows(out: &mut Vec<Measurement>, size: Size) -> Result<()> {
    let (reps, scale) = (size.reps, size.scale);
    let keypoints = Config::from_toml(include_str!("../../configs/keypoints.toml"), "configs/keypoints.toml")?;
    let kshape = MultiViewEnv::new(&keypoints, &[])?.shape();
    let n = &keypoints.net;
    let klabel = format!(
        "keypoints ({}-d, encoder {:?}, bottleneck {}, fc {:?}, batch {})",
        match kshape.obs {
            ObsShape::Vector { dim } => dim * keypoints.env.frame_stack,
            ObsShape::Pixels { .. } => 0,
        },
        n.vector_encoder,
        n.bottleneck,
        n.fc,
        keypoints.ddpg.batch_size
    );
    out.extend(
        learner_rows(&klabel, &keypoints, &NetSpec::new(&keypoints, &kshape), kshape.obs, reps, scale, false)?.1,
    );

    Ok(())
}

/// The measured parts the limit is made of.
struct Parts {
    physics_rate: std::collections::BTreeMap<Task, f64>,
    render_rate: std::collections::BTreeMap<Task, f64>,
    /// The default network's act+value forward at batch 1 (ms).
    fwd_ms: f64,
    update: UpdateCost,
    /// The four cameras' Hopper-Stairs actor steps alone (ms), when measured.
    actor_steps_ms: Option<f64>,
}

/// The default config's tick-rate limits on two cores, from the parts measured alone.
fn limit_rows(out: &mut Vec<Measurement>, default: &Config, parts: &Parts) {
    let Parts { physics_rate, render_rate, fwd_ms, update, actor_steps_ms } = parts;
    let (fwd_ms, update, actor_steps_ms) = (*fwd_ms, *update, *actor_steps_ms);
    // The limit of the default config on this machine's two cores, from the parts: a
    // 4-view tick costs 4 x (physics + render + actor forward) of actor time, which the
    // actors spread over both cores, and updates_per_tick batched 4-worker updates of
    // learner time (its one-thread CPU time), overlapped with the actors' next tick. So a
    // tick takes at least the learner's share on the learner's threads, at least the
    // actors' on two cores, and at least all of the CPU time on two cores.
    for task in Task::PAPER {
        let acting_ms = 4.0 * (1e3 / physics_rate[&task] + 1e3 / render_rate[&task] + fwd_ms);
        let learner_cpu_ms = default.ddpg.updates_per_tick * update.one_thread_ms;
        let learner_wall_ms = default.ddpg.updates_per_tick * update.threaded_ms.unwrap_or(update.one_thread_ms);
        let acting = 1e3 / (acting_ms / 2.0);
        let training = 1e3 / learner_wall_ms.max(acting_ms / 2.0).max((acting_ms + learner_cpu_ms) / 2.0);
        // The parts' CPU per tick, beside the system section's CPU per tick inside a training.
        let rows = [
            (format!("{} 4-view ticks, two cores, acting only", task.name()), "ticks/s", acting),
            (format!("{} 4-view ticks, two cores, acting + training", task.name()), "ticks/s", training),
            (format!("{} 4-view tick, parts' CPU: actors", task.name()), "ms", acting_ms),
            (format!("{} 4-view tick, parts' CPU: updates (one thread)", task.name()), "ms", learner_cpu_ms),
        ];
        let mut rows = rows.to_vec();
        // The same limit with the actors' part taken from their whole steps alone (every
        // camera, the forward after a render): beside the ratios' limit, not instead of it.
        if let (Task::HopperStairs, Some(steps_ms)) = (task, actor_steps_ms) {
            let training = 1e3 / learner_wall_ms.max(steps_ms / 2.0).max((steps_ms + learner_cpu_ms) / 2.0);
            rows.extend([
                (format!("{} 4-view tick, actors' CPU as whole steps alone", task.name()), "ms", steps_ms),
                (
                    format!("{} 4-view ticks, two cores, acting + training, actors as whole steps", task.name()),
                    "ticks/s",
                    training,
                ),
            ]);
        }
        for (name, unit, v) in rows {
            let m = Measurement { section: "limit".into(), name, unit: unit.into(), median: v, min: v, max: v };
            println!("{:<10} {:<44} {:>12.1} {:<14}", m.section, m.name, m.median, m.unit);
            out.push(m);
        }
    }
}

/// Print the ratios and write `bench.json` and `bench.md`.
fn write_results(
    args: &BenchArgs,
    out: &[Measurement],
    ratios: &std::collections::BTreeMap<String, Option<f64>>,
) -> Result<()> {
    for (k, v) in ratios {
        match v {
            Some(v) => println!("{:<10} {:<44} {:>12.2} {:<14}", "ratio", k, v, "x"),
            None => println!("{:<10} {:<44} {:>12} {:<14}", "ratio", k, "-", "(not measured)"),
        }
    }

    std::fs::create_dir_all(&args.out)?;
    let json = serde_json::json!({ "measurements": out, "ratios": ratios });
    std::fs::write(args.out.join("bench.json"), serde_json::to_vec_pretty(&json)?)?;
    let mut md =
        String::from("| section | what | median | unit | min | max (transport: p99) |\n|---|---|---:|---|---:|---:|\n");
    for m in out {
        md.push_str(&format!(
            "| {} | {} | {:.1} | {} | {:.1} | {:.1} |\n",
            m.section, m.name, m.median, m.unit, m.min, m.max
        ));
    }
    md.push_str("\n| ratio (same run) | value |\n|---|---:|\n");
    for (k, v) in ratios {
        md.push_str(&format!("| {k} | {} |\n", v.map_or("-".to_string(), |v| format!("{v:.2}"))));
    }
    std::fs::write(args.out.join("bench.md"), md)?;
    println!("wrote {} and {}", args.out.join("bench.json").display(), args.out.join("bench.md").display());
    Ok(())
}

/// The system against the Python peer and against the two-core limit of its parts, for 4
/// views on Hopper-Stairs in the workers' (independent) stage, each measured in this run:
/// None where a side was not measured.
fn ratios(out: &[Measurement]) -> std::collections::BTreeMap<String, Option<f64>> {
    let find =
        |section: &str, name: &str| out.iter().find(|m| m.section == section && m.name == name).map(|m| m.median);
    let mut r = std::collections::BTreeMap::new();
    for (key, what) in [("training", "acting + training"), ("acting", "acting only")] {
        let ours = find("system", &format!("4 actor(s), independent, {what}"));
        let peer = find("peer", &format!("python 4 actors, {what}"));
        let limit = find("limit", &format!("hopper-stairs 4-view ticks, two cores, {what}"));
        r.insert(format!("{key}_vs_peer"), ours.zip(peer).map(|(a, b)| a / b));
        r.insert(format!("{key}_vs_limit"), ours.zip(limit).map(|(a, b)| a / b));
    }
    r
}

/// Whole trainings through the supervisor (real processes, Hopper-Stairs, default config):
/// ticks/s in each stage with and without training, and learner updates/s, for 1, 2 and 4
/// actors. Each progress line of `train.jsonl` (50 ticks) inside one stage is one sample
/// (`whole_stage_lines`), so the spread is over those lines.
fn system(args: &BenchArgs, limits: &std::collections::BTreeMap<String, f64>) -> Result<Vec<Measurement>> {
    let runs = args.out.join("system-runs");
    let _ = std::fs::remove_dir_all(&runs);
    let mut out = Vec::new();
    // (actors, training, variant): the variants are same-run baselines of the default's
    // learner: one libtorch thread instead of one per core, and every tick waiting for its
    // updates (runtime.overlap_updates = false) instead of going on while they run.
    let mut cases: Vec<(usize, bool, Option<Variant>)> =
        [1usize, 2, 4].iter().flat_map(|&a| [(a, false, None), (a, true, None)]).collect();
    let default = Config::load(None, &[])?;
    if default.net.learner_threads() > 1 {
        cases.push((4, true, Some(Variant::OneThread)));
        cases.push((4, true, Some(Variant::OtherParallelism)));
    }
    cases.push((4, true, Some(Variant::NoOverlap)));
    for (actors, training, variant) in cases {
        let case = SystemCase { actors, training, variant };
        let (id, lines) = train_system_case(args, &default, &runs, &case)?;
        out.extend(system_case_rows(&runs.join(&id), &lines, &case, &default, limits));
    }
    Ok(out)
}

/// Progress lines of the system trainings, every this many ticks.
const SYSTEM_LOG_EVERY: u64 = 50;

/// One training of the system section.
struct SystemCase {
    actors: usize,
    training: bool,
    variant: Option<Variant>,
}

impl SystemCase {
    /// (label suffix, run-id tag).
    fn variant_args(&self, default: &Config) -> (&'static str, &'static str) {
        match self.variant {
            None => ("", ""),
            Some(Variant::OneThread) => (", 1 learner thread(s)", "-t1"),
            Some(Variant::OtherParallelism) => match default.net.learner_parallelism {
                LearnerParallelism::Members => (", intra-op threads", "-intra-op"),
                LearnerParallelism::IntraOp => (", members on threads", "-members"),
            },
            Some(Variant::NoOverlap) => (", ticks wait for updates", "-serial"),
        }
    }

    /// The variant's change to the config.
    fn apply_variant(&self, cfg: &mut Config) {
        match self.variant {
            None => {}
            Some(Variant::OneThread) => cfg.net.learner_threads = 1,
            Some(Variant::OtherParallelism) => {
                cfg.net.learner_parallelism = match cfg.net.learner_parallelism {
                    LearnerParallelism::Members => LearnerParallelism::IntraOp,
                    LearnerParallelism::IntraOp => LearnerParallelism::Members,
                }
            }
            Some(Variant::NoOverlap) => cfg.runtime.overlap_updates = false,
        }
    }
}

/// Train `case` through the real processes: its run id and progress lines (one stage each).
fn train_system_case(
    args: &BenchArgs,
    default: &Config,
    runs: &Path,
    case: &SystemCase,
) -> Result<(String, Vec<ProgressLine>)> {
    let (actors, training) = (case.actors, case.training);
    let (_, tag) = case.variant_args(default);
    // The 4-actor trainings, which the ratios read, run longer: their first few hundred ticks
    // fill the replays to the warm-up and build libtorch's kernels, and a short run has few
    // progress lines inside one stage.
    let ticks = match (args.quick, actors == 4 && training) {
        (true, false) => 300,
        (true, true) => 600,
        (false, false) => 800,
        (false, true) => 2000,
    };
    let id = format!("bench-{actors}-{}{tag}", if training { "train" } else { "act" });
    let mut cfg = default.clone();
    cfg.run.out_dir = runs.to_path_buf();
    cfg.run.actors = actors;
    // The stages alternate every 200 ticks or so (300 in the short form): with
    // M_w / M_c = 1 an iteration of B environment steps has B / (N + 1) ticks in
    // each stage.
    cfg.run.total_steps = ticks * (actors as u64 + 1) / 2;
    cfg.run.log_every = SYSTEM_LOG_EVERY;
    cfg.runtime.checkpoint_every_ticks = 0;
    cfg.adrl.iterations = (ticks / 400).max(1) as usize;
    (cfg.adrl.stage_ratio_first, cfg.adrl.stage_ratio_last) = (1.0, 1.0);
    cfg.ddpg.updates_per_tick = if training { default.ddpg.updates_per_tick } else { 0.0 };
    if args.quick {
        // 300 ticks do not fill a replay to the default warm-up: start updating as
        // soon as one batch is there, so the short form measures training too.
        cfg.ddpg.warmup = default.ddpg.batch_size;
    }
    case.apply_variant(&mut cfg);
    let lines = train_quietly(&cfg, &id)?;
    Ok((id, whole_stage_lines(&lines, SYSTEM_LOG_EVERY).into_iter().cloned().collect()))
}

/// Train `cfg` as run `id` under its `run.out_dir` through the real processes (`adrl
/// train` as a child, its output silenced: the bench reads what it did), and return its
/// progress lines.
pub(crate) fn train_quietly(cfg: &Config, id: &str) -> Result<Vec<ProgressLine>> {
    cfg.validate().map_err(|e| anyhow::anyhow!("benchmark training {id}: {e}"))?;
    let runs = &cfg.run.out_dir;
    std::fs::create_dir_all(runs)?;
    let file = runs.join(format!("{id}.toml"));
    std::fs::write(&file, cfg.to_toml())?;
    let mut c = std::process::Command::new(std::env::current_exe()?);
    c.args(["train", "--config"]).arg(&file).args(["--run-id", id]);
    let status = c.stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).status()?;
    anyhow::ensure!(status.success(), "benchmark training {id} failed ({status}); see {}", runs.join(id).display());
    read_lines(&runs.join(id).join("metrics/train.jsonl"))
}

/// The rows of one system training: ticks/s per stage (and its ratio to the limit), the
/// CPU per tick, the actors' steps, the updates/s.
fn system_case_rows(
    run: &Path,
    lines: &[ProgressLine],
    case: &SystemCase,
    default: &Config,
    limits: &std::collections::BTreeMap<String, f64>,
) -> Vec<Measurement> {
    let (actors, training, variant) = (case.actors, case.training, case.variant);
    let (suffix, _) = case.variant_args(default);
    let mut out = Vec::new();
    let what = if training { "acting + training" } else { "acting only" };
    for (stage, lockstep) in [("independent", false), ("lockstep", true)] {
        let stage_lines: Vec<&ProgressLine> = lines
            .iter()
            .filter(|l| l.lockstep == Some(lockstep))
            // With training, only lines where it ran (not the replay warm-up).
            .filter(|l| !training || l.updates_per_s > 0.0)
            .collect();
        let v: Vec<f64> = stage_lines.iter().map(|l| l.ticks_per_s).collect();
        if v.is_empty() {
            continue;
        }
        let m = summarise("system", &format!("{actors} actor(s), {stage}, {what}{suffix}"), "ticks/s", v);
        if actors == 4 && variant.is_none() {
            let key = format!("hopper-stairs 4-view ticks, two cores, {what}");
            if let Some(limit) = limits.get(&key) {
                println!(
                    "{:<10} {:<44} {:>12.2} {:<14} (1.0 = the limit of its parts)",
                    "system",
                    "  ratio to the two-core limit",
                    m.median / limit,
                    "x"
                );
            }
        }
        out.push(m);
        if actors == 4 && variant.is_none() && !lockstep {
            for (part, unit, v) in cpu_per_tick(&stage_lines) {
                if !v.is_empty() {
                    out.push(summarise("system", &format!("{actors} actor(s), {stage}, {what}: {part}"), unit, v));
                }
            }
        }
    }
    if actors == 4 && variant.is_none() {
        out.extend(actor_step_rows(run, &format!("{actors} actor(s), {what}")));
    }
    if training {
        let u: Vec<f64> =
            lines.iter().filter(|l| l.lockstep == Some(false)).map(|l| l.updates_per_s).filter(|&u| u > 0.0).collect();
        if !u.is_empty() {
            out.push(summarise(
                "system",
                &format!("{actors} actor(s), learner updates (all workers), independent{suffix}"),
                "updates/s",
                u,
            ));
        }
    }
    out
}

/// The progress lines of `train.jsonl` that measure one stage alone: not the first (it
/// includes start-up), not one that began in the other stage (the line's `lockstep` is the
/// stage at its end; ADRL's global-stage ticks run the joint update, twice as slow), not the
/// one in which the updates began (the replay's warm-up ended inside it), and not a last,
/// partial one.
fn whole_stage_lines(lines: &[ProgressLine], log_every: u64) -> Vec<&ProgressLine> {
    let training = |l: &ProgressLine| l.updates_per_s > 0.0;
    lines
        .windows(2)
        .filter(|w| w[0].lockstep == w[1].lockstep && training(&w[0]) == training(&w[1]))
        .filter(|w| w[1].tick.checked_sub(w[0].tick) == Some(log_every))
        .map(|w| &w[1])
        .collect()
}

/// Where each progress line's CPU went, per tick: the cores' busy share, then milliseconds
/// of CPU per tick for the machine, the learner's tick loop, the rest of the learner (the
/// training thread and libtorch's threads) and everything else (the actors, on a quiet
/// machine). Set against the parts measured alone, this says whether a training loses its
/// time to idle cores or to work the parts do not have.
fn cpu_per_tick(lines: &[&ProgressLine]) -> Vec<(&'static str, &'static str, Vec<f64>)> {
    let mut busy = Vec::new();
    let (mut machine, mut tick_loop, mut training, mut rest) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for l in lines {
        let (ticks_s, Some(cpu)) = (l.ticks_per_s, &l.cpu) else { continue };
        if ticks_s <= 0.0 {
            continue;
        }
        let ms = |cores_worth: f64| 1000.0 * cores_worth / ticks_s;
        let cores = cpu.cores as f64;
        let (b, learner, lp) = (cpu.machine_busy, cpu.learner, cpu.tick_loop);
        if let Some(b) = b {
            busy.push(100.0 * b);
            machine.push(ms(b * cores));
        }
        if let (Some(learner), Some(lp)) = (learner, lp) {
            tick_loop.push(ms(lp));
            training.push(ms((learner - lp).max(0.0)));
        }
        if let (Some(b), Some(learner)) = (b, learner) {
            rest.push(ms((b * cores - learner).max(0.0)));
        }
    }
    vec![
        ("all cores busy", "%", busy),
        ("CPU per tick, whole machine", "ms", machine),
        ("CPU per tick, learner tick loop", "ms", tick_loop),
        ("CPU per tick, learner training threads", "ms", training),
        ("CPU per tick, actors and the rest", "ms", rest),
    ]
}

/// What each actor's step cost inside a training, by phase (`metrics/actors.jsonl`, one
/// line per actor as it exits; the actors are the samples): CPU of its thread per step,
/// set against the actor section's parts alone (physics, rendering, forward), then its
/// wait for the next control and its preemptions per step.
fn actor_step_rows(run: &Path, label: &str) -> Vec<Measurement> {
    let Ok(text) = std::fs::read_to_string(run.join("metrics/actors.jsonl")) else {
        return Vec::new();
    };
    let profiles: Vec<serde_json::Value> = text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    let mut rows = Vec::new();
    let mut row = |name: String, unit: &str, v: Vec<f64>| {
        if !v.is_empty() {
            rows.push(summarise("system", &name, unit, v));
        }
    };
    for phase in adrl_actor::STEP_PHASES.iter().filter(|&&p| p != adrl_actor::WAITING) {
        let v = profiles.iter().filter_map(|p| p["cpu_ms_per_step"][phase].as_f64()).collect();
        row(format!("{label}: actor step CPU, {phase}"), "ms", v);
    }
    let total = profiles
        .iter()
        .filter_map(|p| p["cpu_ms_per_step"].as_object())
        .map(|m| m.iter().filter(|(k, _)| *k != adrl_actor::WAITING).filter_map(|(_, v)| v.as_f64()).sum())
        .collect();
    row(format!("{label}: actor step CPU, all but waiting"), "ms", total);
    row(
        format!("{label}: actor waiting for the control (wall)"),
        "ms",
        profiles.iter().filter_map(|p| p["wall_ms_per_step"][adrl_actor::WAITING].as_f64()).collect(),
    );
    row(
        format!("{label}: actor preemptions per step"),
        "count",
        profiles.iter().filter_map(|p| p["preemptions_per_step"].as_f64()).collect(),
    );
    rows
}

/// A same-run baseline of the system section's 4-actor training.
#[derive(Clone, Copy)]
enum Variant {
    OneThread,
    /// The `net.learner_parallelism` the default config does not use.
    OtherParallelism,
    NoOverlap,
}

/// Median and spread of repeated measurements, printed as a table row.
pub(crate) fn summarise(section: &str, name: &str, unit: &str, mut v: Vec<f64>) -> Measurement {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let m = Measurement {
        section: section.into(),
        name: name.into(),
        unit: unit.into(),
        median: v[v.len() / 2],
        min: v[0],
        max: v[v.len() - 1],
    };
    println!(
        "{:<10} {:<44} {:>12.1} {:<14} [{:.1} .. {:.1}] over {} samples",
        m.section,
        m.name,
        m.median,
        m.unit,
        m.min,
        m.max,
        v.len()
    );
    m
}

/// The Python peer on the same MJCF files, cameras and network sizes as the default config,
/// 4 actors, acting only and acting + training; printed next to the system's own numbers.
fn peer(args: &BenchArgs, system: &[Measurement]) -> Result<Vec<Measurement>> {
    let root = std::env::var("ADRL_ROOT").map(PathBuf::from).unwrap_or_else(|_| PathBuf::from("."));
    let setup = root.join("launch/setup-peer.sh");
    anyhow::ensure!(setup.exists(), "cannot find {}; run adrl bench from the repository root", setup.display());
    let ok = std::process::Command::new("bash").arg(&setup).status()?;
    anyhow::ensure!(ok.success(), "the Python peer could not be installed (launch/setup-peer.sh)");
    let cfg = Config::load(None, &[])?;
    let scene = adrl_common::envs::Scene::new(cfg.env.task);
    let dir = args.out.join("peer");
    std::fs::create_dir_all(&dir)?;
    let xml = dir.join("model.xml");
    std::fs::write(&xml, scene.mjcf(&[false; 4], cfg.env.frame_size))?;
    let n = net_fc(&cfg);
    let mut c = std::process::Command::new(root.join(".deps/peer-venv/bin/python"));
    c.arg(root.join("launch/peer/peer.py")).arg("--xml");
    for _ in 0..4 {
        c.arg(&xml);
    }
    c.arg("--cameras").args(adrl_common::envs::CAMERA_NAMES);
    c.args(["--size", &cfg.env.frame_size.to_string(), "--stack", &cfg.env.frame_stack.to_string()]);
    c.args(["--substeps", &(scene.frame_skip * cfg.env.action_repeat).to_string()]);
    c.args(["--filters", &cfg.net.conv_filters.to_string(), "--kernel", &cfg.net.conv_kernel.to_string()]);
    c.arg("--strides").args(cfg.net.conv_strides.iter().map(|s| s.to_string()));
    c.args(["--bottleneck", &cfg.net.bottleneck.to_string()]);
    c.arg("--fc").args(n);
    c.args(["--max-steps", &cfg.env.max_episode_steps.to_string(), "--tau", &cfg.ddpg.tau.to_string()]);
    c.args(["--updates-per-tick", &cfg.ddpg.updates_per_tick.to_string()]);
    c.args(["--ticks", if args.quick { "150" } else { "400" }]);
    let o = c.output()?;
    anyhow::ensure!(o.status.success(), "the Python peer failed: {}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    let line = stdout.lines().last().unwrap_or("");
    let v: serde_json::Value = serde_json::from_str(line).map_err(|e| anyhow::anyhow!("peer output '{line}': {e}"))?;
    let mut out = Vec::new();
    for (key, what) in [("acting_only", "acting only"), ("acting_training", "acting + training")] {
        let rate = v[key].as_f64().unwrap_or(0.0);
        let ours = system.iter().find(|m| m.name == format!("4 actor(s), independent, {what}")).map(|m| m.median);
        let m = Measurement {
            section: "peer".into(),
            name: format!("python 4 actors, {what}"),
            unit: "ticks/s".into(),
            median: rate,
            min: rate,
            max: rate,
        };
        match ours {
            Some(r) => println!(
                "{:<10} {:<44} {:>12.1} {:<14} adrl {r:.1} ticks/s = {:.2}x the peer",
                m.section,
                m.name,
                m.median,
                m.unit,
                r / rate
            ),
            None => println!("{:<10} {:<44} {:>12.1} {:<14}", m.section, m.name, m.median, m.unit),
        }
        out.push(m);
    }
    Ok(out)
}

fn net_fc(cfg: &Config) -> Vec<String> {
    cfg.net.fc.iter().map(|u| u.to_string()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_actors_step_profiles_become_one_row_per_phase_with_one_sample_per_actor() {
        let run = std::env::temp_dir().join(format!("adrl-bench-profiles-{}", std::process::id()));
        std::fs::create_dir_all(run.join("metrics")).unwrap();
        let line = |rendering: f64| {
            serde_json::json!({
                "actor": 0, "steps": 100,
                "cpu_ms_per_step": {"physics": 0.2, "rendering": rendering, "forward": 0.4, "sending": 0.1,
                                    "parameters": 0.0, "waiting": 0.3, "other": 0.5},
                "wall_ms_per_step": {"waiting": 2.0},
                "preemptions_per_step": 1.5,
            })
            .to_string()
        };
        std::fs::write(run.join("metrics/actors.jsonl"), format!("{}\n{}\nnot json\n", line(3.0), line(5.0))).unwrap();
        let rows = actor_step_rows(&run, "4 actor(s), acting only");
        let get = |suffix: &str| rows.iter().find(|m| m.name.ends_with(suffix)).unwrap_or_else(|| panic!("{suffix}"));
        let rendering = get("CPU, rendering");
        assert_eq!((rendering.min, rendering.max), (3.0, 5.0));
        // Everything but the wait: 0.2 + r + 0.4 + 0.1 + 0.0 + 0.5.
        let total = get("CPU, all but waiting");
        assert!((total.min - 4.2).abs() < 1e-9 && (total.max - 6.2).abs() < 1e-9, "{total:?}");
        assert_eq!(get("(wall)").median, 2.0);
        assert_eq!(get("preemptions per step").median, 1.5);
        assert!(actor_step_rows(&run.join("missing"), "x").is_empty());
        std::fs::remove_dir_all(&run).unwrap();
    }

    #[test]
    fn a_stage_is_measured_on_the_lines_it_fills_alone() {
        let line = |tick: u64, lockstep: bool, updates: f64| -> ProgressLine {
            serde_json::from_value(serde_json::json!({"tick": tick, "updates": 0, "lockstep": lockstep, "updates_per_s": updates, "ticks_per_s": tick as f64})).unwrap()
        };
        let lines = [
            line(50, false, 0.0),  // start-up
            line(100, false, 0.0), // acting, warm-up
            line(150, false, 2.0), // the updates began in it
            line(200, false, 15.0),
            line(250, true, 9.0), // began in the workers' stage
            line(300, true, 9.0),
            line(350, false, 15.0), // began in the global stage
            line(400, false, 15.0),
            line(420, false, 15.0), // the last, partial line
        ];
        let kept: Vec<u64> = whole_stage_lines(&lines, 50).iter().map(|l| l.tick).collect();
        assert_eq!(kept, vec![100, 200, 300, 400]);
    }

    #[test]
    fn a_lines_cpu_is_split_per_tick() {
        // 40 ticks/s; two cores 75% busy = 1.5 cores = 37.5 ms a tick; the learner 1.0 core
        // (25 ms), of it the tick loop 0.2 (5 ms).
        let parse = |v: serde_json::Value| -> ProgressLine { serde_json::from_value(v).unwrap() };
        let line = parse(
            serde_json::json!({"tick": 40, "updates": 0, "updates_per_s": 0.0, "ticks_per_s": 40.0, "cpu": {"cores": 2, "machine_busy": 0.75, "learner": 1.0, "tick_loop": 0.2}}),
        );
        let no_cpu = parse(serde_json::json!({"tick": 80, "updates": 0, "updates_per_s": 0.0, "ticks_per_s": 40.0}));
        let rows = cpu_per_tick(&[&line, &no_cpu]);
        let get = |name: &str| rows.iter().find(|r| r.0 == name).map(|r| r.2.clone()).unwrap();
        let close = |v: Vec<f64>, x: f64| v.len() == 1 && (v[0] - x).abs() < 1e-9;
        assert!(close(get("all cores busy"), 75.0));
        assert!(close(get("CPU per tick, whole machine"), 37.5));
        assert!(close(get("CPU per tick, learner tick loop"), 5.0));
        assert!(close(get("CPU per tick, learner training threads"), 20.0));
        assert!(close(get("CPU per tick, actors and the rest"), 12.5));
    }
}
