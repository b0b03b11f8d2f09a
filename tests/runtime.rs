//! The actor/learner runtime with real processes: learner + 4 actors over iceoryx2.

use adrl_system_tests::*;

#[test]
fn four_actors_both_modes_every_step_received_lockstep_identical_params_everywhere() {
    let run_dir = four_actor_run("runtime-4", &[]);
    check_tensorboard_files(&run_dir);
}

#[test]
fn keypoint_views_run_both_stages_with_four_actors_and_end_cleanly() {
    four_actor_run(
        "runtime-keypoints",
        &[
            "env.observation=\"keypoints\"",
            "env.keypoint_velocity=true",
            "net.vector_encoder=[32]",
            "net.input_norm=true",
        ],
    );
}

/// `exploration.update_during_random = false`: no update while the actor acts at random, updates
/// after; true: updates from `warmup` stored steps on. (Counts per tick are not asserted:
/// the tiny settings ask for `ddpg.updates_per_tick = 0.5`, `tiny_overrides`; the "half
/// the updates" once thought a finding was that, results/ladder/README.md.) With `net.input_norm` the
/// running statistics are in the checkpoint, learnt from the data (not the initial 0 / 1).
#[test]
fn updates_wait_for_the_end_of_the_random_steps_and_input_statistics_are_learnt() {
    let updates = |gate: bool| {
        let name = format!("random-steps-{gate}");
        let out = scratch(&name);
        let ov: Vec<String> = vec![
            format!("run.out_dir=\"{}\"", out.display()),
            "run.algo=\"ddpg\"".into(),
            "env.task=\"hopper\"".into(),
            "env.observation=\"state\"".into(),
            "env.frame_stack=1".into(),
            "env.action_repeat=1".into(),
            "net.vector_encoder=[]".into(),
            "net.fc=[32, 32]".into(),
            "net.input_norm=true".into(),
            "ddpg.batch_size=32".into(),
            "ddpg.warmup=50".into(),
            "exploration.random_steps=300".into(),
            format!("exploration.update_during_random={}", !gate),
            "run.total_steps=600".into(),
            "run.log_every=100".into(),
        ];
        assert!(run_to_end(train_command(1, &name, &ov)).status.success(), "{name} failed");
        let run_dir = out.join(&name);
        let saved = adrl_learner::checkpoint::load_tensors(&run_dir).unwrap();
        let mean = saved.iter().find(|(n, _)| n.ends_with("net.critic/enc.input_norm.mean")).map(|(_, t)| t);
        let mean = mean.unwrap_or_else(|| panic!("no input statistics in {:?}", saved.keys().collect::<Vec<_>>()));
        // The torso's height (the first state dimension) is ~1.25, its initial mean 0.
        assert!(mean.double_value(&[0, 0, 0]) > 0.5, "{mean}");
        // Updates made by each progress line (every 100 ticks): (env_steps, updates).
        let lines = std::fs::read_to_string(run_dir.join("metrics/train.jsonl")).unwrap();
        lines
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
            .map(|v| (v["env_steps"].as_u64().unwrap(), v["updates"].as_u64().unwrap()))
            .collect::<Vec<_>>()
    };
    let (gated, free) = (updates(true), updates(false));
    // The gate: not one update while the actor acts at random, updates as soon as it stops.
    let before = |run: &[(u64, u64)]| run.iter().filter(|(steps, _)| *steps < 300).map(|(_, u)| *u).max().unwrap();
    let last = |run: &[(u64, u64)]| run.last().unwrap().1;
    assert_eq!(before(&gated), 0, "updates during the random steps: {gated:?}");
    assert!(last(&gated) > 0, "no update after the random steps: {gated:?}");
    // Without it, the updates begin at the 50th stored step, and the run makes more.
    assert!(before(&free) > 0, "no update during the random steps without the gate: {free:?}");
    assert!(last(&free) > last(&gated) + 50, "gated {gated:?}, free {free:?}");
}

