//! `adrl bench --experiment`: how long the experiments' runs take on this machine, and what
//! they lose against their update alone and against the same update in PyTorch, all in
//! one bench run (the machine's speed drifts between runs: compare the ratios).
//!
//! Three cases, each the config an experiment uses: the state anchor (DDPG, one view),
//! DDPG on the front camera's keypoints, and ADRL on four cameras' keypoints. For each:
//! - a training of a few thousand environment steps through the real processes, updating
//!   from the start (no random steps, a small warm-up), read from its progress lines
//!   (`records::ProgressLine`): environment steps per second while it trains, and the same
//!   extrapolated to 100k steps (the random steps and the evaluations of a real run left
//!   out);
//! - the same networks' update alone on a synthetic batch, with the learner's threads
//!   (ADRL: the workers' stage's batched update and the global stage's joint update),
//!   weighted by how many of each the training made: `experiment_vs_update` is the update
//!   time over the training's wall time (1.0: nothing but updates);
//! - the same update in PyTorch (`launch/peer/update.py`, one thread, same sizes):
//!   `update_vs_peer` is the peer's time over ours (above 1: ours is faster).

use std::path::Path;
use std::time::Instant;

use adrl_common::config::{Algo, Config};
use adrl_common::envs::{MultiViewEnv, ObsShape};
use adrl_common::nets::NetSpec;
use adrl_learner::algorithms::adrl::global::AttentionGlobal;
use adrl_learner::training::Workers;
use anyhow::{Context, Result};

use crate::bench::{BenchArgs, Measurement, summarise, synthetic_replay};

/// One experiment config the section times.
struct Case {
    /// Row names and file names.
    key: &'static str,
    what: &'static str,
    toml: &'static str,
    origin: &'static str,
    algo: Algo,
    actors: usize,
    /// `net.learner_threads` (None: the config's).
    learner_threads: Option<i32>,
}

const CASES: [Case; 3] = [
    Case {
        key: "anchor",
        what: "state anchor (DDPG, hopper, 1 view)",
        toml: include_str!("../../configs/anchor-hopper-ddpg.toml"),
        origin: "configs/anchor-hopper-ddpg.toml",
        algo: Algo::Ddpg,
        actors: 1,
        learner_threads: None,
    },
    Case {
        key: "keypoints-ddpg",
        what: "keypoints DDPG (front camera)",
        toml: include_str!("../../configs/keypoints.toml"),
        origin: "configs/keypoints.toml",
        algo: Algo::Ddpg,
        actors: 1,
        learner_threads: None,
    },
    Case {
        key: "keypoints-adrl",
        what: "keypoints ADRL (4 views)",
        toml: include_str!("../../configs/keypoints.toml"),
        origin: "configs/keypoints.toml",
        algo: Algo::Adrl,
        actors: 4,
        learner_threads: None,
    },
];

/// The A/B of the member threads (the full section only): ADRL's run with the learner on
/// one thread (`net.learner_threads = 1`), so that neither stage's update spreads its
/// workers over the cores.
const ONE_LEARNER_THREAD: Case = Case {
    key: "keypoints-adrl-one-thread",
    what: "keypoints ADRL (4 views), the learner on one thread",
    toml: include_str!("../../configs/keypoints.toml"),
    origin: "configs/keypoints.toml",
    algo: Algo::Adrl,
    actors: 4,
    learner_threads: Some(1),
};

/// What the training of one case did while it trained: wall seconds and environment steps,
/// and the updates made in each stage (independent, lockstep).
#[derive(Debug, Default, Clone, Copy)]
struct Trained {
    wall_s: f64,
    env_steps: f64,
    updates: [f64; 2],
}

/// Named ratios of one bench run (None: a side was not measured).
pub type Ratios = Vec<(String, Option<f64>)>;

