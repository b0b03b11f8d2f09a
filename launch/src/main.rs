//! `adrl`: the command-line front door of the ADRL training system.
//!
//! `adrl train` is the supervisor (see `launch/run.sh`); `adrl learner` and `adrl actor` are
//! the processes it starts; `adrl eval`, `adrl report` and `adrl experiment` make the paper's
//! tables and figures; `adrl render` writes every camera of a task to PNG files.

mod archive;
mod bench;
mod bench_experiment;
mod doctor;
mod drive;
mod eval;
mod experiment;
mod mkl_dispatch;
mod plot;
mod render;
mod report;
mod stats;
pub mod supervisor;
mod transport_bench;

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use adrl_common::config::Config;
use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "adrl", version, about = "Multi-view attention actor-critic RL (ADRL, IJCAI 2019) on MuJoCo")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train: start the learner and one actor per camera view, supervise them.
    Train(supervisor::TrainArgs),
    /// The learner process (started by `train`).
    #[command(hide = true)]
    Learner {
        #[arg(long)]
        run_dir: PathBuf,
        #[arg(long)]
        resume: bool,
    },
    /// An actor process: started by `train` on the learner's host (--run-dir), or by hand
    /// on another host (--connect to a learner with runtime.listen; see the README).
    Actor(ActorArgs),
    /// A network peer that claims a view: it sends hellos for it for a while (the tests of
    /// the learner's refusals; a real actor refuses a view it is not granted by itself).
    #[command(hide = true)]
    Claim {
        #[arg(long)]
        connect: String,
        #[arg(long)]
        run_id: String,
        #[arg(long)]
        view: usize,
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
    },
    /// Render every camera of a task to PNG files.
    Render(render::RenderArgs),
    /// Drive Car-Track's tracks with the scripted driver: laps, lap times, speeds.
    Drive(drive::DriveArgs),
    /// Evaluate a trained run: deterministic policy, N(0, 0.01) on every view, time and
    /// distance before termination (the paper's protocol).
    Eval(eval::EvalArgs),
    /// Table 1, Table 2, the irrelevant-views figure and training curves from run folders.
    Report(report::ReportArgs),
    /// Train, evaluate and report one experiment file (configs/experiments/); resumable.
    Experiment(experiment::ExperimentArgs),
    /// Draw a run's learning curves and attention weights to PNG.
    Plot(plot::PlotArgs),
    /// Compress archived run folders' metrics in place and write their manifests (what an
    /// experiment does when it archives a run).
    Archive(archive::ArchiveArgs),
    /// Time the parts: physics, rendering, networks, and the resulting step-rate limit.
    Bench(bench::BenchArgs),
    /// Step a task with a scripted action sequence and print state and frame hashes
    /// (the cross-process determinism check of the lockstep stage).
    #[command(hide = true)]
    Probe {
        #[arg(long, default_value = "hopper-stairs")]
        task: String,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long, default_value_t = 30)]
        steps: usize,
        #[arg(long, default_value_t = 0)]
        view: usize,
    },
    /// Print a task's MJCF model (cameras included), e.g. to open it in MuJoCo's viewer.
    Mjcf {
        #[arg(long, default_value = "hopper-stairs")]
        task: String,
        /// Offscreen buffer size the model asks for.
        #[arg(long, default_value_t = 84)]
        size: usize,
    },
    /// A stand-in actor for the transport benchmark.
    #[command(hide = true)]
    BenchEcho(transport_bench::EchoArgs),
    /// What this build and machine can do: libtorch and CUDA, MuJoCo, headless rendering.
    Doctor,
    /// Print the resolved config (embedded default, or a file, with --set overrides).
    Config {
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long = "set", value_name = "KEY=VALUE")]
        overrides: Vec<String>,
    },
}

/// Config and run id of a child process, from the run folder the supervisor prepared.
fn run_folder(run_dir: &std::path::Path) -> Result<(Config, String)> {
    let cfg = Config::load_run(run_dir)?;
    let id = run_dir.file_name().and_then(|n| n.to_str()).context("run folder has no name")?.to_string();
    Ok((cfg, id))
}

fn stop_flag() -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    ctrlc::set_handler(move || s.store(true, Ordering::SeqCst)).context("cannot install the Ctrl-C handler")?;
    Ok(stop)
}

/// Append one JSON line to `path` (one write: actors that exit together do not interleave).
fn append_json_line(path: &std::path::Path, value: &impl serde::Serialize) -> Result<()> {
    use std::io::Write;
    let mut line = serde_json::to_vec(value)?;
    line.push(b'\n');
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("opening {}", path.display()))?
        .write_all(&line)
        .with_context(|| format!("writing {}", path.display()))
}

