//! `adrl experiment FILE`: run one of the paper's experiments end to end: train every
//! (method, task, seed) through the real multi-process system (`adrl train`), evaluate each
//! run under the experiment's scenarios (`adrl eval`), and write the report (`adrl
//! report`). Finished runs and existing evaluations are reused, an interrupted run is
//! resumed, so the command can be stopped and started again; runs are shared between
//! experiments that name the same `out_dir` and settings.

use std::path::{Path, PathBuf};

use adrl_common::config::{Algo, Config, Task};
use adrl_learner::checkpoint::Snapshot;
use anyhow::{Context, Result, bail};
use serde::Deserialize;

use crate::eval::{self, EvalResult, Scenario};

mod pace;

#[derive(clap::Args, Debug)]
pub struct ExperimentArgs {
    /// The experiment file (configs/experiments/*.toml).
    pub file: PathBuf,
    /// Print the runs and evaluations it would do, and stop.
    #[arg(long)]
    pub dry_run: bool,
    /// Run only these of the file's seeds (e.g. `--seeds 2,3`), in the file's order; the
    /// report then covers them alone.
    #[arg(long, value_delimiter = ',')]
    pub seeds: Vec<u64>,
}

/// An experiment file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Experiment {
    pub name: String,
    /// Base config of every run (absent: the embedded CPU default).
    #[serde(default)]
    pub config: Option<PathBuf>,
    /// Runs go to `<out_dir>/<run id>`, the report to `<out_dir>/reports/<name>/`.
    pub out_dir: PathBuf,
    /// Each finished, evaluated run's results (config, summary, learning curves and
    /// evaluations; no networks, no replay) are copied to `<archive>/<run id>/`. A run found
    /// there with every evaluation the plan asks of it is not trained again, so an
    /// experiment of many hours goes on across machines whose `out_dir` is gone: commit it.
    #[serde(default)]
    pub archive: Option<PathBuf>,
    pub tasks: Vec<Task>,
    pub seeds: Vec<u64>,
    /// `section.key=value` overrides for every run.
    #[serde(default)]
    pub set: Vec<String>,
    /// `section.key=value` overrides for every run of one task, after `set` (e.g. a longer
    /// episode for Car-Track, whose lap takes ~40 s where a hopper's episode is 20 s).
    #[serde(default)]
    pub task_set: std::collections::BTreeMap<Task, Vec<String>>,
    /// Evaluation episodes (absent: the config's eval.episodes).
    #[serde(default)]
    pub eval_episodes: Option<usize>,
    pub methods: Vec<Method>,
    pub scenarios: Vec<ScenarioSpec>,
    /// The scenario Table 1 reads (default noise0.01).
    #[serde(default)]
    pub table1_scenario: Option<String>,
    /// Train every method once per scenario, under that scenario's noise and irrelevant
    /// views, and evaluate it under the same (the paper's Table 2); otherwise every run
    /// trains clean and is evaluated under every scenario that applies to it.
    #[serde(default)]
    pub train_under_scenarios: bool,
    /// Why this file no longer trains: it is kept beside its archive as the record of how
    /// those runs were made, on code or settings that have changed since (`adrl report` on
    /// the archive still reads them).
    #[serde(default)]
    pub superseded: Option<String>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Method {
    pub algo: Algo,
    /// Views / actor processes (absent: the config's run.actors; DDPG: 1).
    #[serde(default)]
    pub actors: Option<usize>,
    /// `section.key=value` overrides for this method's runs, after the preset's.
    #[serde(default)]
    pub set: Vec<String>,
    /// Settings shared between experiment files: `configs/presets/<name>.toml`'s `set`,
    /// applied before this method's own (one source for, e.g., the ladder's ADRL settings
    /// that every keypoint table runs).
    #[serde(default)]
    pub preset: Option<String>,
    /// A name for this method's `set` (`run.variant`): an ablation or control beside the
    /// method itself, e.g. "eps0.1". It joins the run id and the report's label.
    #[serde(default)]
    pub variant: Option<String>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioSpec {
    pub env_noise_var: f64,
    #[serde(default)]
    pub perturbed_view_var: f64,
    #[serde(default)]
    pub perturbed_view: Option<usize>,
    #[serde(default)]
    pub irrelevant_views: usize,
    /// Only these methods are evaluated under it (absent: all).
    #[serde(default)]
    pub algos: Option<Vec<Algo>>,
    /// ... with this many views (absent: any).
    #[serde(default)]
    pub actors: Option<usize>,
}

/// A preset file (`configs/presets/<name>.toml`): overrides that several experiment
/// files' methods share.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct Preset {
    set: Vec<String>,
}