/// An in-training evaluation longer than `runtime.learner_deadline_ms`: the actors, waiting
/// for the next tick meanwhile, hear the learner's keep-alives and stay (before them, each
/// exited as if the learner had died, and the supervisor restarted it).
#[test]
fn an_evaluation_longer_than_the_learner_deadline_keeps_every_actor() {
    // An evaluation's length is its policy's: one that falls at once plays 24 episodes in
    // under the 2 s this needs, so such a run is tried again with more of them.
    for episodes in [24, 96] {
        let name = format!("eval-keep-alive-{episodes}");
        let out = scratch(&name);
        let run_id = format!("systest-{name}");
        let mut overrides = tiny_overrides(&out);
        overrides.extend([
            "runtime.learner_deadline_ms=1000".to_string(),
            "eval.every_steps=200".to_string(),
            format!("eval.during_training_episodes={episodes}"),
        ]);
        let o = run_to_end(train_command(2, &run_id, &overrides));
        // The supervisor's lines are on stdout, the actors' and the learner's on stderr.
        let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        assert!(o.status.success(), "training failed:\n{text}");
        let run_dir = out.join(&run_id);
        let evals = std::fs::read_to_string(run_dir.join("metrics/eval.jsonl")).unwrap();
        let longest = evals
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["wall_seconds"].as_f64().unwrap())
            .fold(0.0, f64::max);
        if longest <= 2.0 {
            println!("the longest evaluation of {episodes} episodes took {longest:.2} s: not past the deadline twice");
            continue;
        }
        assert!(!text.contains("no word from the learner"), "an actor took the evaluation for silence:\n{text}");
        assert!(!text.contains("; restarting in"), "an actor was restarted mid-run:\n{text}");
        let s = summary(&run_dir);
        for (w, a) in s["actors"].as_array().unwrap().iter().enumerate() {
            assert_eq!((&a["deaths"], &a["joins"]), (&0.into(), &1.into()), "actor {w} left and came back: {a}");
            assert_eq!(a["stored"], a["received"], "actor {w}: {a}");
            assert_eq!(a["episode_breaks"], 0, "actor {w}: {a}");
        }
        println!("longest evaluation {longest:.2} s against runtime.learner_deadline_ms = 1000: no actor left");
        return;
    }
    panic!("no evaluation took more than 2 s: the run tests nothing");
}

#[test]
fn car_track_runs_both_stages_with_four_actors_and_ends_cleanly() {
    four_actor_run("runtime-car", &["env.task=\"car-track\""]);
}

/// A short 4-actor ADRL run through both stages, checked for every step received and
/// stored, broadcast parameters used, identical lockstep worlds, a finished schedule, and
/// no shared memory left; returns the run folder.
fn four_actor_run(name: &str, extra: &[&str]) -> std::path::PathBuf {
    let out = scratch(name);
    let run_id = format!("systest-{name}");
    let run_id = run_id.as_str();
    let mut overrides = tiny_overrides(&out);
    overrides.extend(extra.iter().map(|s| s.to_string()));
    let o = run_to_end(train_command(4, run_id, &overrides));
    assert!(o.status.success(), "training failed");
    let run_dir = out.join(run_id);
    let s = summary(&run_dir);
    assert_eq!(s["finished"], true);
    let actors = s["actors"].as_array().unwrap();
    assert_eq!(actors.len(), 4);
    for (w, a) in actors.iter().enumerate() {
        let (exp, rec, stored) =
            (a["expected"].as_u64().unwrap(), a["received"].as_u64().unwrap(), a["stored"].as_u64().unwrap());
        assert!(exp > 50, "actor {w} was addressed only {exp} times");
        assert_eq!(rec, exp, "actor {w}: received {rec} of {exp} steps");
        assert_eq!(stored, rec, "actor {w}: stored {stored} of {rec} received");
        assert_eq!(a["missed"], 0, "actor {w} missed ticks");
        // Each workers' stage starts new episodes: none continues the global stage's.
        assert_eq!(a["episode_breaks"], 0, "actor {w}: a stored step joined two episodes: {a}");
        assert!(a["param_version_seen"].as_u64().unwrap() >= 2, "actor {w} never used broadcast parameters: {a}");
    }
    assert!(s["lockstep_steps"].as_u64().unwrap() > 20, "lockstep stage did not run: {s}");
    assert_eq!(s["lockstep_divergences"], 0, "lockstep instances diverged");
    assert!(s["lockstep_episodes"].as_u64().unwrap() >= 4, "{s}");
    assert_eq!(s["position"]["iteration"], 2, "the schedule did not finish: {s}");
    assert_eq!(s["rejected"]["wrong_size"], 0);
    // Both stages wrote episodes; progress and losses were logged.
    let episodes = std::fs::read_to_string(run_dir.join("metrics/episodes.jsonl")).unwrap();
    assert!(episodes.contains("\"who\":\"global\"") && episodes.contains("\"who\":\"worker3\""));
    let train = std::fs::read_to_string(run_dir.join("metrics/train.jsonl")).unwrap();
    assert!(train.contains("global_critic"), "no global update logged");
    updates_follow_the_ticks(&train, 0.5);
    actors_profiled_their_steps(&run_dir, actors);
    assert!(run_dir.join("checkpoint/COMPLETE").exists());
    assert!(shm_left(run_id).is_empty(), "shared memory left: {:?}", shm_left(run_id));
    run_dir
}