/// `adrl actor`'s arguments.
#[derive(clap::Args, Debug)]
struct ActorArgs {
    /// The run's folder (local actors, started by `train`).
    #[arg(long, required_unless_present = "connect", conflicts_with_all = ["connect", "run_id", "zenoh_config", "tls_root_ca"])]
    pub run_dir: Option<PathBuf>,
    /// The learner's endpoint, tcp/HOST:PORT (its runtime.listen).
    #[arg(long, requires = "run_id", value_name = "tcp/HOST:PORT")]
    pub connect: Option<String>,
    /// The run to join (the learner prints it, and its folder is named after it).
    #[arg(long)]
    pub run_id: Option<String>,
    /// The view (camera) this actor serves.
    #[arg(long, visible_alias = "view")]
    pub id: usize,
    /// A zenoh config file (JSON5) for this actor's session: TLS, user/password.
    #[arg(long, requires = "connect")]
    pub zenoh_config: Option<PathBuf>,
    /// How long to keep trying to reach the learner, in seconds.
    #[arg(long, default_value_t = 60.0, requires = "connect")]
    pub connect_timeout: f64,
    /// This actor's credentials, `user:password` on the first line (default:
    /// $ADRL_ZENOH_CREDENTIALS); the learner admits those its own file lists.
    #[arg(long, requires = "connect")]
    pub credentials: Option<PathBuf>,
    /// The CA (PEM) that signed the learner's certificate, for a tls/HOST:PORT learner.
    #[arg(long, requires = "connect")]
    pub tls_root_ca: Option<PathBuf>,
}

fn run(cli: Cli) -> Result<i32> {
    match cli.command {
        Command::Train(a) => supervisor::train(a),
        Command::Learner { run_dir, resume } => {
            let (cfg, id) = run_folder(&run_dir)?;
            let stop = stop_flag()?;
            let mut learner = adrl_learner::runtime::Learner::new(&cfg, &id, &run_dir, resume)?;
            learner.run(stop)?;
            Ok(0)
        }
        Command::Claim { connect, run_id, view, seconds } => {
            let auth = adrl_common::protocol::remote::Auth::actor(None)?;
            let timeout = std::time::Duration::from_secs(30);
            let tls = adrl_common::protocol::remote::Tls::None;
            let (e, _) = adrl_common::protocol::remote::ActorEndpoint::connect(
                &connect, None, &auth, &tls, &run_id, view, timeout,
            )?;
            let t0 = std::time::Instant::now();
            while t0.elapsed().as_secs_f64() < seconds {
                e.send_hello(view)?;
                std::thread::sleep(std::time::Duration::from_millis(100));
            }
            Ok(0)
        }
        Command::Actor(a) => run_actor(a),
        Command::Render(a) => render::run(a).map(|_| 0),
        Command::Drive(a) => drive::run(a),
        Command::Doctor => doctor::run().map(|_| 0),
        Command::Bench(a) => bench::run(a).map(|_| 0),
        Command::Plot(a) => plot::run(a).map(|_| 0),
        Command::Archive(a) => archive::run(a).map(|_| 0),
        Command::Eval(a) => eval::run(a).map(|_| 0),
        Command::Report(a) => report::run(a).map(|_| 0),
        Command::Experiment(a) => experiment::run(a).map(|_| 0),
        Command::Mjcf { task, size } => {
            let task = adrl_common::config::Task::parse(&task).map_err(anyhow::Error::msg)?;
            print!("{}", adrl_common::envs::Scene::new(task).mjcf(&[false; 4], size));
            Ok(0)
        }
        Command::BenchEcho(a) => transport_bench::echo(a).map(|_| 0),
        Command::Probe { task, seed, steps, view } => probe(&task, seed, steps, view),
        Command::Config { config, overrides } => {
            print!("{}", Config::load(config.as_deref(), &overrides)?.to_toml());
            Ok(0)
        }
    }
}

/// `adrl probe`: a scripted action sequence's final state hash and frame hash.
fn probe(task: &str, seed: u64, steps: usize, view: usize) -> Result<i32> {
    let mut cfg = Config::default();
    cfg.env.task = adrl_common::config::Task::parse(task).map_err(anyhow::Error::msg)?;
    cfg.env.frame_size = 32;
    cfg.env.env_noise_var = 0.01;
    let mut env = adrl_common::envs::MultiViewEnv::new(&cfg, &[view])?;
    env.reset(seed)?;
    let mut frames = std::collections::hash_map::DefaultHasher::new();
    for k in 0..steps {
        let a: Vec<f32> = (0..env.action_dim()).map(|i| ((k * 3 + i) as f32 * 0.7).sin()).collect();
        let out = env.step(&a)?;
        std::hash::Hash::hash(env.frame(0), &mut frames);
        if out.done() {
            env.reset(seed + k as u64)?;
        }
    }
    println!("state {:016x} frames {:016x}", env.state_hash(), std::hash::Hasher::finish(&frames));
    Ok(0)
}

