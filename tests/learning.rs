//! Does it learn? DDPG trains through the real processes (learner + one actor over
//! iceoryx2) on Hopper-Stairs for 10,000 environment steps, with episodes of 100 steps:
//! long enough that the forward dive (every action at +1: ~93, it falls after 48 steps)
//! earns less than standing still (the zero action, ~98: it does not fall within 100),
//! so a learner that found a constant action fails. Its best deterministic evaluation during
//! training must beat the zero action and the best of the 8 constant corner actions over
//! the same evaluation episodes (same reset seeds) by a clear margin. The best evaluation,
//! not the last: DDPG's evaluations swing between consecutive ones (results/ladder/).
//!
//! The run is not bit-reproducible (parameter broadcasts reach the actor at timing-dependent
//! ticks), and at this length the dive traps some runs for good: measured over seeds 1-6 at
//! these settings, 1 of 6 never left it (at the default config's 0.5 updates per step and
//! eps 0.3, 2 of 6). So up to `SEEDS` runs, and the test passes at the first one that
//! clears the bar: a learner that does not learn fails all of them, a sound one fails all
//! with odds of about (1/6)^3. From state: a keypoint run of this length leaves the dive
//! later and less surely (the ladder's L2 measures keypoints at full length).

use adrl_common::config::{Config, Observation, Task};
use adrl_common::envs::MultiViewEnv;
use adrl_system_tests::*;

const EPISODE_STEPS: usize = 100;
const EVAL_EPISODES: usize = 5;
/// Runs tried before the test gives up (seeds 1, 2, ...).
const SEEDS: u64 = 3;

/// Mean return of a constant action over the evaluation episodes the learner plays (reset
/// seeds eval.seed, eval.seed + 1, ...).
fn constant_action_return(action: [f32; 3]) -> f64 {
    let mut cfg = Config::default();
    cfg.env.task = Task::HopperStairs;
    cfg.env.observation = Observation::State;
    cfg.env.action_repeat = 1;
    cfg.env.max_episode_steps = EPISODE_STEPS;
    let mut env = MultiViewEnv::new(&cfg, &[]).unwrap();
    let mut total = 0.0;
    for e in 0..EVAL_EPISODES as u64 {
        env.reset(cfg.eval.seed + e).unwrap();
        loop {
            let out = env.step(&action).unwrap();
            total += out.reward;
            if out.done() {
                break;
            }
        }
    }
    total / EVAL_EPISODES as f64
}

#[test]
fn ddpg_beats_standing_still_and_every_constant_corner_action() {
    let zero = constant_action_return([0.0; 3]);
    let corners: Vec<([f32; 3], f64)> = (0..8)
        .map(|k| {
            let a = [0, 1, 2].map(|i| if k & (1 << i) != 0 { 1.0 } else { -1.0 });
            (a, constant_action_return(a))
        })
        .collect();
    let (best_corner, corner) =
        corners.iter().copied().fold(([0.0; 3], f64::NEG_INFINITY), |b, c| if c.1 > b.1 { c } else { b });
    let dive = constant_action_return([1.0; 3]);
    assert!(zero > dive, "the setting must make standing beat the dive: zero {zero:.1}, dive {dive:.1}");

    let bar = zero.max(corner);
    let mut tried = Vec::new();
    for seed in 1..=SEEDS {
        let evals = train_and_read_evaluations(seed);
        assert!(evals.len() >= 9, "seed {seed}: only {} evaluations", evals.len());
        let best = evals.iter().map(|e| e.1).fold(f64::NEG_INFINITY, f64::max);
        println!(
            "seed {seed} | zero action {zero:.1} | dive {dive:.1} | best corner {best_corner:?} {corner:.1} | evaluations {:?}",
            evals.iter().map(|e| format!("{}: {:.1}", e.0, e.1)).collect::<Vec<_>>()
        );
        if best > bar + 25.0 {
            return;
        }
        tried.push(format!("seed {seed}: {best:.1}"));
    }
    panic!("no run's best evaluation clearly beats doing nothing or a constant action ({bar:.1}): {tried:?}");
}

/// One DDPG run from state with `seed`; its in-training evaluations (env steps, mean return).
fn train_and_read_evaluations(seed: u64) -> Vec<(u64, f64)> {
    let run_id = format!("learning-{seed}");
    let run_id = run_id.as_str();
    let out = scratch(run_id);
    let ov: Vec<String> = [
        format!("run.out_dir=\"{}\"", out.display()),
        "run.algo=\"ddpg\"".into(),
        format!("run.seed={seed}"),
        "env.task=\"hopper-stairs\"".into(),
        "env.observation=\"state\"".into(),
        "env.frame_stack=1".into(),
        "env.action_repeat=1".into(),
        format!("env.max_episode_steps={EPISODE_STEPS}"),
        "net.vector_encoder=[]".into(),
        "net.bottleneck=0".into(),
        "net.fc=[64, 64]".into(),
        "ddpg.batch_size=64".into(),
        "ddpg.actor_lr=0.001".into(),
        "ddpg.critic_lr=0.001".into(),
        "exploration.random_steps=1000".into(),
        "ddpg.warmup=1000".into(),
        "exploration.update_during_random=false".into(),
        "ddpg.updates_per_tick=1.0".into(),
        "exploration.noise_std=0.1".into(),
        "ddpg.replay_capacity=20000".into(),
        "run.total_steps=10000".into(),
        "run.log_every=1000".into(),
        "eval.every_steps=1000".into(),
        format!("eval.during_training_episodes={EVAL_EPISODES}"),
        "eval.env_noise_var=0.0".into(),
    ]
    .into();
    assert!(run_to_end(train_command(1, run_id, &ov)).status.success());
    let text = std::fs::read_to_string(out.join(run_id).join("metrics/eval.jsonl")).unwrap();
    let evals: Vec<(u64, f64)> = text
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .map(|e| (e["env_steps"].as_u64().unwrap(), e["mean_return"].as_f64().unwrap()))
        .collect();
    the_best_evaluations_policy_was_kept(&out.join(run_id), &evals);
    evals
}

/// `best/` holds the policy of the first evaluation with the highest return, and `adrl eval
/// --best` plays it on other seeds into `eval-best/`.
fn the_best_evaluations_policy_was_kept(run: &std::path::Path, evals: &[(u64, f64)]) {
    let first_best = evals.iter().fold(evals[0], |b, &e| if e.1 > b.1 { e } else { b });
    let best: serde_json::Value = serde_json::from_slice(&std::fs::read(run.join("best/state.json")).unwrap()).unwrap();
    assert_eq!((best["env_steps"].as_u64().unwrap(), best["mean_return"].as_f64().unwrap()), first_best);
    let o = std::process::Command::new(adrl_bin())
        .arg("eval")
        .arg(run)
        .args(["--best", "--seed", "1000", "--episodes", "2"])
        .output()
        .unwrap();
    assert!(o.status.success(), "eval --best failed: {}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(run.join("eval-best/noise0-seed1000.json")).unwrap()).unwrap();
    assert_eq!(r["episodes"].as_array().unwrap().len(), 2);
}
