//! Helpers of the multi-process system tests: find the `adrl` binary, run trainings in
//! throw-away folders, read what they wrote.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};

use adrl_common::protocol;

/// The `adrl` binary next to the test executable (target/<profile>/deps/..).
pub fn adrl_bin() -> PathBuf {
    let exe = std::env::current_exe().expect("test exe");
    let dir = exe.parent().and_then(|d| d.parent()).expect("target dir");
    let bin = dir.join("adrl");
    assert!(
        bin.exists(),
        "{} is missing: build it first (launch/test.sh does: cargo build --release -p adrl)",
        bin.display()
    );
    bin
}

/// A fresh output folder under the target dir, removed first if a previous test left it.
pub fn scratch(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test exe");
    let dir = exe.parent().and_then(|d| d.parent()).expect("target dir").join("system-tests").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The small-but-complete config the system tests train with.
pub fn tiny_overrides(out: &Path) -> Vec<String> {
    [
        format!("run.out_dir=\"{}\"", out.display()),
        "env.frame_size=24".into(),
        "env.max_episode_steps=25".into(),
        "net.conv_filters=8".into(),
        "net.bottleneck=16".into(),
        "net.fc=[32, 32]".into(),
        "ddpg.replay_capacity=2000".into(),
        "ddpg.warmup=32".into(),
        "ddpg.batch_size=16".into(),
        "ddpg.updates_per_tick=0.5".into(),
        "adrl.iterations=2".into(),
        "runtime.param_every_updates=5".into(),
        "run.log_every=50".into(),
        "run.total_steps=600".into(),
    ]
    .into()
}

pub fn train_command(actors: usize, run_id: &str, overrides: &[String]) -> Command {
    let mut c = Command::new(adrl_bin());
    c.args(["train", "--actors", &actors.to_string(), "--run-id", run_id]);
    for o in overrides {
        c.args(["--set", o]);
    }
    c.stdin(Stdio::null());
    c
}

pub fn run_to_end(mut c: Command) -> Output {
    let out = c.output().expect("adrl runs");
    if !out.status.success() {
        eprintln!(
            "stdout:\n{}\nstderr:\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    out
}

pub fn summary(run_dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(run_dir.join("summary.json")).expect("summary.json");
    serde_json::from_str(&text).expect("summary parses")
}

pub fn shm_left(run_id: &str) -> Vec<String> {
    protocol::shm_files_of_run(run_id)
}

/// Spawn with piped output (read by `LiveRun`).
fn spawn_piped(mut c: Command) -> Child {
    c.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("adrl starts")
}

pub fn sigint(pid: u32) {
    let _ = Command::new("kill").args(["-INT", &pid.to_string()]).status();
}

pub fn sigkill(pid: u32) {
    let _ = Command::new("kill").args(["-KILL", &pid.to_string()]).status();
}

/// A running `adrl train` whose output lines are collected in the background.
pub struct LiveRun {
    pub child: Child,
    lines: std::sync::Arc<std::sync::Mutex<Vec<String>>>,
}

impl LiveRun {
    pub fn start(c: Command) -> LiveRun {
        let mut child = spawn_piped(c);
        let lines = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        for stream in [
            child.stdout.take().map(|s| Box::new(s) as Box<dyn std::io::Read + Send>),
            child.stderr.take().map(|s| Box::new(s) as Box<dyn std::io::Read + Send>),
        ]
        .into_iter()
        .flatten()
        {
            let lines = lines.clone();
            std::thread::spawn(move || {
                use std::io::BufRead;
                for l in std::io::BufReader::new(stream).lines().map_while(Result::ok) {
                    lines.lock().unwrap().push(l);
                }
            });
        }
        LiveRun { child, lines }
    }

    /// The first line (from line index `from` on) containing `needle`, waiting up to `timeout`.
    pub fn wait_for(&self, needle: &str, from: usize, timeout: std::time::Duration) -> Option<(usize, String)> {
        let t0 = std::time::Instant::now();
        while t0.elapsed() < timeout {
            {
                let lines = self.lines.lock().unwrap();
                if let Some((i, l)) = lines.iter().enumerate().skip(from).find(|(_, l)| l.contains(needle)) {
                    return Some((i, l.clone()));
                }
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        None
    }

    /// Like `wait_for`, for the first line containing any of `needles`.
    pub fn wait_for_any(&self, needles: &[&str], from: usize, timeout: std::time::Duration) -> Option<(usize, String)> {
        let t0 = std::time::Instant::now();
        while t0.elapsed() < timeout {
            {
                let lines = self.lines.lock().unwrap();
                if let Some((i, l)) =
                    lines.iter().enumerate().skip(from).find(|(_, l)| needles.iter().any(|n| l.contains(n)))
                {
                    return Some((i, l.clone()));
                }
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        None
    }

    pub fn len(&self) -> usize {
        self.lines.lock().unwrap().len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn text(&self) -> String {
        self.lines.lock().unwrap().join("\n")
    }

    /// Pid of actor `w`'s first incarnation from line `from` on, from its "up (pid N" line.
    pub fn actor_pid(&self, w: usize, from: usize, timeout: std::time::Duration) -> Option<(usize, u32)> {
        let (i, l) = self.wait_for(&format!("actor {w}: up (pid "), from, timeout)?;
        Some((i, pid_of_up_line(&l)?))
    }

    /// Pid of actor `w`'s newest incarnation so far (its last "up (pid N" line).
    pub fn actor_pid_newest(&self, w: usize) -> Option<(usize, u32)> {
        let needle = format!("actor {w}: up (pid ");
        let lines = self.lines.lock().unwrap();
        let (i, l) = lines.iter().enumerate().rev().find(|(_, l)| l.contains(&needle))?;
        Some((i, pid_of_up_line(l)?))
    }

    /// Wait up to `timeout` for the process to exit by itself (None: it still ran, and was
    /// killed), with everything it printed.
    pub fn wait_exit(mut self, timeout: std::time::Duration) -> (Option<std::process::ExitStatus>, String) {
        let t0 = std::time::Instant::now();
        while t0.elapsed() < timeout {
            if let Ok(Some(status)) = self.child.try_wait() {
                std::thread::sleep(std::time::Duration::from_millis(100));
                return (Some(status), self.text());
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
        (None, self.text())
    }

    /// Ctrl-C, then wait for the supervisor to exit.
    pub fn stop(mut self) -> (std::process::ExitStatus, String) {
        sigint(self.child.id());
        let status = self.child.wait().unwrap();
        std::thread::sleep(std::time::Duration::from_millis(100));
        (status, self.text())
    }
}

fn pid_of_up_line(l: &str) -> Option<u32> {
    l.split("(pid ").nth(1)?.split(',').next()?.trim().parse().ok()
}

/// Every markdown table of `md` renders: a heading or a paragraph before it, then a header
/// row, a delimiter row (`|---|...`) and at least one row, every row with the header's
/// number of cells. Returns the number of tables.
pub fn check_markdown_tables(md: &str) -> usize {
    let lines: Vec<&str> = md.lines().collect();
    let cells = |l: &str| l.trim().trim_matches('|').split('|').count();
    let mut tables = 0;
    let mut i = 0;
    while i < lines.len() {
        if !lines[i].trim_start().starts_with('|') {
            i += 1;
            continue;
        }
        let start = i;
        while i < lines.len() && lines[i].trim_start().starts_with('|') {
            i += 1;
        }
        let table = &lines[start..i];
        let before = lines[..start].iter().rev().find(|l| !l.trim().is_empty());
        assert!(
            before.is_some_and(|l| !l.trim_start().starts_with('|')),
            "a table without a heading or text before it at line {}",
            start + 1
        );
        assert!(
            start == 0 || lines[start - 1].trim().is_empty(),
            "no blank line before the table at line {}",
            start + 1
        );
        assert!(table.len() >= 3, "table at line {} has no rows:\n{}", start + 1, table.join("\n"));
        let delim = table[1].trim().trim_matches('|');
        assert!(
            delim.split('|').all(|c| {
                let c = c.trim();
                !c.is_empty() && c.chars().all(|ch| ch == '-' || ch == ':')
            }),
            "the second line of the table at line {} is not a delimiter: {}",
            start + 1,
            table[1]
        );
        let n = cells(table[0]);
        for (k, row) in table.iter().enumerate() {
            assert_eq!(cells(row), n, "row {k} of the table at line {} has another number of cells: {row}", start + 1);
        }
        tables += 1;
    }
    tables
}