/// The rows of the section and its ratios (`experiment_vs_update/<case>`,
/// `update_vs_peer/<case>`).
pub fn run(args: &BenchArgs) -> Result<(Vec<Measurement>, Ratios)> {
    let steps: u64 = if args.quick { 2000 } else { 5000 };
    let dir = args.out.join("experiment-runs");
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir)?;
    let (mut rows, mut ratios) = (Vec::new(), Vec::new());
    let ab = if args.quick { None } else { Some(&ONE_LEARNER_THREAD) };
    for case in CASES.iter().chain(ab) {
        let cfg = case_config(case)?;
        let trained = train(case, &cfg, steps, &dir)?;
        let rate = trained.env_steps / trained.wall_s.max(1e-9);
        rows.push(row(case, "training, environment steps per second", "steps/s", rate));
        rows.push(row(case, "training, 100k environment steps (extrapolated)", "min", 1e5 / rate / 60.0));
        let (per_update, update_rows) = update_alone(case, &cfg, args.reps)?;
        rows.extend(update_rows);
        let update_s = trained.updates[0] * per_update[0] / 1e3 + trained.updates[1] * per_update[1] / 1e3;
        ratios.push((format!("experiment_vs_update/{}", case.key), Some(update_s / trained.wall_s.max(1e-9))));
        let peer = if args.peer || args.quick { peer_update(case, &cfg, args)? } else { [None, None] };
        // Ours against the peer on the updates the training made, stage by stage.
        let ours: f64 = (0..2).map(|s| trained.updates[s] * per_update[s]).sum();
        let theirs: Option<f64> = (0..2)
            .map(|s| if trained.updates[s] > 0.0 { peer[s].map(|p| trained.updates[s] * p) } else { Some(0.0) })
            .sum();
        for (s, p) in peer.iter().enumerate() {
            if let Some(p) = p {
                rows.push(row(case, &format!("peer (PyTorch), {} update", stage_name(case, s)), "ms", *p));
            }
        }
        ratios.push((format!("update_vs_peer/{}", case.key), theirs.map(|t| t / ours.max(1e-12))));
    }
    Ok((rows, ratios))
}

fn row(case: &Case, name: &str, unit: &str, v: f64) -> Measurement {
    summarise("experiment", &format!("{}: {name}", case.what), unit, vec![v])
}

fn stage_name(case: &Case, stage: usize) -> &'static str {
    match (case.algo, stage) {
        (Algo::Adrl, 0) => "workers' stage (4 workers batched)",
        (Algo::Adrl, _) => "global stage (joint)",
        _ => "DDPG",
    }
}

/// The case's config as its experiments run it.
fn case_config(case: &Case) -> Result<Config> {
    let mut cfg = Config::from_toml(case.toml, case.origin)?;
    cfg.run.algo = case.algo;
    cfg.run.actors = case.actors;
    if let Some(threads) = case.learner_threads {
        cfg.net.learner_threads = threads;
    }
    cfg.validate().map_err(|e| anyhow::anyhow!("{}: {e}", case.origin))?;
    Ok(cfg)
}

/// Train `steps` environment steps of the case through the real processes, updating from
/// the start, and read what it did while it trained from its progress lines: only windows
/// that lie inside one stage with updates running at both ends (the first window with
/// updates includes the warm-up).
fn train(case: &Case, cfg: &Config, steps: u64, dir: &Path) -> Result<Trained> {
    let log_every = if case.actors == 4 { 100 } else { 250 };
    let mut run = cfg.clone();
    run.run.out_dir = dir.to_path_buf();
    run.run.algo = case.algo;
    run.run.actors = case.actors;
    run.run.total_steps = steps;
    run.run.log_every = log_every;
    run.exploration.random_steps = 0;
    run.ddpg.warmup = 2 * cfg.ddpg.batch_size;
    run.eval.every_steps = 0;
    run.runtime.checkpoint_every_ticks = 0;
    let lines = crate::bench::train_quietly(&run, case.key)?;
    let mut t = Trained::default();
    for w in lines.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        let whole = a.lockstep == b.lockstep && a.updates_per_s > 0.0 && b.tick - a.tick == log_every;
        if !whole || b.ticks_per_s <= 0.0 {
            continue;
        }
        t.wall_s += (b.tick - a.tick) as f64 / b.ticks_per_s;
        t.env_steps += (b.env_steps - a.env_steps) as f64;
        t.updates[usize::from(b.lockstep == Some(true))] += (b.updates - a.updates) as f64;
    }
    anyhow::ensure!(t.wall_s > 0.0, "benchmark training {}: no progress window with updates", case.key);
    Ok(t)
}