impl Preset {
    fn load(repository: &Path, name: &str, experiment: &Path) -> Result<Preset> {
        let path = repository.join("configs/presets").join(format!("{name}.toml"));
        let text = std::fs::read_to_string(&path).map_err(|e| {
            anyhow::anyhow!(
                "experiment file {}: preset \"{name}\" cannot be read ({}: {e}); name a file of configs/presets/ without .toml",
                experiment.display(),
                path.display()
            )
        })?;
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("preset {}: {}", path.display(), e.message().trim()))
    }
}

/// One training run of the plan.
#[derive(Debug, Clone)]
pub struct PlannedRun {
    pub run_id: String,
    pub dir: PathBuf,
    /// The run's whole config, handed to `adrl train` as its file.
    pub config: Config,
    pub scenarios: Vec<Scenario>,
}

impl Experiment {
    /// Load an experiment file. Its relative `config` and `out_dir` are the repository's
    /// paths (the file's folder's nearest ancestor with `configs/` and `Cargo.toml`; the
    /// file's own folder if there is none), so it runs from any working folder.
    pub fn load(path: &Path) -> Result<Experiment> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("cannot read experiment file {}", path.display()))?;
        let mut e: Experiment = toml::from_str(&text).map_err(|err| {
            anyhow::anyhow!("experiment file {}: {} (see configs/experiments/)", path.display(), err.message().trim())
        })?;
        if e.methods.is_empty() || e.tasks.is_empty() || e.seeds.is_empty() || e.scenarios.is_empty() {
            bail!("experiment file {}: methods, tasks, seeds and scenarios must not be empty", path.display());
        }
        if let Some(t) = e.task_set.keys().find(|t| !e.tasks.contains(t)) {
            bail!(
                "experiment file {}: task_set has {}, which is not one of its tasks; add it to tasks or remove it",
                path.display(),
                t.name()
            );
        }
        let base = repository_of(path);
        // A preset's settings come first, so the method's own `set` can change them.
        for m in &mut e.methods {
            if let Some(name) = &m.preset {
                m.set = Preset::load(&base, name, path)?.set.into_iter().chain(std::mem::take(&mut m.set)).collect();
            }
        }
        if let Some(c) = &e.config
            && c.is_relative()
        {
            e.config = Some(base.join(c));
        }
        if e.out_dir.is_relative() {
            e.out_dir = base.join(&e.out_dir);
        }
        if let Some(a) = &e.archive
            && a.is_relative()
        {
            e.archive = Some(base.join(a));
        }
        if let Some(c) = &e.config
            && !c.exists()
        {
            bail!(
                "experiment file {}: config {} does not exist; give it relative to the repository root",
                path.display(),
                c.display()
            );
        }
        Ok(e)
    }

    /// Keep only `seeds` (all of them when empty); a seed the file does not list is refused,
    /// since its runs would be named like the file's but planned by no one.
    pub fn keep_seeds(&mut self, seeds: &[u64]) -> Result<()> {
        if let Some(s) = seeds.iter().find(|s| !self.seeds.contains(s)) {
            bail!(
                "experiment {}: --seeds {s} is not one of the file's seeds {:?}; add it to the file's seeds",
                self.name,
                self.seeds
            );
        }
        if !seeds.is_empty() {
            self.seeds.retain(|s| seeds.contains(s));
        }
        Ok(())
    }

    /// Every run, with its resolved config (so a bad override fails before anything runs).
    pub fn plan(&self) -> Result<Vec<PlannedRun>> {
        let mut out = Vec::new();
        // Under train_under_scenarios, each scenario is one more variant of every method.
        let variants: Vec<Option<&ScenarioSpec>> =
            if self.train_under_scenarios { self.scenarios.iter().map(Some).collect() } else { vec![None] };
        // Seeds outermost: an experiment stopped part-way (they take hours here) has one seed
        // of every method and task before it has a second seed of any.
        for &seed in &self.seeds {
            for m in &self.methods {
                for &variant in &variants {
                    for &task in &self.tasks {
                        if let Some(p) = self.planned(m, variant, task, seed)? {
                            // Two methods of one algorithm would share a run folder, and the
                            // second would silently reuse the first's results.
                            if out.iter().any(|q: &PlannedRun| q.run_id == p.run_id) {
                                bail!(
                                    "experiment {}: two methods make the same run {}; give each {} method but one a \
                                     `variant` name (it joins the run id)",
                                    self.name,
                                    p.run_id,
                                    m.algo.name()
                                );
                            }
                            out.push(p);
                        }
                    }
                }
            }
        }
        Ok(out)
    }

    /// One run of the plan; None where a scenario-trained variant does not apply to the method.
    fn planned(&self, m: &Method, variant: Option<&ScenarioSpec>, task: Task, seed: u64) -> Result<Option<PlannedRun>> {
        let context = || format!("experiment {}: method {} on {}", self.name, m.algo.name(), task.name());
        let mut config = Config::load(self.config.as_deref(), &[]).with_context(context)?;
        config.run.out_dir = self.out_dir.clone();
        config.run.algo = m.algo;
        config.env.task = task;
        config.run.seed = seed;
        if let Some(n) = m.actors.or((m.algo == Algo::Ddpg).then_some(1)) {
            config.run.actors = n;
        }
        // The file's `set` lists may change any of the above, in this order.
        let sets: Vec<String> =
            self.set.iter().chain(self.task_set.get(&task).into_iter().flatten()).chain(&m.set).cloned().collect();
        let mut config = config.with_overrides(&sets, &format!("experiment {}", self.name)).with_context(context)?;
        if let Some(v) = &m.variant {
            config.run.variant = v.clone();
        }
        if let Some(s) = variant {
            config.env.env_noise_var = s.env_noise_var;
            config.env.perturbed_view_var = s.perturbed_view_var;
            config.env.irrelevant_views = s.irrelevant_views;
            config.env.perturbed_view = s.perturbed_view.or(config.env.perturbed_view);
        }
        config.validate().map_err(|e| anyhow::anyhow!("{}: {e}", context()))?;
        let n = config.run.actors;
        let method = match config.run.variant.as_str() {
            "" => m.algo.name().to_string(),
            v => format!("{}-{v}", m.algo.name()),
        };
        let applies =
            |s: &&ScenarioSpec| s.algos.as_ref().is_none_or(|a| a.contains(&m.algo)) && s.actors.is_none_or(|k| k == n);
        let as_scenario = |s: &ScenarioSpec| Scenario {
            env_noise_var: s.env_noise_var,
            perturbed_view_var: s.perturbed_view_var,
            perturbed_view: s.perturbed_view,
            irrelevant_views: s.irrelevant_views,
            track: None,
            episode_seed: None,
        };
        let (run_id, scenarios) = match variant {
            Some(s) if !applies(&s) => return Ok(None),
            Some(s) => (
                format!("{method}-n{n}-{}-s{seed}-trained-{}", task.name(), as_scenario(s).name()),
                vec![as_scenario(s)],
            ),
            None => (
                format!("{method}-n{n}-{}-s{seed}", task.name()),
                self.scenarios.iter().filter(applies).map(as_scenario).collect(),
            ),
        };
        Ok(Some(PlannedRun { dir: self.out_dir.join(&run_id), run_id, config, scenarios }))
    }
}

