//! The baselines through the real processes: every algorithm trains a few hundred ticks
//! with one learner and its actors over iceoryx2, then `adrl eval` runs its deterministic
//! policy; `adrl experiment` trains, evaluates and reports a small experiment and reuses
//! its runs when started again.

use std::process::Command;

use adrl_system_tests::*;

fn baseline_overrides(out: &std::path::Path, algo: &str) -> Vec<String> {
    let mut ov = tiny_overrides(out);
    ov.extend([
        format!("run.algo=\"{algo}\""),
        "run.total_steps=200".into(),
        "ppo.rollout_steps=16".into(),
        "ppo.minibatch_size=16".into(),
        "ppo.epochs=2".into(),
        "a3c.n_steps=5".into(),
    ]);
    ov
}

fn eval(run: &std::path::Path, extra: &[&str]) -> serde_json::Value {
    let o = Command::new(adrl_bin()).arg("eval").arg(run).args(extra).output().unwrap();
    assert!(o.status.success(), "eval failed: {}", String::from_utf8_lossy(&o.stderr));
    let line = String::from_utf8_lossy(&o.stdout).trim().to_string();
    let path = line.rsplit("; ").next().unwrap().to_string();
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap()
}

#[test]
fn every_baseline_trains_through_the_real_processes_and_its_policy_evaluates() {
    let out = scratch("baselines");
    for (algo, actors) in [
        ("ddpg", 1),
        ("d3pg", 4),
        ("ppo", 4),
        ("a3c", 4),
        ("act-avg", 4),
        ("act-cnt", 3),
        ("act-mjv", 4),
        ("ft-comb", 4),
    ] {
        let id = format!("b-{algo}");
        let o = run_to_end(train_command(actors, &id, &baseline_overrides(&out, algo)));
        assert!(o.status.success(), "{algo} failed to train");
        let run = out.join(&id);
        let s = summary(&run);
        assert_eq!(s["algo"], algo);
        assert_eq!(s["finished"], true, "{algo}");
        // Every method gets the same budget of environment steps, to the step.
        assert_eq!(s["env_steps"], 200, "{algo}");
        assert!(s["updates"].as_u64().unwrap() > 0, "{algo} never trained: {s}");
        // Lockstep methods: every actor sees the shared world's steps (a late starter from its
        // first episode on); the others share the budget between their worlds.
        let lockstep = algo.starts_with("act") || algo == "ft-comb";
        let least = if lockstep { 150 } else { 150 / actors as u64 };
        for a in s["actors"].as_array().unwrap() {
            assert!(a["received"].as_u64().unwrap() >= least, "{algo}: {a}");
            assert_eq!(a["received"], a["stored"], "{algo} lost data: {a}");
            assert_eq!(a["missed"], 0, "{algo}: {a}");
            assert_eq!(a["episode_breaks"], 0, "{algo}: a stored step joined two episodes: {a}");
        }
        if algo == "ddpg" || algo == "d3pg" || algo.starts_with("act") || algo == "ft-comb" {
            assert!(s["param_version"].as_u64().unwrap() >= 2, "{algo}: no parameters broadcast: {s}");
        }
        // The learner chose PPO's and A3C's actions: the actors never ran a network.
        let r = eval(&run, &["--episodes", "4"]);
        assert_eq!(r["episodes"].as_array().unwrap().len(), 4);
        assert_eq!(r["algo"], algo);
    }
    // The protocol: 100 episodes, each ending at termination or the 25-step limit, with the
    // time and distance at that moment; the attention is ADRL's only.
    let r = eval(&out.join("b-d3pg"), &["--episodes", "100", "--env-noise", "0.05"]);
    let eps = r["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 100);
    assert_eq!(r["scenario"]["env_noise_var"], 0.05);
    for e in eps {
        let len = e["length"].as_u64().unwrap();
        assert!((1..=25).contains(&len), "{e}");
        assert!(e["terminated"] == true || len == 25, "an episode ended early without terminating: {e}");
        assert!(e["time"].as_f64().unwrap() > 0.0);
    }
    assert!(r["attention"].as_array().unwrap().is_empty());
    // Camera views can be made irrelevant after training, but not all of them.
    let r = eval(&out.join("b-act-mjv"), &["--episodes", "2", "--irrelevant-views", "3"]);
    assert_eq!(r["scenario"]["irrelevant_views"], 3);
    let o = Command::new(adrl_bin()).arg("eval").arg(out.join("b-act-mjv")).args(["--irrelevant-views", "4"]).output();
    let err = String::from_utf8_lossy(&o.unwrap().stderr).to_string();
    assert!(err.contains("leaves no relevant camera") && err.lines().count() == 1, "{err}");
}

#[test]
fn an_experiment_trains_evaluates_reports_and_reuses_its_runs() {
    let out = scratch("experiment");
    let file = out.join("tiny.toml");
    let sets: Vec<String> = baseline_overrides(&out, "adrl")
        .into_iter()
        .filter(|s| !s.starts_with("run.out_dir") && !s.starts_with("run.algo") && !s.starts_with("run.total_steps"))
        .chain(["run.total_steps=120".to_string()])
        .collect();
    let text = format!(
        "name = \"tiny\"\nout_dir = \"{}\"\narchive = \"{}\"\ntasks = [\"hopper-stairs\"]\nseeds = [1, 2]\nset = {sets:?}\neval_episodes = 3\n\
         [[methods]]\nalgo = \"adrl\"\nactors = 2\n[[methods]]\nalgo = \"act-avg\"\nactors = 2\n\
         [[scenarios]]\nenv_noise_var = 0.01\n[[scenarios]]\nenv_noise_var = 0.01\nirrelevant_views = 1\nalgos = [\"adrl\"]\n",
        out.display(),
        out.join("archive").display()
    );
    std::fs::write(&file, text).unwrap();
    let run = || Command::new(adrl_bin()).arg("experiment").arg(&file).output().unwrap();
    let o = run();
    let stdout = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(o.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains("4 runs, 6 evaluations"), "{stdout}");
    // Seed 2's runs are timed by seed 1's, finished before them.
    assert!(stdout.contains("4 runs of a kind not timed yet"), "{stdout}");
    assert!(stdout.contains("2 runs to train, about "), "{stdout}");
    let report = std::fs::read_to_string(out.join("reports/tiny/report.md")).unwrap();
    for needle in
        ["Table 1", "**ADRL (N_w=2)**", "**ACT-AVG (N_w=2)**", "Irrelevant views", "training-hopper-stairs.png"]
    {
        assert!(report.contains(needle), "report lacks {needle}:\n{report}");
    }
    assert!(out.join("reports/tiny/training-hopper-stairs.png").exists());
    // Every table renders (heading, header, delimiter, rows): Table 1 per task, its raw
    // twin, the budgets, the irrelevant views, the attention.
    let tables = check_markdown_tables(&report);
    assert!(tables >= 5, "{tables} tables in:\n{report}");
    assert!(report.contains("ADRL - method") && report.contains("["), "no intervals or comparisons:\n{report}");
    assert!(out.join("adrl-n2-hopper-stairs-s1/eval/noise0.01-irrelevant1.json").exists());
    assert!(!out.join("act-avg-n2-hopper-stairs-s1/eval/noise0.01-irrelevant1.json").exists());
    // Started again: nothing is trained or evaluated twice.
    let o = run();
    let stdout = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(o.status.success());
    assert!(!stdout.contains(" train "), "a finished run was trained again: {stdout}");
    assert!(stdout.contains("nothing left to train"), "{stdout}");
    // On a machine without the runs (a fresh checkout), the archive stands in for them:
    // nothing trains, and the report reads the same numbers.
    let archived = out.join("archive/adrl-n2-hopper-stairs-s1");
    assert!(archived.join("eval/noise0.01-irrelevant1.json").exists() && archived.join("summary.json").exists());
    // Its metrics compressed, read as they are, and named with their hashes in its manifest.
    let progress = adrl_learner::records::read_metrics_text(&archived.join("metrics/train.jsonl"));
    assert!(progress.is_ok_and(|t| t.lines().count() > 0), "the archive lost the progress lines");
    assert!(archived.join("metrics/train.jsonl.zst").exists() && archived.join("manifest.json").exists());
    assert!(!archived.join("checkpoint").exists(), "the archive holds networks");
    let tables = |r: &str| r.lines().filter(|l| l.starts_with("| **")).map(str::to_string).collect::<Vec<_>>();
    for e in std::fs::read_dir(&out).unwrap().flatten() {
        if e.file_name().to_string_lossy().contains("-hopper-stairs-s") {
            std::fs::remove_dir_all(e.path()).unwrap();
        }
    }
    let o = run();
    let stdout = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(o.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
    assert!(!stdout.contains(" train ") && stdout.matches(": archived in ").count() == 4, "{stdout}");
    let again = std::fs::read_to_string(out.join("reports/tiny/report.md")).unwrap();
    assert_eq!(tables(&again), tables(&report), "the archived runs report other numbers");
}