/// An actor process: local (a run folder) or remote (a learner's endpoint); its exit code.
fn run_actor(a: ActorArgs) -> Result<i32> {
    let id = a.id;
    let (cfg, run_id, transport) = match (a.run_dir.as_ref(), a.connect.as_deref()) {
        (Some(dir), _) => {
            let (cfg, run_id) = run_folder(dir)?;
            (cfg, run_id, adrl_actor::Transport::Local)
        }
        (None, Some(endpoint)) => connect_remote(&a, endpoint)?,
        (None, None) => unreachable!("clap requires --run-dir or --connect"),
    };
    anyhow::ensure!(id < cfg.run.actors, "actor id {id} is out of range: the run has {} actors", cfg.run.actors);
    let stop = stop_flag()?;
    // The method says which camera this actor renders and whose network it runs.
    let plan = adrl_learner::algorithms::actor_plan(&cfg, id);
    let end = adrl_actor::run(&cfg, &run_id, id, plan, transport, stop)?;
    // A local actor's profile goes beside the learner's metrics (`adrl bench` reads it).
    if let Some(dir) = &a.run_dir
        && let Err(e) = append_json_line(&dir.join("metrics/actors.jsonl"), &end.profile)
    {
        eprintln!("actor {id}: its step profile was not saved ({e:#})");
    }
    Ok(match end.exit {
        adrl_actor::ActorExit::Shutdown => 0,
        adrl_actor::ActorExit::LearnerSilent => supervisor::EXIT_LEARNER_SILENT,
    })
}

/// A remote actor's connection to the learner at `endpoint`, and the run's config it sends
/// (a view it does not grant is refused here).
fn connect_remote(a: &ActorArgs, endpoint: &str) -> Result<(Config, String, adrl_actor::Transport)> {
    let (id, run_id) = (a.id, a.run_id.clone().expect("clap requires --run-id with --connect"));
    anyhow::ensure!(
        a.connect_timeout.is_finite() && a.connect_timeout > 0.0,
        "--connect-timeout must be a positive number of seconds"
    );
    let auth = adrl_common::protocol::remote::Auth::actor(a.credentials.as_deref())?;
    let tls = adrl_common::protocol::remote::Tls::actor(endpoint, a.tls_root_ca.as_deref(), a.zenoh_config.as_deref())?;
    let (e, text) = adrl_common::protocol::remote::ActorEndpoint::connect(
        endpoint,
        a.zenoh_config.as_deref(),
        &auth,
        &tls,
        &run_id,
        id,
        std::time::Duration::from_secs_f64(a.connect_timeout),
    )?;
    let cfg = Config::from_toml(&text, &format!("the learner's config at {endpoint}"))?;
    anyhow::ensure!(
        cfg.runtime.remote_views.contains(&id),
        "view {id} is not one of run {run_id}'s remote views {:?} (runtime.remote_views): its actor runs on the learner's host",
        cfg.runtime.remote_views
    );
    Ok((cfg, run_id, adrl_actor::Transport::Remote(Box::new(e))))
}

/// Mesa's llvmpipe starts one rasteriser thread per core for every GL context and hands each
/// frame to them; a 48x48 or 84x84 frame is one or two 64-pixel tiles, so the hand-off costs
/// more than it spreads (measured with `adrl bench --quick`: one 48x48 view 240 -> 316 frames/s,
/// 84x84 209 -> 283 with rasterising in the calling thread), and four actors' eight idle
/// rasteriser threads compete with the learner's. `LP_NUM_THREADS=0` rasterises in the
/// calling thread; a value the user set is kept. Set before any thread starts, so every
/// process of a run (actors, learner, evaluation, the bench's peer) inherits it.
fn render_in_the_calling_thread() {
    if std::env::var_os("LP_NUM_THREADS").is_none() {
        // SAFETY: called first thing in main, before this process starts any thread.
        unsafe { std::env::set_var("LP_NUM_THREADS", "0") };
    }
}

fn main() {
    render_in_the_calling_thread();
    let cli = Cli::parse();
    // A command whose output goes into a pipe that closes (`adrl experiment --dry-run |
    // head`) ends quietly, as Unix tools do. Not the processes of a training: the supervisor
    // must stop its children in order, whatever happens to its stdout.
    if !matches!(&cli.command, Command::Train(_) | Command::Learner { .. } | Command::Actor { .. })
        && !matches!(&cli.command, Command::Experiment(e) if !e.dry_run)
    {
        // SAFETY: restoring the default disposition of one signal before any thread starts.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    match run(cli) {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            // One line: what went wrong and, where we know it, how to fix it.
            eprintln!("adrl: error: {e:#}");
            std::process::exit(2);
        }
    }
}
