//! `adrl train`: the supervisor. Starts one learner and N actors as child processes,
//! streams their logs with a prefix (and into the run folder), restarts an actor that dies
//! (with a back-off), stops everything on Ctrl-C, and leaves no shared memory behind.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use adrl_common::config::Config;
use adrl_common::protocol::{self, IOX_ROOT};
use anyhow::{Context, Result, bail};

/// Exit code of an actor that stopped because the learner went silent.
pub const EXIT_LEARNER_SILENT: i32 = 3;
/// A learner that keeps dying is a bug to report, not to hide behind restarts: killed this
/// many times within `LEARNER_RESTART_WINDOW`, it is crash-looping and the run stops. Killed
/// less often it is restarted every time, so a long run outlives sporadic kills (an OOM
/// killer, a host's maintenance) however many there are over its days.
const MAX_LEARNER_RESTARTS: usize = 3;
const LEARNER_RESTART_WINDOW: Duration = Duration::from_secs(60);

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// TOML config; without it the embedded CPU-sized default (configs/default.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Number of actor processes = camera views (overrides run.actors).
    #[arg(long)]
    pub actors: Option<usize>,
    /// Override a config value, e.g. --set ddpg.batch_size=64 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Name of the run (its folder under run.out_dir); default: task, date and time.
    #[arg(long)]
    pub run_id: Option<String>,
    /// Continue the run in this folder from its last checkpoint, with its own config.
    #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["config", "actors", "run_id"])]
    pub resume: Option<PathBuf>,
}

/// Resolve the run folder and config of a `train` invocation and write the config there.
pub fn prepare_run(args: &TrainArgs) -> Result<(Config, String, PathBuf)> {
    if let Some(dir) = &args.resume {
        let cfg_path = dir.join("config.toml");
        if !cfg_path.exists() {
            bail!(
                "{} is not a run folder (no config.toml); pass the folder `adrl train` printed at start",
                dir.display()
            );
        }
        let cfg = Config::load(Some(&cfg_path), &args.overrides)?;
        let run_id = dir.file_name().and_then(|n| n.to_str()).context("run folder has no name")?.to_string();
        return Ok((cfg, run_id, dir.clone()));
    }
    // --actors is one more override, applied with the others (so that e.g. `--actors 1
    // --set run.algo="ddpg"` validates as a whole).
    let mut overrides = args.overrides.clone();
    if let Some(n) = args.actors {
        overrides.push(format!("run.actors={n}"));
    }
    let cfg = Config::load(args.config.as_deref(), &overrides).map_err(|e| {
        anyhow::anyhow!("{e}{}", args.actors.map(|n| format!(" (with --actors {n})")).unwrap_or_default())
    })?;
    let run_id = match &args.run_id {
        Some(id) => {
            if id.is_empty() || !id.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c)) {
                bail!("--run-id '{id}': use letters, digits, '-', '_' and '.' only");
            }
            id.clone()
        }
        None => format!("{}-{}", cfg.env.task.name(), utc_stamp()),
    };
    let dir = cfg.run.out_dir.join(&run_id);
    Ok((cfg, run_id, dir))
}

/// The run is ours while this file holds our pid; a second `train` with the same id refuses.
struct RunLock {
    path: PathBuf,
    registry: PathBuf,
}

fn pid_alive(pid: i32) -> bool {
    // SAFETY: signal 0 only checks that the process exists.
    pid > 0 && unsafe { libc::kill(pid, 0) } == 0
}

impl RunLock {
    fn take(run_dir: &Path, run_id: &str) -> Result<RunLock> {
        std::fs::create_dir_all(run_dir).with_context(|| format!("cannot create run folder {}", run_dir.display()))?;
        let path = run_dir.join("supervisor.pid");
        if let Ok(text) = std::fs::read_to_string(&path)
            && let Ok(pid) = text.trim().parse::<i32>()
            && pid_alive(pid)
            && pid != std::process::id() as i32
        {
            bail!(
                "run '{run_id}' is already running (supervisor pid {pid}); choose another --run-id or stop that run first"
            );
        }
        std::fs::write(&path, std::process::id().to_string())?;
        let reg_dir = PathBuf::from(IOX_ROOT).join("runs");
        std::fs::create_dir_all(&reg_dir)?;
        let registry = reg_dir.join(protocol::iox_prefix(run_id));
        std::fs::write(&registry, std::process::id().to_string())?;
        Ok(RunLock { path, registry })
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
        let _ = std::fs::remove_file(&self.registry);
    }
}

