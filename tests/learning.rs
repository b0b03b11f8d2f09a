//! Does it learn? A tiny config (24x24 frames, small nets, 2 views, Hopper-Stairs with
//! 40-step episodes) trains for half a minute through the real processes; its learning
//! curve (mean return over 20 consecutive episodes) must rise well above both a uniformly
//! random policy and its own first episodes. The best window is asserted, not the last:
//! with this little data the global policy can still collapse late in a run (seen once in
//! a few runs); the run is not bit-reproducible because parameter broadcasts reach the
//! actors at timing-dependent ticks.

use adrl_common::config::{Config, Task};
use adrl_common::envs::MultiViewEnv;
use adrl_system_tests::*;
use rand::{RngExt, SeedableRng};

fn random_policy_return(episodes: usize, max_steps: usize) -> f64 {
    let mut cfg = Config::default();
    cfg.env.task = Task::HopperStairs;
    cfg.env.max_episode_steps = max_steps;
    let mut env = MultiViewEnv::new(&cfg, &[]).unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let mut total = 0.0;
    for e in 0..episodes {
        env.reset(e as u64).unwrap();
        loop {
            let a: Vec<f32> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
            let out = env.step(&a).unwrap();
            total += out.reward;
            if out.done() {
                break;
            }
        }
    }
    total / episodes as f64
}

#[test]
fn the_return_goes_up_against_a_random_policy() {
    let run_id = "learning";
    let out = scratch(run_id);
    let ov: Vec<String> = [
        format!("run.out_dir=\"{}\"", out.display()),
        "run.seed=1".into(),
        "env.frame_size=24".into(),
        "env.max_episode_steps=40".into(),
        "net.conv_filters=8".into(),
        "net.bottleneck=16".into(),
        "net.fc=[64, 64]".into(),
        "ddpg.warmup=100".into(),
        "ddpg.updates_per_tick=1.0".into(),
        "ddpg.tau=0.01".into(),
        "adrl.iterations=2".into(),
        "run.total_steps=3000".into(),
        "run.log_every=250".into(),
    ]
    .into();
    assert!(run_to_end(train_command(2, run_id, &ov)).status.success());
    let text = std::fs::read_to_string(out.join(run_id).join("metrics/episodes.jsonl")).unwrap();
    let returns: Vec<f64> = text
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["return"].as_f64().unwrap())
        .collect();
    assert!(returns.len() >= 60, "only {} episodes", returns.len());
    let mean = |r: &[f64]| r.iter().sum::<f64>() / r.len() as f64;
    let first = mean(&returns[..20]);
    let last = mean(&returns[returns.len() - 20..]);
    let best = returns.windows(20).map(mean).fold(f64::NEG_INFINITY, f64::max);
    let random = random_policy_return(40, 40);
    println!("random policy {random:.1} | first 20 episodes {first:.1} | best 20 {best:.1} | last 20 {last:.1}");
    assert!(best > 2.0 * random.max(1.0), "best {best:.1} vs random {random:.1}");
    assert!(best > first + 25.0, "best {best:.1} vs first {first:.1}");
}