impl Experiment {
    /// The reference policies (zero action, uniform random) on every task under every
    /// scenario of the plan, in the experiment's environment settings (its base config,
    /// `set` and the task's `task_set`) and again under each method's own `env.*` settings,
    /// with its evaluation episodes: read from `<archive or out_dir>/reference/`, and
    /// evaluated where missing (physics only, a second or two each).
    fn reference_evaluations(&self, plan: &[PlannedRun]) -> Result<Vec<EvalResult>> {
        let dir = self.archive.as_ref().unwrap_or(&self.out_dir);
        let mut scenarios: Vec<&Scenario> = Vec::new();
        for s in plan.iter().flat_map(|p| p.scenarios.iter()) {
            if !scenarios.contains(&s) {
                scenarios.push(s);
            }
        }
        // The base settings, then each method's own environment settings (its `env.*` set).
        let mut settings: Vec<Vec<String>> = vec![Vec::new()];
        for m in &self.methods {
            let raw: Vec<String> = m.set.iter().filter(|s| s.trim().starts_with("env.")).cloned().collect();
            if !settings.iter().any(|r| eval::env_overrides(r) == eval::env_overrides(&raw)) {
                settings.push(raw);
            }
        }
        let mut out = Vec::new();
        for &task in &self.tasks {
            for raw in &settings {
                let mut ov = self.set.clone();
                ov.push(format!("env.task=\"{}\"", task.name()));
                // The task's own settings (episode length, action repeat), as its runs have them.
                ov.extend(self.task_set.get(&task).into_iter().flatten().cloned());
                ov.extend(raw.iter().cloned());
                // Filed and labelled by every env.* setting it plays under, the file's and the
                // task's too: experiments that share an archive share its reference files, and
                // one whose file sets the pedals must not read another's rows.
                let named = &eval::env_overrides(&ov[..]);
                let cfg = Config::load(self.config.as_deref(), &ov)
                    .with_context(|| format!("experiment {}: the reference policies on {}", self.name, task.name()))?;
                let wanted = self.eval_episodes.unwrap_or(cfg.eval.episodes);
                for s in &scenarios {
                    let played = eval::reference_settings(&cfg, s)?;
                    for policy in eval::ReferencePolicy::ALL {
                        let path = eval::reference_path(dir, policy, task, s, named);
                        let known =
                            std::fs::read(&path).ok().and_then(|b| serde_json::from_slice::<EvalResult>(&b).ok());
                        match known.filter(|r| r.episodes.len() == wanted) {
                            Some(r) => {
                                eval::check_reference_settings(&r, &played, &path)?;
                                out.push(r)
                            }
                            None => out.push(eval::evaluate_reference(&cfg, policy, dir, s, Some(wanted), named)?),
                        }
                    }
                }
            }
        }
        Ok(out)
    }
}