/// The case's update alone, ms per update for each stage (workers' or DDPG's, then ADRL's
/// joint one), with the learner's threads, on synthetic batches; and its rows.
fn update_alone(case: &Case, cfg: &Config, reps: usize) -> Result<([f64; 2], Vec<Measurement>)> {
    use adrl_learner::algorithms::{TrainContext, off_policy::own_batches};
    let shape = MultiViewEnv::new(cfg, &[])?.shape();
    let spec = NetSpec::new(cfg, &shape);
    let d = &cfg.ddpg;
    let n = case.actors;
    let outer = tch::get_num_threads();
    tch::set_num_threads(cfg.net.intra_op_threads());
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(1);
    let mut ctx = TrainContext { rng: &mut rng, device: tch::Device::Cpu, ticks: 1 };
    let replays: Vec<_> = (0..n).map(|w| synthetic_replay(cfg, shape.obs, 1, w)).collect();
    let (batch, _, _) = own_batches(&replays, d.batch_size, 1, false, &mut ctx).context("filled replays")?;
    let mut workers = Workers::new(&spec, n, tch::Device::Cpu, d.actor_lr, d.critic_lr)
        .with_member_threads(cfg.net.member_threads())
        .with_actor_beside_critic(case.algo == Algo::Ddpg && d.actor_beside_critic);
    let mut times = [0.0; 2];
    let mut rows = Vec::new();
    let mut workers_update = |w: &mut Workers| {
        w.update(&batch, cfg.returns.gamma, d.tau, None);
    };
    times[0] = threads_ab(case, 0, reps, &mut workers, &mut workers_update, &mut rows);
    if case.algo == Algo::Ddpg {
        beside_ab(case, reps, &mut workers, &mut workers_update, &mut rows);
    }
    if case.algo == Algo::Adrl {
        let lockstep = synthetic_replay(cfg, shape.obs, n, 0);
        let lb = lockstep.sample(d.batch_size, None, ctx.rng, tch::Device::Cpu).context("filled replay")?;
        let mut global = AttentionGlobal::new(
            &spec,
            n,
            cfg.adrl.attention_init,
            cfg.adrl.global_stage,
            tch::Device::Cpu,
            (d.actor_lr, d.critic_lr),
        );
        global.learner.update_threads = cfg.net.lockstep_threads();
        let mut joint_update = |w: &mut Workers| {
            global.update(w, &lb, cfg.returns.gamma, d.tau);
        };
        times[1] = threads_ab(case, 1, reps, &mut workers, &mut joint_update, &mut rows);
    }
    tch::set_num_threads(outer);
    Ok((times, rows))
}

/// `update` timed as the run does it (the workers over their member threads) and,
/// interleaved in the same reps, with every member on the calling thread: the A/B of
/// `net.learner_parallelism = "members"`. Pushes the rows of `stage`; returns the
/// as-run median (ms per update).
fn threads_ab(
    case: &Case,
    stage: usize,
    reps: usize,
    workers: &mut Workers,
    update: &mut dyn FnMut(&mut Workers),
    rows: &mut Vec<Measurement>,
) -> f64 {
    let threads = workers.member_threads;
    let (mut as_run, mut on_one) = (Vec::new(), Vec::new());
    for _ in 0..reps.max(1) {
        for (t, v) in [(threads, &mut as_run), (1, &mut on_one)] {
            workers.set_member_threads(t);
            v.push(ms_per_update(workers, update));
        }
    }
    workers.set_member_threads(threads);
    let what = format!("{}: {} update alone", case.what, stage_name(case, stage));
    let m = summarise("experiment", &what, "ms", as_run);
    let median = m.median;
    rows.push(m);
    if threads > 1 {
        rows.push(summarise("experiment", &format!("{what} on one thread"), "ms", on_one));
    }
    median
}