/// "exit 2", "killed by signal 9 (SIGKILL)".
fn describe(status: &ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exit {c}"),
        (None, Some(9)) => "killed by signal 9 (SIGKILL)".into(),
        (None, Some(15)) => "killed by signal 15 (SIGTERM)".into(),
        (None, Some(s)) => format!("killed by signal {s}"),
        (None, None) => "ended".into(),
    }
}

/// Remove the iceoryx2 files of runs whose supervisor is gone (killed, machine crash).
pub fn clean_stale_runs() -> usize {
    let reg_dir = PathBuf::from(IOX_ROOT).join("runs");
    let Ok(entries) = std::fs::read_dir(&reg_dir) else { return 0 };
    let mut removed = 0;
    for e in entries.flatten() {
        let prefix = e.file_name().to_string_lossy().to_string();
        let pid = std::fs::read_to_string(e.path()).ok().and_then(|t| t.trim().parse::<i32>().ok()).unwrap_or(0);
        if !pid_alive(pid) {
            removed += protocol::remove_prefixed_files(&prefix).unwrap_or(0);
            let _ = std::fs::remove_file(e.path());
        }
    }
    removed
}

struct Proc {
    name: String,
    child: Child,
    started: Instant,
}

fn spawn(name: &str, args: &[String], log: &Path, out: Arc<Mutex<()>>) -> Result<Proc> {
    let exe = std::env::current_exe().context("cannot find the adrl executable")?;
    let mut child = Command::new(exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("cannot start {name}"))?;
    let file = Arc::new(Mutex::new(
        std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log)
            .with_context(|| format!("cannot open {}", log.display()))?,
    ));
    for stream in [
        child.stdout.take().map(|s| Box::new(s) as Box<dyn std::io::Read + Send>),
        child.stderr.take().map(|s| Box::new(s) as Box<dyn std::io::Read + Send>),
    ]
    .into_iter()
    .flatten()
    {
        let (file, out, prefix) = (file.clone(), out.clone(), format!("[{name}]"));
        std::thread::spawn(move || {
            for line in BufReader::new(stream).lines().map_while(Result::ok) {
                {
                    let _g = out.lock().unwrap();
                    println!("{prefix} {line}");
                }
                let _ = writeln!(file.lock().unwrap(), "{line}");
            }
        });
    }
    Ok(Proc { name: name.to_string(), child, started: Instant::now() })
}

fn signal(p: &Proc, sig: i32) {
    // SAFETY: sending a signal to our own child's pid.
    unsafe {
        libc::kill(p.child.id() as i32, sig);
    }
}