/// Every actor wrote its step profile as it exited: one line each, its steps those the
/// learner received from it (a reset counts), its phases' CPU per step plausible.
fn actors_profiled_their_steps(run_dir: &std::path::Path, summary_actors: &[serde_json::Value]) {
    let text = std::fs::read_to_string(run_dir.join("metrics/actors.jsonl")).expect("metrics/actors.jsonl");
    let mut profiles: Vec<serde_json::Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    profiles.sort_by_key(|p| p["actor"].as_u64());
    assert_eq!(profiles.len(), 4, "{text}");
    for (w, (p, a)) in profiles.iter().zip(summary_actors).enumerate() {
        assert_eq!(p["actor"], w as u64);
        assert_eq!(
            p["steps"], a["received"],
            "actor {w}: profiled {} steps, the learner received {}",
            p["steps"], a["received"]
        );
        let cpu = p["cpu_ms_per_step"].as_object().unwrap();
        for phase in ["physics", "rendering", "forward", "sending", "parameters", "waiting", "other"] {
            let ms = cpu[phase].as_f64().unwrap_or_else(|| panic!("actor {w}: no {phase} in {p}"));
            assert!((0.0..1000.0).contains(&ms), "actor {w}: {phase} {ms} ms per step");
        }
        // Every step simulates and observes. Over the whole loop the wall clock is not
        // behind the thread's CPU clock (a phase of a few microseconds can read either way).
        assert!(cpu["physics"].as_f64().unwrap() > 0.0 && cpu["rendering"].as_f64().unwrap() > 0.0, "{p}");
        let sum = |m: &serde_json::Value| m.as_object().unwrap().values().filter_map(|v| v.as_f64()).sum::<f64>();
        assert!(sum(&p["wall_ms_per_step"]) >= 0.95 * sum(&p["cpu_ms_per_step"]), "{p}");
    }
}

/// Updates run on a training thread while the ticks go on, but their number still follows
/// `ddpg.updates_per_tick`: between two progress lines once the replays are warm, the
/// updates made equal the ticks times the rate, give or take the one still in flight.
fn updates_follow_the_ticks(train_jsonl: &str, per_tick: f64) {
    let lines: Vec<(f64, f64)> = train_jsonl
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .map(|l| (l["tick"].as_f64().unwrap(), l["updates"].as_f64().unwrap()))
        .collect();
    assert!(lines.len() >= 4, "too few progress lines: {train_jsonl}");
    for w in lines.windows(2).skip(1) {
        let ((t0, u0), (t1, u1)) = (w[0], w[1]);
        let due = (t1 - t0) * per_tick;
        assert!(((u1 - u0) - due).abs() <= 1.0, "ticks {t0}-{t1}: {} updates, {due} due", u1 - u0);
    }
}

