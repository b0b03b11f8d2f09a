//! `adrl eval`: the paper's evaluation protocol (section "Comparison with Baselines").
//! A trained run's deterministic policy plays `eval.episodes` episodes (paper: 100) with
//! N(0, sigma_E^2 = 0.01) on every view, optionally one perturbed view (sigma_P^2) or
//! cameras turned away from the robot (irrelevant views); time and distance moved before
//! termination are recorded per episode in `<run>/eval/<scenario>.json`.

use std::cell::RefCell;
use std::path::{Path, PathBuf};

use adrl_common::config::{Config, EnvConfig, MAX_VIEWS, Task};
use adrl_common::envs::{MultiViewEnv, car};
use adrl_learner::checkpoint::{self, Snapshot};
use adrl_learner::evaluation::{ActionComponents, play_episodes};
pub use adrl_learner::evaluation::{EpisodeResult, mean_std};
use adrl_learner::policy::TrainedPolicy;
use anyhow::{Context, Result, bail};
use rand::{SeedableRng, rngs::StdRng};
use serde::{Deserialize, Serialize};

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// The run folder `adrl train` wrote (runs/<id>).
    #[arg(required_unless_present = "policy")]
    pub run_dir: Option<PathBuf>,
    /// Evaluate a reference policy instead of a trained run, with the same protocol: `zero`
    /// (the constant zero action) or `random` (uniform actions). Every table reads a
    /// method's number against these (`adrl experiment` evaluates them for its report).
    #[arg(long, conflicts_with = "run_dir")]
    pub policy: Option<ReferencePolicy>,
    /// With --policy: the task (default: the config's).
    #[arg(long, requires = "policy")]
    pub task: Option<String>,
    /// With --policy: the config whose environment settings (episode length, action repeat)
    /// the episodes follow (default: the embedded one).
    #[arg(long, requires = "policy")]
    pub config: Option<PathBuf>,
    /// With --policy: config overrides, as for `adrl train`.
    #[arg(long = "set", value_name = "KEY=VALUE", requires = "policy")]
    pub overrides: Vec<String>,
    /// With --policy: results go to <out>/reference/<policy>-<task>-<scenario>.json, with
    /// the `env.*` settings of --set at the end of the name (`reference_path`).
    #[arg(long, requires = "policy", default_value = "runs")]
    pub out: PathBuf,
    /// Episodes (default: the run's eval.episodes).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// sigma_E^2 on every view (default: the run's eval.env_noise_var, 0.01 in the paper).
    #[arg(long)]
    pub env_noise: Option<f64>,
    /// sigma_P^2 of the extra noise on one view.
    #[arg(long, default_value_t = 0.0)]
    pub perturbed_var: f64,
    /// Which camera is perturbed (default: chosen from the run's seed).
    #[arg(long)]
    pub perturbed_view: Option<usize>,
    /// Cameras turned away from the robot after training, last first (0-3).
    #[arg(long, default_value_t = 0)]
    pub irrelevant_views: usize,
    /// Car-Track: the track to drive (default: the run's eval.track, the test track 5).
    #[arg(long)]
    pub track: Option<usize>,
    /// The policy of the run's best in-training evaluation (`best/`) instead of the final
    /// one; results in `eval-best/`. Chosen on the in-training episodes' seeds: give
    /// --seed for episodes it was not chosen on.
    #[arg(long, requires = "run_dir")]
    pub best: bool,
    /// The first episode's reset seed (default: the run's eval.seed, the in-training
    /// evaluations' own).
    #[arg(long)]
    pub seed: Option<u64>,
}

/// The conditions of one evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub env_noise_var: f64,
    #[serde(default)]
    pub perturbed_view_var: f64,
    #[serde(default)]
    pub perturbed_view: Option<usize>,
    #[serde(default)]
    pub irrelevant_views: usize,
    /// Car-Track: a track other than the run's evaluation track.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub track: Option<usize>,
    /// Episodes reset from this seed on, not the run's eval.seed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode_seed: Option<u64>,
}

