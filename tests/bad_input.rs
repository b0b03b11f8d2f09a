//! Bad input: every case is a one-line error naming the problem and the fix, a non-zero
//! exit, and nothing written over.

use std::process::Command;

use adrl_common::protocol::{self, PROTOCOL_VERSION, RunChannels, StepHeader};
use adrl_system_tests::*;

/// Run `adrl` with `args`; expect failure with a single stderr line containing `needle`.
fn fails_with(args: &[&str], needle: &str) -> String {
    let o = Command::new(adrl_bin()).args(args).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr).trim().to_string();
    assert!(!o.status.success(), "{args:?} should fail");
    assert!(err.contains(needle), "{args:?}: expected '{needle}' in: {err}");
    assert_eq!(err.lines().count(), 1, "{args:?}: not one line: {err}");
    assert!(!err.contains("panicked") && !err.contains("backtrace"), "{err}");
    err
}

#[test]
fn config_errors_are_one_line_and_create_no_run() {
    let out = scratch("bad-config");
    let file = out.join("typo.toml");
    std::fs::write(&file, "[ddpg]\nbatch_sise = 3\n").unwrap();
    let set_out = format!("run.out_dir=\"{}\"", out.display());
    fails_with(&["train", "--config", file.to_str().unwrap()], "batch_sise");
    fails_with(&["train", "--config", "/nonexistent/adrl.toml"], "cannot read config file");
    for (set, needle) in [
        ("ddpg.actor_lr=-0.001", "ddpg.actor_lr"),
        ("ddpg.actor_lr=\"fast\"", "actor_lr"),
        ("env.frame_size=0", "env.frame_size"),
        ("env.task=\"cartpole\"", "cartpole"),
        ("net.device=\"tpu\"", "net.device"),
        ("nonsense", "section.key=value"),
        // Zero, negative and non-finite deadlines, intervals, rates and sizes.
        ("runtime.actor_deadline_ms=0", "runtime.actor_deadline_ms"),
        ("runtime.learner_deadline_ms=0", "runtime.learner_deadline_ms"),
        ("runtime.param_every_updates=0", "runtime.param_every_updates"),
        ("run.total_steps=0", "run.total_steps"),
        ("ddpg.updates_per_tick=-0.5", "ddpg.updates_per_tick"),
        ("ddpg.critic_lr=nan", "ddpg.critic_lr"),
        ("ddpg.tau=inf", "ddpg.tau"),
        ("adrl.stage_ratio_last=0.0", "adrl.stage_ratio_last"),
        ("env.env_noise_var=-0.01", "env.env_noise_var"),
        ("eval.during_training_episodes=0", "eval.during_training_episodes"),
    ] {
        fails_with(&["train", "--set", &set_out, "--set", set], needle);
    }
    // A port other hosts can reach, with nothing to authenticate the actors.
    let open = ["train", "--set", &set_out, "--actors", "2", "--set", "runtime.listen=\"tcp/0.0.0.0:7447\""];
    let mut args = open.to_vec();
    args.extend(["--set", "runtime.remote_views=[1]"]);
    fails_with(&args, "runtime.insecure = true");
    fails_with(&["train", "--set", &set_out, "--actors", "0"], "run.actors");
    fails_with(&["train", "--set", &set_out, "--actors", "5"], "only 4 cameras");
    fails_with(&["train", "--resume", out.to_str().unwrap()], "not a run folder");
    let entries: Vec<_> = std::fs::read_dir(&out).unwrap().flatten().map(|e| e.file_name()).collect();
    assert_eq!(entries.len(), 1, "a failed start wrote something: {entries:?}");
}

#[test]
fn eval_report_and_experiment_refuse_bad_input_in_one_line() {
    let out = scratch("bad-eval");
    let dir = out.to_str().unwrap();
    fails_with(&["eval", dir], "not a run folder");
    fails_with(&["report", dir, "--out", dir], "no run folders");
    let file = out.join("exp.toml");
    std::fs::write(&file, "name = \"x\"\nout_dir = \"y\"\ntasks = [\"hopper-stairs\"]\nseeds = [1]\nmethod = []\n")
        .unwrap();
    fails_with(&["experiment", file.to_str().unwrap()], "unknown field `method`");
    std::fs::write(
        &file,
        "name = \"x\"\nout_dir = \"y\"\ntasks = [\"hopper-stairs\"]\nseeds = [1]\n[[methods]]\nalgo = \"ddpg\"\nactors = 4\n[[scenarios]]\nenv_noise_var = 0.01\n",
    )
    .unwrap();
    fails_with(&["experiment", file.to_str().unwrap(), "--dry-run"], "set run.actors = 1");
    fails_with(&["experiment", "/nonexistent.toml"], "cannot read experiment file");
    // A file kept as the record of an archive it can no longer make trains nothing.
    std::fs::write(&file, "name = \"x\"\nout_dir = \"y\"\ntasks = [\"hopper-stairs\"]\nseeds = [1]\nsuperseded = \"the noise streams changed\"\n[[methods]]\nalgo = \"ddpg\"\n[[scenarios]]\nenv_noise_var = 0.01\n").unwrap();
    fails_with(&["experiment", file.to_str().unwrap()], "is superseded (the noise streams changed)");
    assert!(!out.join("y").exists(), "a superseded experiment made a run folder");
}

