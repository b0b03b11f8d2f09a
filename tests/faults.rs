//! Fault injection with real processes: dead, hung and restarted actors, a killed learner.
//! Each test asserts what was kept, not only that the processes live on.

use std::time::Duration;

use adrl_system_tests::*;

const MINUTE: Duration = Duration::from_secs(60);

fn overrides(out: &std::path::Path, extra: &[&str]) -> Vec<String> {
    let mut o = tiny_overrides(out);
    o.push("runtime.actor_deadline_ms=1500".into());
    o.push("adrl.iterations=50".into());
    o.push("run.total_steps=100000".into());
    // Long enough global stages from the first iteration on (the default ratio gives the
    // workers' stage 40 of every 41 steps there).
    o.push("adrl.stage_ratio_first=1.0".into());
    o.push("run.log_every=10".into());
    o.extend(extra.iter().map(|s| s.to_string()));
    o
}

/// Every step received from any actor was stored, and no live actor missed a tick that it
/// answered: what was received is never lost.
fn assert_nothing_received_was_lost(s: &serde_json::Value) {
    for (w, a) in s["actors"].as_array().unwrap().iter().enumerate() {
        assert_eq!(a["stored"], a["received"], "actor {w}: a received step was not stored: {a}");
        // A restarted actor or learner never continues an episode its replay did not start.
        assert_eq!(a["episode_breaks"], 0, "actor {w}: a stored step joined two episodes: {a}");
    }
}

/// The pid of the run's learner: the supervisor's child running `adrl learner`.
fn learner_pid(run_dir: &std::path::Path) -> u32 {
    let pgrep = std::process::Command::new("pgrep")
        .args(["-f", &format!("learner --run-dir {}", run_dir.display())])
        .output()
        .unwrap();
    String::from_utf8_lossy(&pgrep.stdout).lines().next().expect("learner pid").trim().parse().unwrap()
}

fn kill_one_actor(stage_line: &str, run_id: &str) {
    let out = scratch(run_id);
    let run = LiveRun::start(train_command(4, run_id, &overrides(&out, &[])));
    let (_, pid) = run.actor_pid(2, 0, MINUTE).expect("actor 2 starts");
    let (at, _) = run.wait_for(stage_line, 0, MINUTE).unwrap_or_else(|| panic!("no '{stage_line}':\n{}", run.text()));
    // A progress line ("step N/100000 (tick T) | ...") after the stage began.
    run.wait_for("/100000 (tick", at, MINUTE).expect("progress");
    sigkill(pid);
    // Detected by the deadline, or by the restarted actor's hello if that comes first.
    let (i, died) = run
        .wait_for_any(&["actor 2 silent for", "actor 2 restarted"], at, MINUTE)
        .unwrap_or_else(|| panic!("death not detected:\n{}", run.text()));
    // It joins at its next episode (the next lockstep reset in the global stage).
    let (k, back) =
        run.wait_for("actor 2 rejoined", i, MINUTE).unwrap_or_else(|| panic!("not rejoined:\n{}", run.text()));
    println!("{stage_line}: {died}\n{back}");
    run.wait_for("/100000 (tick", k, MINUTE).expect("progress after rejoin");
    let run_dir = out.join(run_id);
    let (status, text) = run.stop();
    assert!(status.success(), "{text}");
    let s = summary(&run_dir);
    let a2 = &s["actors"][2];
    assert!(a2["deaths"].as_u64().unwrap() >= 1 && a2["joins"].as_u64().unwrap() >= 2, "{a2}");
    let detect = a2["last_detection_s"].as_f64().unwrap();
    assert!(detect > 0.5 && detect < 10.0, "detection took {detect} s");
    let rejoin = a2["last_rejoin_s"].as_f64().unwrap();
    assert!(rejoin >= detect, "rejoined {rejoin} s after the last answer, detected after {detect} s");
    println!("detection {detect:.2} s, rejoin {rejoin:.2} s (both from the last answer before the kill)");
    for w in [0, 1, 3] {
        assert_eq!(s["actors"][w]["deaths"], 0, "actor {w} was taken for dead: {}", s["actors"][w]);
    }
    assert_nothing_received_was_lost(&s);
    assert_eq!(s["lockstep_divergences"], 0);
    assert!(text.contains("actor 2 exited (signal: 9"), "supervisor did not see the kill:\n{text}");
    assert!(shm_left(run_id).is_empty());
}