impl Scenario {
    /// File name of the scenario's results, e.g. `noise0.01`, `noise0.01-perturbed0.05`.
    pub fn name(&self) -> String {
        let mut n = format!("noise{}", self.env_noise_var);
        if self.perturbed_view_var > 0.0 {
            n += &format!("-perturbed{}", self.perturbed_view_var);
            if let Some(v) = self.perturbed_view {
                n += &format!("-view{v}");
            }
        }
        if self.irrelevant_views > 0 {
            n += &format!("-irrelevant{}", self.irrelevant_views);
        }
        if let Some(t) = self.track {
            n += &format!("-track{t}");
        }
        if let Some(seed) = self.episode_seed {
            n += &format!("-seed{seed}");
        }
        n
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalResult {
    pub run: String,
    pub algo: String,
    pub task: String,
    pub actors: usize,
    pub seed: u64,
    pub scenario: Scenario,
    pub episodes: Vec<EpisodeResult>,
    pub mean_return: f64,
    pub mean_time: f64,
    pub mean_distance: f64,
    /// ADRL: mean attention weight of each view over all evaluation steps.
    pub attention: Vec<f64>,
    /// Fraction of action components at the bounds (|a| > 0.99): a policy that always
    /// saturates plays the same episode whatever the noise.
    #[serde(default)]
    pub saturated_actions: f64,
    /// Per action component: its mean and how often it is at each bound.
    #[serde(default)]
    pub actions: ActionComponents,
    /// A best in-training policy's result (`eval-best/`): the evaluation it was chosen at.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chosen_at: Option<checkpoint::BestPolicy>,
    /// Reference policies: the environment settings they played under beyond the base
    /// config's (`env_overrides`; empty: the base settings). A zero action is a different
    /// policy under another pedal mapping, so each setting has its own rows.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub env_overrides: Vec<String>,
    /// Reference policies: every environment setting they played under, the scenario's
    /// included. The file's name holds only the `env.*` sets; an experiment that finds the
    /// file checks it against its own settings (`check_reference_settings`), since another
    /// experiment in the same archive may have a base config with other ones.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub played_under: Option<EnvConfig>,
}

/// How far past eval.seed the episodes that judge a best policy start: it was chosen on
/// the in-training evaluations' episodes (eval.seed, eval.seed + 1, ...), so it is played
/// on others (`unseen_episodes`), and its number carries no selection bias.
const UNSEEN_SEED_OFFSET: u64 = 1_000_000;

/// `scenario` on episodes no in-training evaluation of `cfg`'s run played.
pub fn unseen_episodes(scenario: &Scenario, cfg: &Config) -> Scenario {
    Scenario { episode_seed: Some(cfg.eval.seed + UNSEEN_SEED_OFFSET), ..scenario.clone() }
}

pub fn result_path(run_dir: &Path, scenario: &Scenario) -> PathBuf {
    result_path_of(run_dir, Snapshot::Latest, scenario)
}

/// The final policy's results go to `eval/` (what reports read), the best one's to
/// `eval-best/`.
pub fn result_path_of(run_dir: &Path, snapshot: Snapshot, scenario: &Scenario) -> PathBuf {
    let folder = match snapshot {
        Snapshot::Latest => "eval",
        Snapshot::Best => "eval-best",
    };
    run_dir.join(folder).join(format!("{}.json", scenario.name()))
}

/// A policy that needs no training, evaluated with the paper's protocol beside the methods:
/// a method's return means something only above these (a learner that found a constant
/// action has found one of the first).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ReferencePolicy {
    /// The constant zero action (the robot holds still until it falls).
    Zero,
    /// Every action component uniform in [-1, 1], every step.
    Random,
}

impl ReferencePolicy {
    pub const ALL: [ReferencePolicy; 2] = [ReferencePolicy::Zero, ReferencePolicy::Random];