/// Milliseconds per `update` of `w`: 40 timed after 5 untimed.
fn ms_per_update(w: &mut Workers, update: &mut dyn FnMut(&mut Workers)) -> f64 {
    let k = 40;
    for _ in 0..5 {
        update(w);
    }
    let t0 = Instant::now();
    for _ in 0..k {
        update(w);
    }
    t0.elapsed().as_secs_f64() * 1e3 / k as f64
}

/// The A/B of `ddpg.actor_beside_critic` on a one-network update, interleaved in the same
/// reps: rows for the actor's passes beside the critic's and after its step.
fn beside_ab(
    case: &Case,
    reps: usize,
    workers: &mut Workers,
    update: &mut dyn FnMut(&mut Workers),
    rows: &mut Vec<Measurement>,
) {
    let as_run = workers.actor_beside_critic;
    let (mut beside, mut after) = (Vec::new(), Vec::new());
    for _ in 0..reps.max(1) {
        for (on, v) in [(true, &mut beside), (false, &mut after)] {
            workers.actor_beside_critic = on;
            v.push(ms_per_update(workers, update));
        }
    }
    workers.actor_beside_critic = as_run;
    let what = format!("{}: DDPG update alone, the actor", case.what);
    rows.push(summarise("experiment", &format!("{what} beside the critic"), "ms", beside));
    rows.push(summarise("experiment", &format!("{what} after the critic's step"), "ms", after));
}

/// The same update in PyTorch (`launch/peer/update.py` in the peer's venv), ms per update
/// for each stage; None where the peer is not installed.
fn peer_update(case: &Case, cfg: &Config, args: &BenchArgs) -> Result<[Option<f64>; 2]> {
    let root = std::env::var("ADRL_ROOT").map(std::path::PathBuf::from).unwrap_or_else(|_| ".".into());
    let python = root.join(".deps/peer-venv/bin/python");
    if !python.exists() {
        println!("experiment  (the Python peer is not installed: launch/setup-peer.sh; update_vs_peer not measured)");
        return Ok([None, None]);
    }
    let shape = MultiViewEnv::new(cfg, &[])?.shape();
    let ObsShape::Vector { dim } = shape.obs else { anyhow::bail!("{}: the section times vector views", case.key) };
    let d = &cfg.ddpg;
    let modes: &[&str] = if case.algo == Algo::Adrl { &["workers", "joint"] } else { &["single"] };
    let mut out = [None, None];
    for (s, mode) in modes.iter().enumerate() {
        let mut c = std::process::Command::new(&python);
        c.arg(root.join("launch/peer/update.py")).args(["--mode", mode]);
        c.args(["--obs-dim", &(dim * cfg.env.frame_stack).to_string()]);
        c.arg("--encoder").args(cfg.net.vector_encoder.iter().map(|u| u.to_string()));
        c.args(["--bottleneck", &cfg.net.bottleneck.to_string()]);
        c.arg("--fc").args(cfg.net.fc.iter().map(|u| u.to_string()));
        c.args(["--action-dim", &shape.action_dim.to_string(), "--batch", &d.batch_size.to_string()]);
        c.args(["--workers", &case.actors.to_string(), "--tau", &d.tau.to_string()]);
        c.args(["--updates", if args.quick { "60" } else { "200" }]);
        let o = c.output()?;
        anyhow::ensure!(o.status.success(), "the PyTorch peer failed: {}", String::from_utf8_lossy(&o.stderr));
        let text = String::from_utf8_lossy(&o.stdout);
        let line = text.lines().last().unwrap_or("");
        let v: PeerLine = serde_json::from_str(line).map_err(|e| anyhow::anyhow!("peer output '{line}': {e}"))?;
        out[s] = Some(v.ms_per_update);
    }
    Ok(out)
}

/// What `launch/peer/update.py` prints.
#[derive(serde::Deserialize)]
struct PeerLine {
    ms_per_update: f64,
}
