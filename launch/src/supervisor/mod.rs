//! `adrl train`: the supervisor. Starts one learner and N actors as child processes,
//! streams their logs with a prefix (and into the run folder), restarts an actor that dies
//! (with a back-off), stops everything on Ctrl-C, and leaves no shared memory behind.

mod process;
mod restart;

use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::ExitStatus;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use adrl_common::config::Config;
use adrl_common::protocol;
use anyhow::{Context, Result, bail};

pub use process::clean_stale_runs;
use process::{Proc, RunLock, describe, signal, spawn, wait_for};
use restart::{ActorRestart, LEARNER_RESTART_WINDOW, LearnerRestarts, LearnerVerdict, MAX_LEARNER_RESTARTS};

/// Exit code of an actor that stopped because the learner went silent.
pub const EXIT_LEARNER_SILENT: i32 = 3;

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
        let cfg =
            Config::load_run(dir)?.with_overrides(&args.overrides, &format!("{} with --set", cfg_path.display()))?;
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

/// Run a whole training: returns the process exit code.
pub fn train(args: TrainArgs) -> Result<i32> {
    let (cfg, run_id, run_dir) = prepare_run(&args)?;
    let resume = args.resume.is_some();
    preflight(&cfg, &run_dir, resume, &args.overrides)?;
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
    let mut procs = Processes::start(&cfg, &run_dir, resume)?;
    print_remote_hint(&cfg, &run_id);
    let learner_status = procs.supervise(&stop)?;
    procs.stop_actors();
    if learner_status.is_none() {
        println!("[adrl] the learner did not stop within 60 s; killing it");
        let _ = procs.learner.child.kill();
        let _ = procs.learner.child.wait();
    }
    finish(learner_status, stop.load(Ordering::SeqCst), procs.restarts, &run_id, &run_dir)
}

/// Refusals before anything is written or started.
fn preflight(cfg: &Config, run_dir: &Path, resume: bool, overrides: &[String]) -> Result<()> {
    // A port the network reaches admits only authenticated actors (or says it is meant to
    // be open).
    if let Some(endpoint) = &cfg.runtime.listen {
        protocol::remote::Admission::of(&cfg.runtime)?.check(endpoint)?;
    }
    // A device this build or machine does not have (net.device = "cuda").
    adrl_learner::device::device_of(cfg)?;
    if resume {
        // Refuse a corrupt or incompatible checkpoint here, before any process starts.
        let action_dim = adrl_common::envs::MultiViewEnv::new(cfg, &[])?.action_dim();
        adrl_learner::checkpoint::validate(run_dir, &adrl_learner::checkpoint::Compatibility::of(cfg, action_dim))?;
        if !overrides.is_empty() {
            // The processes read the run's config.toml: record the changed values there,
            // only now that the checkpoint is known to fit them.
            std::fs::write(run_dir.join("config.toml"), cfg.to_toml())?;
            println!("[adrl] resuming with {}", overrides.join(", "));
        }
    }
    Ok(())
}

/// Views in runtime.remote_views run on other hosts, over zenoh: started (and restarted)
/// there, never here. Say how.
fn print_remote_hint(cfg: &Config, run_id: &str) {
    let remote = &cfg.runtime.remote_views;
    let (Some(listen), false) = (&cfg.runtime.listen, remote.is_empty()) else { return };
    // A wildcard bind address is no address to connect to: name the port only.
    let target = match listen.rsplit_once(':') {
        Some((host, port)) if host.ends_with("0.0.0.0") || host.ends_with("[::]") => format!("tcp/<this host>:{port}"),
        _ => listen.clone(),
    };
    println!(
        "[adrl] views {remote:?} run elsewhere; on each of their hosts: adrl actor --connect {target} --run-id {run_id} --view W"
    );
}

/// The learner and the local actors, with what is needed to start them again.
struct Processes {
    run_dir: PathBuf,
    logs: PathBuf,
    /// Serialises the children's streamed lines on our stdout.
    out: Arc<Mutex<()>>,
    learner: Proc,
    /// None: a remote view, an actor told to stop, or one waiting for its restart.
    actors: Vec<Option<Proc>>,
    actor_restarts: Vec<ActorRestart>,
    learner_restarts: LearnerRestarts,
    /// Actor restarts so far.
    restarts: u64,
}

impl Processes {
    fn start(cfg: &Config, run_dir: &Path, resume: bool) -> Result<Processes> {
        let logs = run_dir.join("logs");
        std::fs::create_dir_all(&logs)?;
        let n = cfg.run.actors;
        let out = Arc::new(Mutex::new(()));
        let learner = spawn_learner(run_dir, &logs, &out, resume)?;
        let mut p = Processes {
            run_dir: run_dir.to_path_buf(),
            logs,
            out,
            learner,
            actors: (0..n).map(|_| None).collect(),
            actor_restarts: vec![ActorRestart::default(); n],
            learner_restarts: LearnerRestarts::default(),
            restarts: 0,
        };
        for w in (0..n).filter(|w| !cfg.runtime.remote_views.contains(w)) {
            p.actors[w] = Some(p.spawn_actor(w)?);
        }
        Ok(p)
    }

    fn spawn_actor(&self, w: usize) -> Result<Proc> {
        let args = ["actor", "--run-dir", &self.run_dir.to_string_lossy(), "--id", &w.to_string()].map(String::from);
        spawn(&format!("actor {w}"), &args, &self.logs.join(format!("actor-{w}.log")), self.out.clone())
    }