    /// The `algo` of its results, and the first part of their file names.
    pub fn name(self) -> &'static str {
        match self {
            ReferencePolicy::Zero => "zero",
            ReferencePolicy::Random => "random",
        }
    }

    /// The reference a result's `algo` names, if it is one.
    pub fn of_name(name: &str) -> Option<ReferencePolicy> {
        ReferencePolicy::ALL.into_iter().find(|p| p.name() == name)
    }

    /// Its row label in reports.
    pub fn label(self) -> &'static str {
        match self {
            ReferencePolicy::Zero => "zero action (reference)",
            ReferencePolicy::Random => "uniform random (reference)",
        }
    }
}

/// The `env.*` entries of a `section.key=value` list (a method's `set`, `adrl eval --set`)
/// as `key=value` without the section and quotes, one per key (the last wins), sorted: the
/// environment settings a reference policy's rows are labelled and filed by. The task and
/// the observation noise and views are left out: the file name has the task, the scenario
/// sets the rest, and a reference policy looks at no camera.
pub fn env_overrides(sets: &[String]) -> Vec<String> {
    let named_elsewhere = ["task", "env_noise_var", "perturbed_view_var", "perturbed_view", "irrelevant_views"];
    let mut by_key = std::collections::BTreeMap::new();
    for s in sets {
        if let Some((key, value)) = s.trim().strip_prefix("env.").and_then(|kv| kv.split_once('='))
            && !named_elsewhere.contains(&key.trim())
        {
            by_key.insert(key.trim().to_string(), value.trim().trim_matches('"').to_string());
        }
    }
    by_key.into_iter().map(|(k, v)| format!("{k}={v}")).collect()
}

/// Where a reference policy's results under `scenario` and `env_overrides` go:
/// `<dir>/reference/<policy>-<task>-<scenario>[-<overrides>].json`.
pub fn reference_path(
    dir: &Path,
    policy: ReferencePolicy,
    task: Task,
    scenario: &Scenario,
    env_overrides: &[String],
) -> PathBuf {
    let mut name = format!("{}-{}-{}", policy.name(), task.name(), scenario.name());
    if !env_overrides.is_empty() {
        let settings = env_overrides.join("+").replace('=', "-");
        let safe = |c: char| if c.is_ascii_alphanumeric() || "_-.+".contains(c) { c } else { '_' };
        name = format!("{name}-{}", settings.chars().map(safe).collect::<String>());
    }
    dir.join("reference").join(format!("{name}.json"))
}

/// The environment a reference policy plays `scenario` in under `cfg`.
pub fn reference_settings(cfg: &Config, scenario: &Scenario) -> Result<EnvConfig> {
    Ok(scenario_config(cfg, scenario)?.env)
}

/// A reference file found at `path` is this experiment's only if it played under `wanted`
/// (files from before `played_under` was kept are taken as they are). Otherwise two
/// experiments share an archive with different base settings, and one would read the
/// other's rows: said in one line, with the settings that differ and the fix.
pub fn check_reference_settings(found: &EvalResult, wanted: &EnvConfig, path: &Path) -> Result<()> {
    let Some(played) = &found.played_under else { return Ok(()) };
    if played == wanted {
        return Ok(());
    }
    let (a, b) = (serde_json::to_value(played)?, serde_json::to_value(wanted)?);
    let differ: Vec<String> = match (a.as_object(), b.as_object()) {
        (Some(a), Some(b)) => b
            .iter()
            .filter(|(k, v)| a.get(*k) != Some(*v))
            .map(|(k, v)| format!("env.{k} {} here, {} there", v, a.get(k).unwrap_or(&serde_json::Value::Null)))
            .collect(),
        _ => Vec::new(),
    };
    bail!(
        "{} was played under other settings than this experiment's ({}): experiments that share an \
         archive with different base configs need their own `archive`, or the difference as an env.* `set`",
        path.display(),
        differ.join(", ")
    )
}