fn wait_for(p: &mut Proc, timeout: Duration) -> Option<ExitStatus> {
    let t0 = Instant::now();
    loop {
        if let Ok(Some(s)) = p.child.try_wait() {
            return Some(s);
        }
        if t0.elapsed() > timeout {
            return None;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Run a whole training: returns the process exit code.
pub fn train(args: TrainArgs) -> Result<i32> {
    let (cfg, run_id, run_dir) = prepare_run(&args)?;
    // Before anything is written or started: a port the network reaches admits only
    // authenticated actors (or says it is meant to be open).
    if let Some(endpoint) = &cfg.runtime.listen {
        protocol::remote::Admission::of(&cfg.runtime)?.check(endpoint)?;
    }
    // A device this build or machine does not have (net.device = "cuda").
    adrl_learner::device::device_of(&cfg)?;
    let resume = args.resume.is_some();
    if resume {
        // Refuse a corrupt or incompatible checkpoint here, before any process starts.
        let action_dim = adrl_common::envs::MultiViewEnv::new(&cfg, &[])?.action_dim();
        adrl_learner::checkpoint::validate(&run_dir, &adrl_learner::checkpoint::Compatibility::of(&cfg, action_dim))?;
        if !args.overrides.is_empty() {
            // The processes read the run's config.toml: record the changed values there,
            // only now that the checkpoint is known to fit them.
            std::fs::write(run_dir.join("config.toml"), cfg.to_toml())?;
            println!("[adrl] resuming with {}", args.overrides.join(", "));
        }
    }
    let stale = clean_stale_runs();
    let _lock = RunLock::take(&run_dir, &run_id)?;
    if stale > 0 {
        println!("[adrl] removed {stale} shared-memory files of dead runs");
    }
    // The run's own stale files (a previous supervisor of this id was killed).
    protocol::remove_run_files(&run_id)?;
    if !resume {
        if run_dir.join("checkpoint").exists() {
            bail!(
                "{} already holds a run; resume it with --resume {} or pick another --run-id",
                run_dir.display(),
                run_dir.display()
            );
        }
        std::fs::write(run_dir.join("config.toml"), cfg.to_toml())?;
    }
    let logs = run_dir.join("logs");
    std::fs::create_dir_all(&logs)?;
    println!(
        "[adrl] run {run_id}: {} actors on {}, {} environment steps; folder {}",
        cfg.run.actors,
        cfg.env.task.name(),
        cfg.run.total_steps,
        run_dir.display()
    );

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst)).context("cannot install the Ctrl-C handler")?;
    }
    let out = Arc::new(Mutex::new(()));
    let dir = run_dir.to_string_lossy().to_string();
    let mut learner_args = vec!["learner".to_string(), "--run-dir".into(), dir.clone()];
    if resume {
        learner_args.push("--resume".into());
    }
    let mut learner = spawn("learner", &learner_args, &logs.join("learner.log"), out.clone())?;
    let actor_args =
        |w: usize| vec!["actor".to_string(), "--run-dir".into(), dir.clone(), "--id".into(), w.to_string()];
    // Views in runtime.remote_views run on other hosts, over zenoh: started (and restarted)
    // there, never here.
    let remote = &cfg.runtime.remote_views;
    let mut actors: Vec<Option<Proc>> = (0..cfg.run.actors)
        .map(|w| {
            if remote.contains(&w) {
                return Ok(None);
            }
            spawn(&format!("actor {w}"), &actor_args(w), &logs.join(format!("actor-{w}.log")), out.clone()).map(Some)
        })
        .collect::<Result<_>>()?;
    if let (Some(listen), false) = (&cfg.runtime.listen, remote.is_empty()) {
        // A wildcard bind address is no address to connect to: name the port only.
        let target = match listen.rsplit_once(':') {
            Some((host, port)) if host.ends_with("0.0.0.0") || host.ends_with("[::]") => {
                format!("tcp/<this host>:{port}")
            }
            _ => listen.clone(),
        };
        println!(
            "[adrl] views {remote:?} run elsewhere; on each of their hosts: adrl actor --connect {target} --run-id {run_id} --view W"
        );
    }
    let mut backoff = vec![Duration::from_millis(500); cfg.run.actors];
    let mut restart_at: Vec<Option<Instant>> = vec![None; cfg.run.actors];
    let mut restarts = 0u64;
    let mut learner_restarts: std::collections::VecDeque<Instant> = std::collections::VecDeque::new();

    let learner_status = loop {
        if stop.load(Ordering::SeqCst) {
            println!("[adrl] Ctrl-C: stopping the learner (it writes a final checkpoint), then the actors");
            signal(&learner, libc::SIGINT);
            break wait_for(&mut learner, Duration::from_secs(60));
        }
        if let Ok(Some(status)) = learner.child.try_wait() {
            // Restart a learner that was killed (no exit code), never one that exited with an
            // error: that error (bad config, corrupt checkpoint) would only repeat.
            let killed = status.code().is_none();
            learner_restarts.retain(|t| t.elapsed() < LEARNER_RESTART_WINDOW);
            if !killed || learner_restarts.len() >= MAX_LEARNER_RESTARTS {
                if killed {
                    println!(
                        "[adrl] the learner was killed {} times within {} s: it is crash-looping, not restarted again (see logs/learner.log)",
                        MAX_LEARNER_RESTARTS + 1,
                        LEARNER_RESTART_WINDOW.as_secs()
                    );
                }
                break Some(status);
            }
            // The actors keep running and say hello to the new learner; it resumes from the
            // last checkpoint (at most runtime.checkpoint_every_ticks of training lost), or,
            // killed before its first one, starts over (less than that interval lost).
            learner_restarts.push_back(Instant::now());
            adrl_learner::checkpoint::recover_interrupted_swap(&run_dir);
            let can_resume = run_dir.join("checkpoint/COMPLETE").exists();
            let from = if can_resume { "from the last checkpoint" } else { "from the start (no checkpoint yet)" };
            println!(
                "[adrl] the learner was {}; restarting it {from} ({} of {MAX_LEARNER_RESTARTS} restarts allowed within {} s)",
                describe(&status),
                learner_restarts.len(),
                LEARNER_RESTART_WINDOW.as_secs()
            );
            let mut args = vec!["learner".to_string(), "--run-dir".into(), dir.clone()];
            if can_resume {
                args.push("--resume".into());
            }
            learner = spawn("learner", &args, &logs.join("learner.log"), out.clone())?;
        }
        for w in 0..actors.len() {
            if let Some(p) = &mut actors[w]
                && let Ok(Some(status)) = p.child.try_wait()
            {
                let up = p.started.elapsed();
                // Told to stop: nothing to restart for. (An actor that gave up on a silent
                // learner is restarted like a crashed one: the learner is alive, or it would
                // have been noticed above.)
                if status.code() == Some(0) {
                    println!("[adrl] {} exited ({status})", p.name);
                    actors[w] = None;
                    continue;
                }
                if up > Duration::from_secs(30) {
                    backoff[w] = Duration::from_millis(500);
                }
                println!(
                    "[adrl] {} exited ({status}) after {:.1} s; restarting in {:.1} s",
                    p.name,
                    up.as_secs_f64(),
                    backoff[w].as_secs_f64()
                );
                restart_at[w] = Some(Instant::now() + backoff[w]);
                backoff[w] = (backoff[w] * 2).min(Duration::from_secs(10));
                actors[w] = None;
            }
            if actors[w].is_none() && restart_at[w].is_some_and(|t| Instant::now() >= t) {
                restart_at[w] = None;
                restarts += 1;
                actors[w] = Some(spawn(
                    &format!("actor {w}"),
                    &actor_args(w),
                    &logs.join(format!("actor-{w}.log")),
                    out.clone(),
                )?);
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    // The learner has told the actors to shut down; give them a moment, then insist.
    for p in actors.iter_mut().flatten() {
        if wait_for(p, Duration::from_secs(5)).is_none() {
            signal(p, libc::SIGINT);
            if wait_for(p, Duration::from_secs(3)).is_none() {
                let _ = p.child.kill();
                let _ = p.child.wait();
            }
        }
    }
    if learner_status.is_none() {
        println!("[adrl] the learner did not stop within 60 s; killing it");
        let _ = learner.child.kill();
        let _ = learner.child.wait();
    }
    let removed = protocol::remove_run_files(&run_id)?;
    let left = protocol::shm_files_of_run(&run_id);
    if !left.is_empty() {
        println!("[adrl] warning: shared-memory files left: {left:?}");
    }
    let stopped = stop.load(Ordering::SeqCst);
    // A Ctrl-C that came before the learner installed its handler ends it by the signal:
    // nothing was trained yet, so that is a clean stop too.
    let (code, how) = match learner_status {
        Some(s) if stopped && s.signal() == Some(libc::SIGINT) => (0, "learner exit 0".to_string()),
        // A learner killed by a signal ends the run the shell's way: 128 + the signal.
        Some(s) => (s.code().unwrap_or(128 + s.signal().unwrap_or(0)), format!("learner {}", describe(&s))),
        None => (1, "learner did not stop".to_string()),
    };
    match crate::plot::plot_run(&run_dir, &run_dir.join("plots")) {
        Ok(files) => {
            println!("[adrl] plots: {}", files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>().join(", "))
        }
        Err(e) => println!("[adrl] no plots ({e:#})"),
    }
    println!(
        "[adrl] {} ({how}, {restarts} actor restarts, {removed} iceoryx2 files cleaned); results in {}",
        if stopped {
            "stopped"
        } else if code == 0 {
            "done"
        } else {
            "failed"
        },
        run_dir.display()
    );
    if stopped && code == 0 {
        println!("[adrl] resume with: adrl train --resume {}", run_dir.display());
    }
    Ok(code)
}

/// "YYYYMMDD-HHMMSS" in UTC, without a date crate.
fn utc_stamp() -> String {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Civil-from-days (H. Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + if m <= 2 { 1 } else { 0 };
    format!("{y:04}{m:02}{d:02}-{:02}{:02}{:02}", rem / 3600, rem % 3600 / 60, rem % 60)
}