#[test]
fn output_into_a_closed_pipe_ends_quietly() {
    // `adrl experiment F --dry-run | head -1`: the reader leaves after one line.
    let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/experiments/table1-keypoints.toml");
    let o = Command::new("sh")
        .arg("-c")
        .arg(format!("'{}' experiment '{}' --dry-run | head -1", adrl_bin().display(), file.display()))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(String::from_utf8_lossy(&o.stdout).starts_with("[experiment] table1-keypoints"));
    assert!(!err.contains("panicked") && !err.contains("Broken pipe"), "{err}");
}

/// A finished short run to corrupt.
fn short_run(name: &str) -> std::path::PathBuf {
    let out = scratch(name);
    let mut ov = tiny_overrides(&out);
    ov.push("run.total_steps=40".into());
    assert!(run_to_end(train_command(1, name, &ov)).status.success());
    out.join(name)
}

#[test]
fn a_corrupt_or_truncated_or_incompatible_checkpoint_is_refused_and_kept() {
    let run = short_run("bad-checkpoint");
    let tensors = run.join("checkpoint/tensors.ot");
    let original = std::fs::read(&tensors).unwrap();
    let config_before = std::fs::read(run.join("config.toml")).unwrap();
    let dir = run.to_str().unwrap();
    fails_with(&["eval", dir, "--track", "2", "--episodes", "1"], "only car-track has tracks");
    // 40 steps: no in-training evaluation, so no best policy to evaluate.
    fails_with(&["eval", dir, "--best"], "has no best policy");
    fails_with(&["train", "--resume", dir, "--set", "net.fc=[16]"], "incompatible config");
    assert_eq!(std::fs::read(run.join("config.toml")).unwrap(), config_before, "config.toml was overwritten");
    std::fs::write(&tensors, &original[..original.len() / 2]).unwrap();
    fails_with(&["train", "--resume", dir], "is corrupt");
    std::fs::write(&tensors, b"not a tensor file at all").unwrap();
    fails_with(&["train", "--resume", dir], "is corrupt");
    assert_eq!(std::fs::read(&tensors).unwrap(), b"not a tensor file at all", "the checkpoint was written over");
    std::fs::write(run.join("checkpoint/state.json"), b"{ truncated").unwrap();
    std::fs::write(&tensors, &original).unwrap();
    fails_with(&["train", "--resume", dir], "state.json");
    std::fs::remove_file(run.join("checkpoint/COMPLETE")).unwrap();
    fails_with(&["train", "--resume", dir], "no complete checkpoint");
}

#[test]
fn foreign_messages_on_the_runs_services_are_rejected_and_counted() {
    let out = scratch("foreign");
    let run_id = "systest-foreign";
    let run = LiveRun::start(train_command(2, run_id, &tiny_overrides(&out)));
    run.wait_for("(tick 50)", 0, std::time::Duration::from_secs(60)).expect("progress");
    // A foreign process publishes on the run's steps service.
    let chans = RunChannels::new(run_id).unwrap();
    let node = chans.node("intruder").unwrap();
    let publisher = chans.steps_publisher(&node, 4096).unwrap();
    let notifier = chans.event(&node, "steps").unwrap().notifier_builder().create().unwrap();
    let good = StepHeader { version: PROTOCOL_VERSION, actor_id: 0, action_dim: 3, ..Default::default() };
    for _ in 0..10 {
        let _ = protocol::send_step(&publisher, StepHeader { version: 99, ..good }, &[0; 16], &[]);
        let _ = protocol::send_step(&publisher, StepHeader { actor_id: 7, ..good }, &[0; 16], &[]);
        // frame_len says 16, the learner expects 24*24*3: wrong size.
        let _ = protocol::send_step(&publisher, good, &[0; 16], &[1.0]);
        let _ = notifier.notify();
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    run.wait_for("rejected", 0, std::time::Duration::from_secs(30)).expect("rejections logged");
    drop((publisher, notifier, node));
    let run_dir = out.join(run_id);
    let (status, text) = run.stop();
    assert!(status.success(), "{text}");
    let s = summary(&run_dir);
    for k in ["wrong_version", "unknown_actor", "wrong_size"] {
        assert!(s["rejected"][k].as_u64().unwrap() >= 1, "{k} not counted: {}", s["rejected"]);
    }
    for a in s["actors"].as_array().unwrap() {
        assert_eq!(a["stored"], a["received"], "{a}");
        assert_eq!(a["missed"], 0, "the real actors suffered: {a}");
    }
}