/// `cfg` with `scenario`'s noise, views and track: the conditions an evaluation plays in.
fn scenario_config(cfg: &Config, scenario: &Scenario) -> Result<Config> {
    let mut cfg = cfg.clone();
    cfg.env.env_noise_var = scenario.env_noise_var;
    cfg.env.perturbed_view_var = scenario.perturbed_view_var;
    cfg.env.perturbed_view = scenario.perturbed_view;
    cfg.env.irrelevant_views = scenario.irrelevant_views;
    if let Some(t) = scenario.track {
        if cfg.env.task != Task::CarTrack {
            bail!("--track {t}: only car-track has tracks; this run trained on {}", cfg.env.task.name());
        }
        if t >= car::TRACKS {
            bail!("--track {t}: car-track has tracks 0..{} (5 is the test track)", car::TRACKS);
        }
        cfg.eval.track = Some(t);
    }
    if let Some(seed) = scenario.episode_seed {
        cfg.eval.seed = seed;
    }
    cfg.env = cfg.eval.env(&cfg.env);
    Ok(cfg)
}

/// Evaluate a reference policy in `cfg`'s task and environment settings under `scenario`
/// (the same episodes, seeds and figures as a trained run's evaluation) and write its
/// result under `dir` (`reference_path`). It looks at no camera, so nothing is rendered and
/// observation noise cannot change its episodes: its rows are the same in every scenario.
/// `env_overrides` names what `cfg` changes from the base settings (`env_overrides`).
pub fn evaluate_reference(
    cfg: &Config,
    policy: ReferencePolicy,
    dir: &Path,
    scenario: &Scenario,
    episodes: Option<usize>,
    env_overrides: &[String],
) -> Result<EvalResult> {
    let cfg = scenario_config(cfg, scenario)?;
    let n = episodes.unwrap_or(cfg.eval.episodes);
    let mut env = MultiViewEnv::new(&cfg, &[]).context("building the evaluation environment")?;
    let dim = env.action_dim();
    let rng = RefCell::new(StdRng::seed_from_u64(cfg.eval.seed ^ 0x7a4d_0a55));
    let act = |_: &[Vec<f32>]| -> (Vec<f32>, Vec<f64>) {
        let a = match policy {
            ReferencePolicy::Zero => vec![0.0; dim],
            ReferencePolicy::Random => {
                let mut a = vec![0.0; dim];
                adrl_common::exploration::uniform_fill(&mut a, &mut *rng.borrow_mut());
                a
            }
        };
        (a, Vec::new())
    };
    let (results, stats) = play_episodes(&mut env, n, cfg.eval.seed, 0, &act, |_| {})?;
    let col = |f: fn(&EpisodeResult) -> f64| mean_std(&results.iter().map(f).collect::<Vec<_>>()).0;
    let result = EvalResult {
        run: format!("reference-{}", policy.name()),
        algo: policy.name().to_string(),
        task: cfg.env.task.name().to_string(),
        actors: 0,
        seed: cfg.eval.seed,
        scenario: scenario.clone(),
        mean_return: col(|r| r.ret),
        mean_time: col(|r| r.time),
        mean_distance: col(|r| r.distance),
        episodes: results,
        attention: Vec::new(),
        saturated_actions: stats.saturated_actions,
        actions: stats.per_component,
        chosen_at: None,
        env_overrides: env_overrides.to_vec(),
        played_under: Some(cfg.env.clone()),
    };
    write_result(&reference_path(dir, policy, cfg.env.task, scenario, env_overrides), &result)?;
    Ok(result)
}

/// Write an evaluation result atomically (a reader never sees half a file).
fn write_result(path: &Path, result: &EvalResult) -> Result<()> {
    std::fs::create_dir_all(path.parent().expect("a result file has a folder"))?;
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(result)?)?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))
}