/// The run's TensorBoard event files read back: CRCs, the file version, the training
/// scalars and the episode returns, at increasing environment steps. Where Python's
/// `tensorboard` package is installed, its own reader must see the same tags.
fn check_tensorboard_files(run_dir: &std::path::Path) {
    let files: Vec<std::path::PathBuf> =
        std::fs::read_dir(run_dir.join("tb")).expect("a tb/ folder").flatten().map(|e| e.path()).collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let (versioned, scalars) = adrl_learner::tensorboard::read_scalars(&files[0]).unwrap();
    assert!(versioned, "the first event names the file version");
    for tag in ["train/ticks_per_s", "train/mean_return", "train/losses/global_critic", "episode/return_global"] {
        assert!(
            scalars.iter().any(|(t, _, _)| t == tag),
            "no {tag} in {:?}",
            scalars.iter().map(|s| &s.0).collect::<Vec<_>>()
        );
    }
    let returns: Vec<i64> = scalars.iter().filter(|(t, _, _)| t == "episode/return_workers").map(|s| s.1).collect();
    assert!(returns.len() >= 4 && returns.windows(2).all(|w| w[0] <= w[1]), "{returns:?}");
    let python = std::process::Command::new("python3")
        .args([
            "-c",
            "import sys\nfrom tensorboard.backend.event_processing.event_accumulator import EventAccumulator as E\n\
             a = E(sys.argv[1]); a.Reload(); print(len(a.Scalars('train/mean_return')))",
            files[0].to_str().unwrap(),
        ])
        .output();
    match python {
        Ok(o) if o.status.success() => {
            let n: usize = String::from_utf8_lossy(&o.stdout).trim().parse().unwrap();
            let ours = scalars.iter().filter(|(t, _, _)| t == "train/mean_return").count();
            assert_eq!(n, ours, "tensorboard's reader sees another number of points");
        }
        _ => println!("(the tensorboard Python package is not installed: checked with our own reader only)"),
    }
}

#[test]
fn ctrl_c_mid_run_checkpoints_cleans_shared_memory_and_resumes() {
    let out = scratch("ctrlc");
    let run_id = "systest-ctrlc";
    let mut ov = tiny_overrides(&out);
    ov.push("run.log_every=10".into());
    ov.push("adrl.iterations=20".into());
    let run = LiveRun::start(train_command(2, run_id, &ov));
    run.wait_for("(tick 30)", 0, std::time::Duration::from_secs(60))
        .unwrap_or_else(|| panic!("no progress:\n{}", run.text()));
    let (status, text) = run.stop();
    assert!(status.success(), "Ctrl-C should stop cleanly: {status}\n{text}");
    assert!(text.contains("resume with"), "{text}");
    let run_dir = out.join(run_id);
    let s = summary(&run_dir);
    assert_eq!(s["finished"], false);
    let stopped_at = s["tick"].as_u64().unwrap();
    let stopped_env = s["env_steps"].as_u64().unwrap();
    assert!(stopped_at >= 30);
    assert!(run_dir.join("checkpoint/COMPLETE").exists());
    assert!(shm_left(run_id).is_empty(), "shared memory left: {:?}", shm_left(run_id));

    // Resume: continues from the checkpoint's tick with the schedule position kept.
    let mut c = std::process::Command::new(adrl_bin());
    c.args([
        "train",
        "--resume",
        run_dir.to_str().unwrap(),
        "--set",
        &format!("run.total_steps={}", stopped_env + 100),
    ]);
    let o = run_to_end(c);
    assert!(o.status.success());
    let s2 = summary(&run_dir);
    assert_eq!(s2["resumed_from_tick"].as_u64(), Some(stopped_at));
    // The budget counts environment steps, and is met exactly.
    assert_eq!(s2["env_steps"].as_u64(), Some(stopped_env + 100));
    assert!(s2["tick"].as_u64().unwrap() > stopped_at);
    // The replay is not checkpointed (runtime.checkpoint_replay = false): it refills past
    // warm-up, then training continues from the restored update count.
    assert!(s2["updates"].as_u64() > s["updates"].as_u64(), "{s2}");
    let log = std::fs::read_to_string(run_dir.join("logs/learner.log")).unwrap();
    assert!(log.contains("the checkpoint holds no replay"), "the refill is not announced:\n{log}");
    for a in s2["actors"].as_array().unwrap() {
        assert_eq!(a["received"], a["expected"], "a step was lost across the stop and resume: {a}");
    }
}