/// The folder an experiment file's relative paths start from (see `Experiment::load`).
fn repository_of(file: &Path) -> PathBuf {
    let dir = std::fs::canonicalize(file).ok().and_then(|f| f.parent().map(Path::to_path_buf)).unwrap_or_default();
    dir.ancestors()
        .find(|d| d.join("configs").is_dir() && d.join("Cargo.toml").is_file())
        .map(Path::to_path_buf)
        .unwrap_or(dir)
}

fn finished(dir: &Path) -> bool {
    std::fs::read(dir.join("summary.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .is_some_and(|s| s["finished"] == true)
}

/// The plan's evaluations of `p` that have no result file in `dir` (its folder or archive).
fn missing_evaluations<'a>(dir: &Path, p: &'a PlannedRun) -> Vec<&'a Scenario> {
    p.scenarios.iter().filter(|s| !eval::result_path(dir, s).exists()).collect()
}

/// A run of the same id from another experiment (or an archive) is reused only if it is
/// the same run.
fn same_run(dir: &Path, p: &PlannedRun, experiment: &str) -> Result<()> {
    let saved = dir.join("config.toml");
    if saved.exists() {
        let existing = Config::load_run(dir)?;
        if let Some(key) = existing.learning_difference(&p.config) {
            bail!(
                "{} holds a run with another config than experiment {experiment} asks for ({key}); use another out_dir or archive, or delete it",
                dir.display(),
            );
        }
    }
    Ok(())
}

/// The results of finished runs, kept apart from their networks and replay.
mod archive {
    use super::*;
    pub use crate::archive::store;

    /// The archive holds the finished run and every evaluation the plan asks of it.
    pub fn holds_all(dir: &Path, p: &PlannedRun) -> bool {
        finished(dir) && missing_evaluations(dir, p).is_empty()
    }
}

pub fn run(args: ExperimentArgs) -> Result<()> {
    let mut exp = Experiment::load(&args.file)?;
    exp.keep_seeds(&args.seeds)?;
    let plan = exp.plan()?;
    let evals: usize = plan.iter().map(|p| p.scenarios.len()).sum();
    println!(
        "[experiment] {}: {} runs, {evals} evaluations; runs in {}; {}",
        exp.name,
        plan.len(),
        exp.out_dir.display(),
        time_left(&exp, &plan)
    );
    if args.dry_run {
        print_plan(&exp, &plan);
        return Ok(());
    }
    if let Some(why) = &exp.superseded {
        let archive = exp.archive.as_ref().map_or("its archive".to_string(), |a| a.display().to_string());
        bail!(
            "experiment {} is superseded ({why}); it is kept as the record of {archive}: `adrl report` reads it",
            exp.name
        );
    }
    // Ctrl-C reaches the training child too (same process group); it writes its final
    // checkpoint. Wait for it, then stop: the next start resumes that run.
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, std::sync::atomic::Ordering::SeqCst))
        .context("cannot install the Ctrl-C handler")?;
    let stopped = || stop.load(std::sync::atomic::Ordering::SeqCst);
    let t0 = std::time::Instant::now();
    // Where each run's results are read from for the report: its folder, or its archive.
    let mut results: Vec<PathBuf> = Vec::with_capacity(plan.len());
    for (i, p) in plan.iter().enumerate() {
        if stopped() {
            bail!("experiment {} stopped by Ctrl-C after {i} runs; start it again to go on", exp.name);
        }
        // Timed only where it is printed: before a training.
        let left = needs_training(&exp, p).then(|| time_left(&exp, &plan[i..]));
        let at = Progress { index: i, of: plan.len(), since: t0, left };
        results.push(run_one(&exp, p, &at, &stopped)?);
    }
    let runs: Vec<crate::report::RunInfo> =
        results.iter().map(|d| crate::report::load_run(d)).collect::<Result<_>>()?;
    let references = exp.reference_evaluations(&plan)?;
    let out = exp.out_dir.join("reports").join(&exp.name);
    let table1 = exp.table1_scenario.as_deref().unwrap_or("noise0.01");
    let md = crate::report::write_report(&runs, &references, &out, table1)?;
    println!("[experiment] {} done in {:.0} s; report: {}", exp.name, t0.elapsed().as_secs_f64(), md.display());
    Ok(())
}