#[test]
fn sigkill_an_actor_in_the_workers_stage() {
    kill_one_actor("learner: run ", "fault-kill-independent");
}

#[test]
fn sigkill_an_actor_in_the_lockstep_stage() {
    kill_one_actor("global (lockstep) stage", "fault-kill-lockstep");
}

#[test]
fn sigkill_three_of_four_actors_then_all_come_back() {
    let run_id = "fault-kill-three";
    let out = scratch(run_id);
    let run = LiveRun::start(train_command(4, run_id, &overrides(&out, &[])));
    let pids: Vec<u32> = (1..4).map(|w| run.actor_pid(w, 0, MINUTE).expect("actor starts").1).collect();
    let (at, _) = run.wait_for("(tick 20)", 0, MINUTE).expect("progress");
    for p in pids {
        sigkill(p);
    }
    for w in 1..4 {
        run.wait_for_any(&[&format!("actor {w} silent for"), &format!("actor {w} restarted")], at, MINUTE)
            .unwrap_or_else(|| panic!("death of actor {w} not detected:\n{}", run.text()));
    }
    let (i, _) =
        run.wait_for("live 4/4", at + 1, MINUTE).unwrap_or_else(|| panic!("never back to four:\n{}", run.text()));
    run.wait_for("(tick ", i + 1, MINUTE).expect("progress after");
    let run_dir = out.join(run_id);
    let (status, text) = run.stop();
    assert!(status.success(), "{text}");
    let s = summary(&run_dir);
    for w in 1..4 {
        assert!(s["actors"][w]["deaths"].as_u64().unwrap() >= 1, "{}", s["actors"][w]);
    }
    assert_eq!(s["actors"][0]["deaths"], 0);
    assert_eq!(s["actors"][0]["missed"], 0, "the surviving view missed ticks");
    // (A killed actor need not have missed a tick: its answer to the tick in flight may have
    // come before the kill, and its restarted incarnation then joins the next tick.)
    assert_nothing_received_was_lost(&s);
}

#[test]
fn a_hung_actor_is_masked_then_accepted_back() {
    let run_id = "fault-sigstop";
    let out = scratch(run_id);
    let run = LiveRun::start(train_command(2, run_id, &overrides(&out, &[])));
    let (_, pid) = run.actor_pid(1, 0, MINUTE).expect("actor 1 starts");
    let (at, _) = run.wait_for("(tick 20)", 0, MINUTE).expect("progress");
    let _ = std::process::Command::new("kill").args(["-STOP", &pid.to_string()]).status();
    let stopped = std::time::Instant::now();
    let (i, _) =
        run.wait_for("actor 1 silent for", at, MINUTE).unwrap_or_else(|| panic!("hang not detected:\n{}", run.text()));
    let detected = stopped.elapsed().as_secs_f64();
    // Training goes on with one view while the sensor hangs.
    let (k, _) = run.wait_for("live 1/2", i, MINUTE).expect("progress with one view");
    let _ = std::process::Command::new("kill").args(["-CONT", &pid.to_string()]).status();
    let resumed = std::time::Instant::now();
    run.wait_for("actor 1 rejoined", k, MINUTE).unwrap_or_else(|| panic!("never accepted back:\n{}", run.text()));
    println!(
        "SIGSTOP detected after {detected:.2} s; accepted back {:.2} s after SIGCONT",
        resumed.elapsed().as_secs_f64()
    );
    let run_dir = out.join(run_id);
    let (status, text) = run.stop();
    assert!(status.success(), "{text}");
    let s = summary(&run_dir);
    let a1 = &s["actors"][1];
    assert!(a1["deaths"].as_u64().unwrap() >= 1 && a1["joins"].as_u64().unwrap() >= 2, "{a1}");
    assert!(!text.contains("actor 1 exited"), "the hung actor should not have been restarted:\n{text}");
    assert_nothing_received_was_lost(&s);
}