#[test]
fn a_second_run_with_the_same_id_is_refused() {
    let out = scratch("same-id");
    let run_id = "systest-same-id";
    let first = LiveRun::start(train_command(1, run_id, &tiny_overrides(&out)));
    first.wait_for("up (pid", 0, std::time::Duration::from_secs(60)).unwrap_or_else(|| panic!("{}", first.text()));
    let second = train_command(1, run_id, &tiny_overrides(&out)).output().unwrap();
    let _ = first.stop();
    assert!(!second.status.success());
    let err = String::from_utf8_lossy(&second.stderr);
    assert!(err.contains("already running") && err.lines().count() == 1, "{err}");
}

#[test]
fn ctrl_c_right_after_start_exits_cleanly_and_leaves_no_shared_memory() {
    for (name, wait_for) in [("ctrlc-early", "[adrl] run "), ("ctrlc-actors-up", "up (pid ")] {
        let out = scratch(name);
        let run = LiveRun::start(train_command(4, name, &tiny_overrides(&out)));
        run.wait_for(wait_for, 0, std::time::Duration::from_secs(60)).expect("started");
        let (status, text) = run.stop();
        assert!(status.success(), "{name}: {status}\n{text}");
        assert!(shm_left(name).is_empty(), "{name}: shared memory left: {:?}", shm_left(name));
        assert!(!std::path::Path::new(&out.join(name).join("supervisor.pid")).exists(), "{name}: lock left");
    }
}

/// `runtime.deterministic`: two runs of one config and seed store the same episodes and
/// score the same in-training evaluations, to the last bit, past the random warm-up (the
/// networks' initialisation, the actors' noise, the parameters each tick acts with and
/// the updates' order all repeat). Without it they part after the warm-up.
#[test]
fn a_deterministic_run_repeats_its_episodes_and_evaluations_exactly() {
    let run = |name: &str| {
        let out = scratch(name);
        let mut ov = tiny_overrides(&out);
        ov.extend(
            [
                "runtime.deterministic=true",
                "exploration.random_steps=100",
                "eval.every_steps=300",
                "eval.during_training_episodes=2",
            ]
            .map(String::from),
        );
        assert!(run_to_end(train_command(4, name, &ov)).status.success(), "{name} failed");
        let run_dir = out.join(name);
        let read = |f: &str| std::fs::read_to_string(run_dir.join("metrics").join(f)).unwrap();
        // Each episode's who, when, return and length; each evaluation's returns.
        let episodes: Vec<String> = read("episodes.jsonl")
            .lines()
            .map(|l| {
                let e: serde_json::Value = serde_json::from_str(l).unwrap();
                format!("{} {} {} {}", e["who"], e["env_steps"], e["return"], e["length"])
            })
            .collect();
        let evals: Vec<String> = read("eval.jsonl")
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["returns"].to_string())
            .collect();
        (episodes, evals)
    };
    let (a, b) = (run("deterministic-a"), run("deterministic-b"));
    assert!(a.0.len() > 20 && a.1.len() >= 2, "too little to compare: {a:?}");
    let first_diff = a.0.iter().zip(&b.0).position(|(x, y)| x != y);
    assert_eq!(first_diff, None, "episodes part at {first_diff:?}:\n{:?}\n{:?}", a.0, b.0);
    assert_eq!(a.0.len(), b.0.len());
    assert_eq!(a.1, b.1, "the in-training evaluations differ");
}