/// Evaluate a run's policy (`TrainedPolicy::load`, loaded once for any number of
/// scenarios) under `scenario` and write its result file.
pub fn evaluate(
    policy: &TrainedPolicy,
    run_dir: &Path,
    scenario: &Scenario,
    episodes: Option<usize>,
) -> Result<EvalResult> {
    let cameras = policy.cameras();
    if scenario.irrelevant_views >= cameras.len() {
        bail!(
            "--irrelevant-views {} leaves no relevant camera: {} uses {} camera(s); use 0..{}",
            scenario.irrelevant_views,
            policy.cfg.run.algo.name(),
            cameras.len(),
            cameras.len() - 1
        );
    }
    if let Some(v) = scenario.perturbed_view
        && v >= cameras.len().min(MAX_VIEWS)
    {
        bail!("--perturbed-view {v}: the policy sees cameras 0..{}", cameras.len());
    }
    let cfg = scenario_config(&policy.cfg, scenario)?;
    let n = episodes.unwrap_or(cfg.eval.episodes);
    let mut env = MultiViewEnv::new(&cfg, &cameras).context("building the evaluation environment")?;
    let name = run_dir.file_name().and_then(|s| s.to_str()).unwrap_or("run").to_string();
    let which = if policy.snapshot == Snapshot::Best { " (its best in-training policy)" } else { "" };
    eprintln!(
        "eval {name}: {}{which} on {}, {n} episodes, scenario {}",
        cfg.run.algo.label(),
        cfg.env.task.name(),
        scenario.name()
    );
    let t0 = std::time::Instant::now();
    let (results, stats) =
        play_episodes(&mut env, n, cfg.eval.seed, cameras.len(), &|obs: &[Vec<f32>]| policy.act(obs), |done| {
            if done.len() % 10 == 0 || done.len() == n {
                let (m, _) = mean_std(&done.iter().map(|r| r.ret).collect::<Vec<_>>());
                eprintln!(
                    "eval {name}: {}/{n} episodes, mean return {m:.2}, {:.0} s",
                    done.len(),
                    t0.elapsed().as_secs_f64()
                );
            }
        })?;
    let col = |f: fn(&EpisodeResult) -> f64| mean_std(&results.iter().map(f).collect::<Vec<_>>()).0;
    let result = EvalResult {
        run: name,
        algo: cfg.run.algo.name().to_string(),
        task: cfg.env.task.name().to_string(),
        actors: cfg.run.actors,
        seed: cfg.run.seed,
        scenario: scenario.clone(),
        mean_return: col(|r| r.ret),
        mean_time: col(|r| r.time),
        mean_distance: col(|r| r.distance),
        episodes: results,
        attention: stats.attention,
        saturated_actions: stats.saturated_actions,
        actions: stats.per_component,
        chosen_at: (policy.snapshot == Snapshot::Best).then(|| checkpoint::best_so_far(run_dir)).flatten(),
        env_overrides: Vec::new(),
        played_under: None,
    };
    write_result(&result_path_of(run_dir, policy.snapshot, scenario), &result)?;
    Ok(result)
}

