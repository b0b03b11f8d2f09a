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
        "adrl.episodes_per_iteration=4".into(),
        "runtime.param_every_updates=5".into(),
        "run.log_every=50".into(),
        "run.total_steps=100000".into(),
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

/// Spawn with piped stdout so a test can wait for a line.
pub fn spawn_piped(mut c: Command) -> Child {
    c.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().expect("adrl starts")
}

/// Read lines from a child's stdout until one contains `needle` (or the stream ends).
pub fn wait_for_line(lines: &mut impl Iterator<Item = String>, needle: &str, seen: &mut Vec<String>) -> bool {
    for l in lines.by_ref() {
        let hit = l.contains(needle);
        seen.push(l);
        if hit {
            return true;
        }
    }
    false
}

pub fn sigint(pid: u32) {
    let _ = Command::new("kill").args(["-INT", &pid.to_string()]).status();
}

pub fn sigkill(pid: u32) {
    let _ = Command::new("kill").args(["-KILL", &pid.to_string()]).status();
}