/// `--dry-run`: each planned run, its evaluations, and whether it is done.
fn print_plan(exp: &Experiment, plan: &[PlannedRun]) {
    for p in plan {
        let names: Vec<String> = p.scenarios.iter().map(|s| s.name()).collect();
        let done = if finished(&p.dir) && missing_evaluations(&p.dir, p).is_empty() {
            " (done)"
        } else if !p.dir.exists() && wholly_archived(exp, p) {
            " (done, in the archive)"
        } else {
            ""
        };
        println!("  {} -> eval {}{done}", p.run_id, names.join(", "));
    }
}

/// Where a run is in the experiment, for its progress lines.
struct Progress {
    index: usize,
    of: usize,
    since: std::time::Instant,
    /// The training of this run and the rest, if this run is to be trained.
    left: Option<pace::TimeLeft>,
}

/// The training `plan` still needs, timed by the finished runs in the experiment's folder
/// and archive.
fn time_left(exp: &Experiment, plan: &[PlannedRun]) -> pace::TimeLeft {
    let mut folders = vec![exp.out_dir.as_path()];
    folders.extend(exp.archive.as_deref());
    let to_train = plan.iter().filter(|p| needs_training(exp, p)).map(|p| &p.config);
    pace::Pace::measure(&folders).time_left(to_train)
}

/// Whether `run_one` will train `p`: it is neither finished in its folder nor wholly in
/// the archive.
fn needs_training(exp: &Experiment, p: &PlannedRun) -> bool {
    let only_in_archive = !p.dir.exists() && wholly_archived(exp, p);
    !(finished(&p.dir) || only_in_archive)
}

/// The experiment's archive holds run `p` finished, with every evaluation asked of it.
fn wholly_archived(exp: &Experiment, p: &PlannedRun) -> bool {
    exp.archive.as_ref().is_some_and(|a| archive::holds_all(&a.join(&p.run_id), p))
}

/// One planned run, trained (or resumed) and evaluated unless its folder or the archive
/// already holds it: the folder its results are read from.
fn run_one(exp: &Experiment, p: &PlannedRun, at: &Progress, stopped: &dyn Fn() -> bool) -> Result<PathBuf> {
    let archived = exp.archive.as_ref().map(|a| a.join(&p.run_id));
    if let Some(a) = &archived {
        same_run(a, p, &exp.name)?;
    }
    if !p.dir.exists()
        && wholly_archived(exp, p)
        && let Some(a) = &archived
    {
        println!("[experiment] {}/{} {}: archived in {}", at.index + 1, at.of, p.run_id, a.display());
        return Ok(a.clone());
    }
    same_run(&p.dir, p, &exp.name)?;
    if !p.dir.exists()
        && let Some(a) = archived.as_ref().filter(|a| finished(a))
    {
        // Its networks are not archived: a new evaluation needs them trained again.
        println!(
            "[experiment] {} is archived in {} without every evaluation asked of it: training it again",
            p.run_id,
            a.display()
        );
    }
    if !finished(&p.dir) {
        train(exp, p, at, stopped)?;
    }
    evaluate_where_missing(exp, p, Snapshot::Latest, p.scenarios.clone())?;
    // The best in-training policy too (if the run's build kept one), on unseen episodes:
    // beside the paper's final policy, what the run could do at its best.
    if adrl_learner::checkpoint::best_so_far(&p.dir).is_some() {
        let unseen = p.scenarios.iter().map(|s| eval::unseen_episodes(s, &p.config)).collect();
        evaluate_where_missing(exp, p, Snapshot::Best, unseen)?;
    }
    if let Some(a) = &archived {
        archive::store(&p.dir, a)?;
    }
    Ok(p.dir.clone())
}

