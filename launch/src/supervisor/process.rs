//! The supervisor's processes: the run lock, starting a child with its log streamed, its
//! signals and exits.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use adrl_common::protocol::{self, IOX_ROOT};
use anyhow::{Context, Result, bail};

/// The run is ours while this file holds our pid; a second `train` with the same id refuses.
pub struct RunLock {
    path: PathBuf,
    registry: PathBuf,
}

fn pid_alive(pid: i32) -> bool {
    // SAFETY: signal 0 only checks that the process exists.
    pid > 0 && unsafe { libc::kill(pid, 0) } == 0
}

impl RunLock {
    pub fn take(run_dir: &Path, run_id: &str) -> Result<RunLock> {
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
pub fn describe(status: &ExitStatus) -> String {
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

pub struct Proc {
    pub name: String,
    pub child: Child,
    pub started: Instant,
}

pub fn spawn(name: &str, args: &[String], log: &Path, out: Arc<Mutex<()>>) -> Result<Proc> {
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

pub fn signal(p: &Proc, sig: i32) {
    // SAFETY: sending a signal to our own child's pid.
    unsafe {
        libc::kill(p.child.id() as i32, sig);
    }
}

pub fn wait_for(p: &mut Proc, timeout: Duration) -> Option<ExitStatus> {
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