pub fn run(args: EvalArgs) -> Result<()> {
    let trained = match (&args.run_dir, args.policy) {
        (Some(dir), None) if args.best => {
            let best = checkpoint::best_so_far(dir).with_context(|| {
                format!("{} has no best policy (best/); evaluate its final one without --best", dir.display())
            })?;
            eprintln!(
                "eval: the best in-training evaluation's policy, at step {} (return {:.1}, {:.1} m over {} episodes)",
                best.env_steps, best.mean_return, best.mean_distance, best.episodes
            );
            Some(TrainedPolicy::load(dir, Snapshot::Best)?)
        }
        (Some(dir), None) => Some(TrainedPolicy::load(dir, Snapshot::Latest)?),
        _ => None,
    };
    let cfg = match &trained {
        Some(p) => p.cfg.clone(),
        None => {
            let mut ov = args.overrides.clone();
            if let Some(t) = &args.task {
                let task = Task::parse(t).map_err(|e| anyhow::anyhow!("--task: {e}"))?;
                ov.push(format!("env.task=\"{}\"", task.name()));
            }
            Config::load(args.config.as_deref(), &ov)?
        }
    };
    let scenario = Scenario {
        env_noise_var: args.env_noise.unwrap_or(cfg.eval.env_noise_var),
        perturbed_view_var: args.perturbed_var,
        perturbed_view: args.perturbed_view,
        irrelevant_views: args.irrelevant_views,
        track: args.track,
        episode_seed: args.seed,
    };
    if scenario.env_noise_var < 0.0 || scenario.perturbed_view_var < 0.0 {
        bail!("--env-noise and --perturbed-var are variances: use values >= 0");
    }
    let (r, path) = match (&trained, &args.run_dir, args.policy) {
        (Some(policy), Some(dir), _) => {
            (evaluate(policy, dir, &scenario, args.episodes)?, result_path_of(dir, policy.snapshot, &scenario))
        }
        (_, _, Some(p)) => {
            // Filed beside, not over, the base settings' rows when --set changes the task.
            let settings = env_overrides(&args.overrides);
            (
                evaluate_reference(&cfg, p, &args.out, &scenario, args.episodes, &settings)?,
                reference_path(&args.out, p, cfg.env.task, &scenario, &settings),
            )
        }
        _ => bail!("give a run folder, or --policy zero|random for a reference policy"),
    };
    // The result's path ends the last line: scripts and tests read it there.
    let pct = |v: &[f64]| v.iter().map(|x| format!("{:.0}%", 100.0 * x)).collect::<Vec<_>>().join(", ");
    let means = r.actions.mean.iter().map(|x| format!("{x:+.2}")).collect::<Vec<_>>().join(", ");
    println!(
        "{} {}: actions per component: mean [{means}], at +1 [{}], at -1 [{}]",
        r.algo,
        r.scenario.name(),
        pct(&r.actions.at_upper),
        pct(&r.actions.at_lower)
    );
    let (t, td) = mean_std(&r.episodes.iter().map(|e| e.time).collect::<Vec<_>>());
    let (d, dd) = mean_std(&r.episodes.iter().map(|e| e.distance).collect::<Vec<_>>());
    println!(
        "{} {}: return {:.2}, time {t:.2} +- {td:.2} s, distance {d:.2} +- {dd:.2} m over {} episodes, {:.0}% of actions at the bounds; {}",
        r.algo,
        r.scenario.name(),
        r.mean_return,
        r.episodes.len(),
        100.0 * r.saturated_actions,
        path.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn env_overrides_keep_the_environment_keys_one_per_key_without_quotes() {
        let sets =
            ["env.car_pedals=\"shifted\"", "ddpg.tau=0.01", " env.car_pedals = \"rectified\"", "env.frame_stack=2"];
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        assert_eq!(env_overrides(&sets), ["car_pedals=rectified", "frame_stack=2"]);
        assert!(env_overrides(&["returns.gamma=0.995".to_string()]).is_empty());
        // The task and the scenario's noise are named elsewhere.
        let named_elsewhere = ["env.task=\"car-track\"", "env.env_noise_var=0.0", "env.action_repeat=2"];
        assert_eq!(env_overrides(&named_elsewhere.map(String::from)), ["action_repeat=2"]);
    }

    #[test]
    fn a_setting_files_its_reference_rows_beside_the_base_ones() {
        let s = Scenario {
            env_noise_var: 0.0,
            perturbed_view_var: 0.0,
            perturbed_view: None,
            irrelevant_views: 0,
            track: None,
            episode_seed: None,
        };
        let dir = Path::new("r");
        let base = reference_path(dir, ReferencePolicy::Zero, Task::CarTrack, &s, &[]);
        assert_eq!(base, dir.join("reference").join(format!("zero-car-track-{}.json", s.name())));
        let setting = ["car_pedals=one-axis".to_string(), "track=5".to_string()];
        let other = reference_path(dir, ReferencePolicy::Zero, Task::CarTrack, &s, &setting);
        assert_eq!(
            other.file_name().unwrap().to_str().unwrap(),
            format!("zero-car-track-{}-car_pedals-one-axis+track-5.json", s.name())
        );
    }
}