#[test]
fn a_killed_learner_is_restarted_from_its_checkpoint_and_the_actors_rejoin() {
    let run_id = "fault-kill-learner";
    let out = scratch(run_id);
    let run = LiveRun::start(train_command(
        2,
        run_id,
        &overrides(&out, &["runtime.checkpoint_every_ticks=20", "runtime.checkpoint_replay=true"]),
    ));
    let (at, _) = run.wait_for("(tick 50)", 0, MINUTE).expect("progress");
    sigkill(learner_pid(&out.join(run_id)));
    let killed = std::time::Instant::now();
    let (i, _) =
        run.wait_for("restarting it from the last checkpoint", at, MINUTE).unwrap_or_else(|| panic!("{}", run.text()));
    let restarted = killed.elapsed().as_secs_f64();
    let (j, resumed) = run.wait_for("learner: resumed", i, MINUTE).unwrap_or_else(|| panic!("{}", run.text()));
    println!("{resumed}");
    // The replay comes back after the ports open, with keep-alives to the waiting actors.
    let (j, loaded) = run
        .wait_for("replay memories loaded", j, MINUTE)
        .unwrap_or_else(|| panic!("replay not reloaded:\n{}", run.text()));
    println!("{loaded}");
    run.wait_for("2/2 views live", j, MINUTE).unwrap_or_else(|| panic!("actors did not rejoin:\n{}", run.text()));
    println!(
        "learner SIGKILL: restart begun after {restarted:.2} s, both actors training again after {:.2} s",
        killed.elapsed().as_secs_f64()
    );
    let run_dir = out.join(run_id);
    let (status, text) = run.stop();
    assert!(status.success(), "{text}");
    let s = summary(&run_dir);
    let from = s["resumed_from_tick"].as_u64().unwrap();
    // At most one checkpoint interval lost: the kill came after tick 50.
    assert!(from >= 40, "resumed from tick {from}");
    assert!(s["tick"].as_u64().unwrap() > from);
    assert!(!text.contains("actor 0 exited") && !text.contains("actor 1 exited (exit status: 3"), "{text}");
}

#[test]
fn a_learner_killed_before_its_first_checkpoint_starts_over_and_the_run_goes_on() {
    let run_id = "fault-kill-learner-early";
    let out = scratch(run_id);
    let run = LiveRun::start(train_command(2, run_id, &overrides(&out, &["runtime.checkpoint_every_ticks=100000"])));
    let (at, _) = run.wait_for("(tick 20)", 0, MINUTE).expect("progress");
    assert!(!out.join(run_id).join("checkpoint/COMPLETE").exists(), "a checkpoint exists already");
    sigkill(learner_pid(&out.join(run_id)));
    let (i, line) = run
        .wait_for("restarting it from the start", at, MINUTE)
        .unwrap_or_else(|| panic!("not restarted:\n{}", run.text()));
    assert!(line.contains("killed by signal 9"), "{line}");
    run.wait_for("2/2 views live", i, MINUTE).unwrap_or_else(|| panic!("actors did not rejoin:\n{}", run.text()));
    let (k, _) = run.wait_for("(tick 20)", i, MINUTE).unwrap_or_else(|| panic!("no progress after:\n{}", run.text()));
    assert!(k > i);
    let run_dir = out.join(run_id);
    let (status, text) = run.stop();
    assert!(status.success(), "{text}");
    assert!(!text.contains("learner exit 1"), "{text}");
    let s = summary(&run_dir);
    assert_eq!(s["resumed_from_tick"], serde_json::Value::Null, "started over, not resumed: {s}");
    assert!(s["tick"].as_u64().unwrap() >= 20);
}