    /// Watch the processes until the learner ends or Ctrl-C is pressed: the learner's last
    /// status (None: it did not stop within 60 s of the Ctrl-C).
    fn supervise(&mut self, stop: &AtomicBool) -> Result<Option<ExitStatus>> {
        loop {
            if stop.load(Ordering::SeqCst) {
                println!("[adrl] Ctrl-C: stopping the learner (it writes a final checkpoint), then the actors");
                signal(&self.learner, libc::SIGINT);
                return Ok(wait_for(&mut self.learner, Duration::from_secs(60)));
            }
            if let Ok(Some(status)) = self.learner.child.try_wait()
                && self.learner_ended(status)?
            {
                return Ok(Some(status));
            }
            self.tend_actors()?;
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// A learner that ended: restarted if it was killed and is not crash-looping; true if
    /// the run ends with it.
    fn learner_ended(&mut self, status: ExitStatus) -> Result<bool> {
        let n = match self.learner_restarts.decide(status.code().is_none(), Instant::now()) {
            LearnerVerdict::Ended => return Ok(true),
            LearnerVerdict::CrashLooping => {
                println!(
                    "[adrl] the learner was killed {} times within {} s: it is crash-looping, not restarted again (see logs/learner.log)",
                    MAX_LEARNER_RESTARTS + 1,
                    LEARNER_RESTART_WINDOW.as_secs()
                );
                return Ok(true);
            }
            LearnerVerdict::Restart { n } => n,
        };
        // The actors keep running and say hello to the new learner; it resumes from the
        // last checkpoint (at most runtime.checkpoint_every_ticks of training lost), or,
        // killed before its first one, starts over (less than that interval lost).
        adrl_learner::checkpoint::recover_interrupted_swap(&self.run_dir);
        let can_resume = self.run_dir.join("checkpoint/COMPLETE").exists();
        let from = if can_resume { "from the last checkpoint" } else { "from the start (no checkpoint yet)" };
        println!(
            "[adrl] the learner was {}; restarting it {from} ({n} of {MAX_LEARNER_RESTARTS} restarts allowed within {} s)",
            describe(&status),
            LEARNER_RESTART_WINDOW.as_secs()
        );
        self.learner = spawn_learner(&self.run_dir, &self.logs, &self.out, can_resume)?;
        Ok(false)
    }

    /// Note the actors that exited and start those whose back-off is over.
    fn tend_actors(&mut self) -> Result<()> {
        for w in 0..self.actors.len() {
            if let Some(p) = &mut self.actors[w]
                && let Ok(Some(status)) = p.child.try_wait()
            {
                let up = p.started.elapsed();
                match self.actor_restarts[w].exited(status.code(), up, Instant::now()) {
                    None => println!("[adrl] {} exited ({status})", p.name),
                    Some(wait) => println!(
                        "[adrl] {} exited ({status}) after {:.1} s; restarting in {:.1} s",
                        p.name,
                        up.as_secs_f64(),
                        wait.as_secs_f64()
                    ),
                }
                self.actors[w] = None;
            }
            if self.actors[w].is_none() && self.actor_restarts[w].take_due(Instant::now()) {
                self.restarts += 1;
                self.actors[w] = Some(self.spawn_actor(w)?);
            }
        }
        Ok(())
    }

    /// The learner has told the actors to shut down; give them a moment, then insist.
    fn stop_actors(&mut self) {
        for p in self.actors.iter_mut().flatten() {
            if wait_for(p, Duration::from_secs(5)).is_none() {
                signal(p, libc::SIGINT);
                if wait_for(p, Duration::from_secs(3)).is_none() {
                    let _ = p.child.kill();
                    let _ = p.child.wait();
                }
            }
        }
    }
}

fn spawn_learner(run_dir: &Path, logs: &Path, out: &Arc<Mutex<()>>, resume: bool) -> Result<Proc> {
    let mut args = vec!["learner".to_string(), "--run-dir".into(), run_dir.to_string_lossy().to_string()];
    if resume {
        args.push("--resume".into());
    }
    spawn("learner", &args, &logs.join("learner.log"), out.clone())
}

/// Clean up, plot, say how the run ended: its exit code.
fn finish(
    learner_status: Option<ExitStatus>,
    stopped: bool,
    restarts: u64,
    run_id: &str,
    run_dir: &Path,
) -> Result<i32> {
    let removed = protocol::remove_run_files(run_id)?;
    let left = protocol::shm_files_of_run(run_id);
    if !left.is_empty() {
        println!("[adrl] warning: shared-memory files left: {left:?}");
    }
    // A Ctrl-C that came before the learner installed its handler ends it by the signal:
    // nothing was trained yet, so that is a clean stop too.
    let (code, how) = match learner_status {
        Some(s) if stopped && s.signal() == Some(libc::SIGINT) => (0, "learner exit 0".to_string()),
        // A learner killed by a signal ends the run the shell's way: 128 + the signal.
        Some(s) => (s.code().unwrap_or(128 + s.signal().unwrap_or(0)), format!("learner {}", describe(&s))),
        None => (1, "learner did not stop".to_string()),
    };
    match crate::plot::plot_run(run_dir, &run_dir.join("plots")) {
        Ok(files) => {
            println!("[adrl] plots: {}", files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>().join(", "))
        }
        Err(e) => println!("[adrl] no plots ({e:#})"),
    }
    let verdict = if stopped {
        "stopped"
    } else if code == 0 {
        "done"
    } else {
        "failed"
    };
    println!(
        "[adrl] {verdict} ({how}, {restarts} actor restarts, {removed} iceoryx2 files cleaned); results in {}",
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