/// Evaluate `snapshot` of run `p` under each of `scenarios` that has no result yet, its
/// networks loaded once for all of them.
fn evaluate_where_missing(
    exp: &Experiment,
    p: &PlannedRun,
    snapshot: Snapshot,
    scenarios: Vec<Scenario>,
) -> Result<()> {
    let missing: Vec<Scenario> =
        scenarios.into_iter().filter(|s| !eval::result_path_of(&p.dir, snapshot, s).exists()).collect();
    if missing.is_empty() {
        return Ok(());
    }
    let policy = adrl_learner::policy::TrainedPolicy::load(&p.dir, snapshot)?;
    for s in &missing {
        eval::evaluate(&policy, &p.dir, s, exp.eval_episodes)?;
    }
    Ok(())
}

/// Train run `p` to its end, or resume it from its checkpoint (`adrl train` as a child).
fn train(exp: &Experiment, p: &PlannedRun, at: &Progress, stopped: &dyn Fn() -> bool) -> Result<()> {
    let exe = std::env::current_exe().context("cannot find the adrl binary")?;
    let mut cmd = std::process::Command::new(&exe);
    cmd.arg("train");
    adrl_learner::checkpoint::recover_interrupted_swap(&p.dir);
    let resume = p.dir.join("checkpoint/COMPLETE").exists();
    // A new run is handed its whole config as a file, removed once the run has its own.
    let planned = exp.out_dir.join(format!(".{}.planned.toml", p.run_id));
    println!(
        "[experiment] {}/{} {} {} ({:.0} s so far{})",
        at.index + 1,
        at.of,
        if resume { "resume" } else { "train" },
        p.run_id,
        at.since.elapsed().as_secs_f64(),
        at.left.as_ref().map_or(String::new(), |l| format!("; {l}"))
    );
    if resume {
        cmd.arg("--resume").arg(&p.dir);
    } else {
        if p.dir.exists() {
            // Started but never checkpointed: nothing to keep.
            std::fs::remove_dir_all(&p.dir)?;
        }
        std::fs::create_dir_all(&exp.out_dir)?;
        std::fs::write(&planned, p.config.to_toml())?;
        cmd.arg("--config").arg(&planned).args(["--run-id", &p.run_id]);
    }
    let status = cmd.status().context("cannot start adrl train");
    if !resume {
        let _ = std::fs::remove_file(&planned);
    }
    let status = status?;
    if stopped() {
        bail!("experiment {} stopped by Ctrl-C during {}; start it again to resume", exp.name, p.run_id);
    }
    if !status.success() || !finished(&p.dir) {
        bail!(
            "training {} did not finish ({status}); see {}/logs, then rerun the experiment to resume it",
            p.run_id,
            p.dir.display()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The committed experiment files, `configs/experiments/*.toml`.
    fn experiment_files() -> Vec<PathBuf> {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/experiments");
        let files = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path());
        files.filter(|p| p.extension().is_some_and(|x| x == "toml")).collect()
    }

    #[test]
    fn every_experiment_file_parses_and_plans() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/experiments");
        let mut n = 0;
        for path in experiment_files() {
            // Base configs and out_dir are the repository's, wherever this runs from.
            let e = Experiment::load(&path).unwrap_or_else(|err| panic!("{err:#}"));
            assert!(e.out_dir.is_absolute() && e.out_dir.starts_with(dir.join("../..").canonicalize().unwrap()));
            let plan = e.plan().unwrap_or_else(|err| panic!("{}: {err:#}", path.display()));
            assert!(!plan.is_empty());
            assert!(plan.iter().all(|p| !p.scenarios.is_empty()), "{}: a run without evaluation", path.display());
            let seeds: Vec<u64> = plan.iter().map(|p| p.config.run.seed).collect();
            assert!(seeds.is_sorted(), "{}: every method's first seed runs before any second seed", path.display());
            n += 1;
        }
        assert!(n >= 6, "expected the paper-scale and CPU variants of three experiments, found {n}");
    }

    #[test]
    fn every_archived_run_an_experiment_file_plans_is_the_run_its_archive_holds() {
        // Editing a file (its sets, a preset) must not make it ask for other runs under the
        // ids its archive already holds: the experiment would stop on them hours in.
        let (mut checked, mut differ) = (0, Vec::new());
        for path in experiment_files() {
            let e = Experiment::load(&path).unwrap();
            let Some(archive) = e.archive.as_ref().filter(|_| e.superseded.is_none()) else { continue };
            for p in e.plan().unwrap() {
                let a = archive.join(&p.run_id);
                if a.join("config.toml").exists() {
                    if let Err(err) = same_run(&a, &p, &e.name) {
                        differ.push(format!("{}: {err:#}", path.display()));
                    }
                    checked += 1;
                }
            }
        }
        assert!(differ.is_empty(), "{} of {checked} archived runs differ:\n{}", differ.len(), differ.join("\n"));
        assert!(checked >= 20, "only {checked} archived runs found: are results/ and the files' archives in place?");
    }

    #[test]
    fn a_preset_comes_before_the_methods_own_settings_and_a_missing_one_is_named() {
        let repo = std::env::temp_dir().join(format!("adrl-preset-test-{}", std::process::id()));
        std::fs::create_dir_all(repo.join("configs/presets")).unwrap();
        std::fs::write(repo.join("Cargo.toml"), "").unwrap();
        std::fs::write(repo.join("configs/presets/p.toml"), "set = [\"adrl.eps_max=0.1\", \"adrl.eps_min=0.02\"]\n")
            .unwrap();
        let file = repo.join("configs/e.toml");
        let body = |method: &str| {
            format!(
                "name = \"p\"\nout_dir = \"runs-p\"\ntasks = [\"hopper-stairs\"]\nseeds = [1]\n\
                 [[scenarios]]\nenv_noise_var = 0.0\n[[methods]]\nalgo = \"adrl\"\n{method}"
            )
        };
        std::fs::write(&file, body("preset = \"p\"\nset = [\"adrl.eps_max=0.2\"]\n")).unwrap();
        let plan = Experiment::load(&file).unwrap().plan().unwrap();
        let a = &plan[0].config.adrl;
        assert_eq!((a.eps_max, a.eps_min), (0.2, 0.02), "the preset's eps_min, the method's own eps_max");
        std::fs::write(&file, body("preset = \"q\"\n")).unwrap();
        let err = format!("{:#}", Experiment::load(&file).unwrap_err());
        assert!(err.contains("preset \"q\" cannot be read") && err.contains("configs/presets/"), "{err}");
        std::fs::remove_dir_all(&repo).unwrap();
    }

    #[test]
    fn seeds_from_the_command_line_pick_from_the_files_and_refuse_others() {
        let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/experiments/ladder-l1.toml");
        let mut e = Experiment::load(&file).unwrap();
        assert_eq!(e.seeds, [1, 2, 3]);
        e.keep_seeds(&[]).unwrap();
        assert_eq!(e.seeds, [1, 2, 3], "no --seeds: every seed");
        e.keep_seeds(&[3, 2]).unwrap();
        assert_eq!(e.seeds, [2, 3], "the file's order");
        assert!(e.plan().unwrap().iter().all(|p| p.config.run.seed != 1));
        let err = format!("{:#}", e.keep_seeds(&[7]).unwrap_err());
        assert!(err.contains("--seeds 7 is not one of the file's seeds [2, 3]"), "{err}");
    }

    #[test]
    fn a_variant_names_its_runs_and_two_methods_with_one_run_id_are_refused() {
        let dir = std::env::temp_dir().join(format!("adrl-variant-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("e.toml");
        let head = "name = \"v\"\nout_dir = \"runs-v\"\ntasks = [\"hopper-stairs\"]\nseeds = [1]\n\
                    [[scenarios]]\nenv_noise_var = 0.01\n[[methods]]\nalgo = \"adrl\"\n";
        let control = "[[methods]]\nalgo = \"adrl\"\nvariant = \"eps0.1\"\nset = [\"adrl.eps_max=0.1\"]\n";
        std::fs::write(&file, format!("{head}{control}")).unwrap();
        let plan = Experiment::load(&file).unwrap().plan().unwrap();
        let ids: Vec<&str> = plan.iter().map(|p| p.run_id.as_str()).collect();
        assert_eq!(ids, ["adrl-n4-hopper-stairs-s1", "adrl-eps0.1-n4-hopper-stairs-s1"]);
        assert_eq!((plan[1].config.run.variant.as_str(), plan[1].config.adrl.eps_max), ("eps0.1", 0.1));
        assert_eq!(plan[0].config.run.variant, "");
        // Without the name the control would reuse the first method's folder and results.
        std::fs::write(&file, format!("{head}{}", control.replace("variant = \"eps0.1\"\n", ""))).unwrap();
        let err = format!("{:#}", Experiment::load(&file).unwrap().plan().unwrap_err());
        assert!(err.contains("same run adrl-n4-hopper-stairs-s1") && err.contains("`variant`"), "{err}");
        // A variant names folders.
        std::fs::write(&file, format!("{head}{}", control.replace("eps0.1\"\nset", "Eps 0.1\"\nset"))).unwrap();
        let err = format!("{:#}", Experiment::load(&file).unwrap().plan().unwrap_err());
        assert!(err.contains("run.variant = 'Eps 0.1'"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn experiments_sharing_an_archive_do_not_read_each_others_reference_rows() {
        let dir = std::env::temp_dir().join(format!("adrl-reference-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let zero_return = |file_set: &str| {
            let file = dir.join("e.toml");
            let body = format!(
                "name = \"r\"\nout_dir = \"runs-r\"\ntasks = [\"car-track\"]\nseeds = [1]\neval_episodes = 1\n\
                 set = [{file_set}]\n[[scenarios]]\nenv_noise_var = 0.0\n[[methods]]\nalgo = \"ddpg\"\n"
            );
            std::fs::write(&file, body).unwrap();
            let e = Experiment::load(&file).unwrap();
            let refs = e.reference_evaluations(&e.plan().unwrap()).unwrap();
            let zero = refs.iter().find(|r| r.algo == "zero").unwrap();
            (zero.mean_return, zero.env_overrides.clone())
        };
        // The shifted pedals hold both pedals half down at a zero action, and the car rolls;
        // rectified ones (the default) press neither, and it stands. Same folder, same task.
        let (shifted, named) = zero_return("\"env.max_episode_steps=300\", \"env.car_pedals=\\\"shifted\\\"\"");
        assert_eq!(named, ["car_pedals=shifted", "max_episode_steps=300"]);
        let (rectified, named) = zero_return("\"env.max_episode_steps=300\", \"env.car_pedals=\\\"rectified\\\"\"");
        assert_eq!(named, ["car_pedals=rectified", "max_episode_steps=300"]);
        assert!(shifted > 1.0 && rectified.abs() < 0.1, "shifted {shifted}, rectified {rectified}");
        // The same sets on another base config (its own pedals) file under the same name as
        // the first (embedded default) experiment's: the found rows are refused in one line
        // naming the setting, not read as this experiment's.
        let (_, named) = zero_return("\"env.max_episode_steps=300\"");
        assert_eq!(named, ["max_episode_steps=300"]);
        std::fs::write(dir.join("base.toml"), "[env]\ncar_pedals = \"shifted\"\n").unwrap();
        let file = dir.join("e.toml");
        let body = std::fs::read_to_string(&file).unwrap();
        std::fs::write(&file, format!("config = \"{}\"\n{body}", dir.join("base.toml").display())).unwrap();
        let e = Experiment::load(&file).unwrap();
        let err = format!("{:#}", e.reference_evaluations(&e.plan().unwrap()).unwrap_err());
        assert!(err.contains("played under other settings") && err.contains("env.car_pedals"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_task_set_applies_to_that_tasks_runs_only() {
        let dir = std::env::temp_dir().join(format!("adrl-task-set-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("e.toml");
        let body = "name = \"t\"\nout_dir = \"runs-t\"\ntasks = [\"hopper-stairs\", \"car-track\"]\nseeds = [1]\n\
                    set = [\"env.max_episode_steps=1000\"]\n\
                    [task_set]\n\"car-track\" = [\"env.max_episode_steps=2000\", \"env.action_repeat=2\"]\n\
                    [[scenarios]]\nenv_noise_var = 0.0\n[[methods]]\nalgo = \"ddpg\"\n";
        std::fs::write(&file, body).unwrap();
        let plan = Experiment::load(&file).unwrap().plan().unwrap();
        let env = |task: Task| plan.iter().find(|p| p.config.env.task == task).map(|p| p.config.env.clone()).unwrap();
        assert_eq!((env(Task::HopperStairs).max_episode_steps, env(Task::CarTrack).max_episode_steps), (1000, 2000));
        assert_eq!(env(Task::CarTrack).action_repeat, 2);
        // A task_set for a task the experiment does not run is a mistake, said in one line.
        std::fs::write(
            &file,
            body.replace("tasks = [\"hopper-stairs\", \"car-track\"]", "tasks = [\"hopper-stairs\"]"),
        )
        .unwrap();
        let err = format!("{:#}", Experiment::load(&file).unwrap_err());
        assert!(err.contains("task_set has car-track") && err.lines().count() == 1, "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
