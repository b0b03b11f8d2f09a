//! `adrl report`: the paper's tables and figures from a set of run folders.
//!
//! - Table 1: methods x tasks, mean / standard deviation of the evaluation return, and of
//!   the time and the distance moved before termination over all evaluation episodes of all
//!   seeds, normalised by the maximum over all runs of the task in the table (as the paper
//!   does), and in raw seconds and metres;
//! - Table 2: ADRL vs ACT-AVG and DDPG under noise scenarios (sigma_E^2, sigma_P^2, N_w), normalised
//!   the same way over the table's rows;
//! - irrelevant views: each multi-view method's evaluation return (with its 95% interval) with 0..3 cameras
//!   turned away;
//! - training curves: average episode return against environment steps, mean over seeds.
//!
//! Every table carries the reference policies (`eval::ReferencePolicy`: the constant zero
//! action, uniform random actions) evaluated with the same protocol, where their results
//! are found (`<folder>/reference/`, written by `adrl experiment` and `adrl eval --policy`).
//!
//! Everything lands in `<out>/report.md` with PNG figures next to it.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use adrl_common::config::{Algo, Config, LATE_SHARE, Task, late_window_start};
use anyhow::{Context, Result, bail};

use crate::eval::{EpisodeResult, EvalResult, ReferencePolicy, mean_std};
use crate::stats::{Seeds, fmt_difference, fmt_difference_to};
use adrl_learner::evaluation::EvaluationLine;
use adrl_learner::records::{EpisodeLine, ProgressLine, metrics_exist, read_lines};

mod perturbed_view;

#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    /// Run folders, or folders that hold run folders (an experiment's output folder).
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// Where report.md and the figures go.
    #[arg(long)]
    pub out: PathBuf,
    /// The evaluation scenario of Table 1, the irrelevant-views figure's noise level.
    #[arg(long, default_value = "noise0.01")]
    pub table1_scenario: String,
}

pub struct RunInfo {
    pub dir: PathBuf,
    pub algo: Algo,
    pub task: Task,
    pub actors: usize,
    pub evals: Vec<EvalResult>,
    /// (environment step, return) of every training episode.
    pub training: Vec<(f64, f64)>,
    /// What the run cost, from its summary: environment steps, learner updates, ticks.
    pub env_steps: u64,
    pub updates: u64,
    pub ticks: u64,
    /// The noise the run was trained under (its config's `env` noise settings), None where
    /// it trained on clean observations. Table 1 and the sections after Table 2 compare runs
    /// trained clean; Table 2 keeps each training scenario apart.
    pub trained_under: Option<crate::eval::Scenario>,
    /// The critics at the end of training, from the last progress line with diagnostics:
    /// network ("global", "worker0", ...) -> (mean Q(s, a) of stored transitions of finished
    /// episodes, the mean discounted return that followed them). Empty for older runs.
    pub critics: BTreeMap<String, (f64, f64)>,
    /// The run's `run.variant`: "" for the method itself, else an ablation or control of it.
    pub variant: String,
    /// The in-training evaluations (`metrics/eval.jsonl`; empty without `eval.every_steps`).
    pub evaluations: Vec<EvaluationLine>,
    /// The best in-training policy's evaluations (`eval-best/`; empty if its build kept none).
    pub best_evals: Vec<EvalResult>,
    /// The run's budget, `run.total_steps`.
    pub total_steps: u64,
    /// `run.seed`.
    pub seed: u64,
    /// ADRL's attention while it trained: eq:pool's weights and g, per progress line.
    pub attention_trace: Vec<perturbed_view::AttentionSample>,
}

impl RunInfo {
    /// "none", or the training scenario's name (`noise0.05`, ...).
    pub fn trained_under_name(&self) -> String {
        self.trained_under.as_ref().map_or_else(|| "none".to_string(), |s| s.name())
    }

    /// What tells methods apart, in row order: the paper's method order, fewer views first,
    /// the method itself before its variants.
    fn method(&self) -> (usize, usize, String) {
        (method_key(self.algo, self.actors).0, self.actors, self.variant.clone())
    }

    /// The row label: [`method_label`], and the variant in brackets.
    pub fn label(&self) -> String {
        with_variant(method_label(self.algo, self.actors), &self.variant)
    }
}

fn with_variant(label: String, variant: &str) -> String {
    if variant.is_empty() { label } else { format!("{label} [{variant}]") }
}

/// The method as a table row names it: the paper's label, with N_w where a multi-view
/// method runs with other than 4 views.
pub fn method_label(algo: Algo, actors: usize) -> String {
    if adrl_learner::algorithms::multi_view(algo) && actors != 4 {
        format!("{} (N_w={actors})", algo.label())
    } else {
        algo.label().to_string()
    }
}

/// Row order: the paper's method order, then fewer views first.
fn method_key(algo: Algo, actors: usize) -> (usize, usize) {
    (Algo::ALL.iter().position(|a| *a == algo).unwrap_or(99), actors)
}

fn is_run(dir: &Path) -> bool {
    dir.join("config.toml").exists() && dir.join("metrics").exists()
}

/// Every run folder among `paths` (given directly or one level below).
pub fn find_runs(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if is_run(p) {
            out.push(p.clone());
            continue;
        }
        let entries = std::fs::read_dir(p)
            .with_context(|| format!("cannot read {}; pass run folders or an experiment folder", p.display()))?;
        let mut found: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|d| is_run(d)).collect();
        found.sort();
        out.extend(found);
    }
    if out.is_empty() {
        bail!("no run folders (with config.toml and metrics/) under {paths:?}");
    }
    Ok(out)
}

/// The `.json` files in `folder`, sorted by name (none if it is missing).
fn json_files(folder: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(folder) else { return Vec::new() };
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    files.sort();
    files
}

/// The evaluation results in `folder` (none if it is missing), by file name.
fn read_results(folder: &Path) -> Result<Vec<EvalResult>> {
    let mut results = Vec::new();
    for f in json_files(folder) {
        let r: EvalResult = serde_json::from_slice(&std::fs::read(&f)?)
            .with_context(|| format!("{} is not an evaluation result; delete it and rerun adrl eval", f.display()))?;
        results.push(r);
    }
    Ok(results)
}

pub fn load_run(dir: &Path) -> Result<RunInfo> {
    let cfg = Config::load_run(dir)?;
    let evals = read_results(&dir.join("eval"))?;
    let episodes = dir.join("metrics/episodes.jsonl");
    let training = if metrics_exist(&episodes) {
        let lines: Vec<EpisodeLine> = read_lines(&episodes)?;
        lines.iter().filter(|e| !e.ret.is_nan()).map(|e| (e.step() as f64, e.ret)).collect()
    } else {
        Vec::new()
    };
    let summary: serde_json::Value = std::fs::read(dir.join("summary.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or(serde_json::Value::Null);
    let count = |k: &str| summary[k].as_u64().unwrap_or(0);
    let e = &cfg.env;
    let trained = crate::eval::Scenario {
        env_noise_var: e.env_noise_var,
        perturbed_view_var: e.perturbed_view_var,
        perturbed_view: e.perturbed_view,
        irrelevant_views: e.irrelevant_views,
        track: None,
        episode_seed: None,
    };
    let trained_under =
        (e.env_noise_var > 0.0 || e.perturbed_view_var > 0.0 || e.irrelevant_views > 0).then_some(trained);
    let train = dir.join("metrics/train.jsonl");
    let progress: Vec<ProgressLine> = if metrics_exist(&train) { read_lines(&train)? } else { Vec::new() };
    let critics = last_critics(&progress);
    let eval_lines = dir.join("metrics/eval.jsonl");
    let evaluations = if metrics_exist(&eval_lines) { read_lines(&eval_lines)? } else { Vec::new() };
    Ok(RunInfo {
        dir: dir.to_path_buf(),
        algo: cfg.run.algo,
        task: cfg.env.task,
        actors: cfg.run.actors,
        evals,
        training,
        env_steps: count("env_steps"),
        updates: count("updates"),
        ticks: count("tick"),
        trained_under,
        critics,
        variant: cfg.run.variant.clone(),
        evaluations,
        best_evals: read_results(&dir.join("eval-best"))?,
        total_steps: cfg.run.total_steps,
        seed: cfg.run.seed,
        attention_trace: perturbed_view::attention_trace(&progress, cfg.run.actors),
    })
}

/// Q and the return that followed, per network, from the last progress line that has them.
fn last_critics(train: &[ProgressLine]) -> BTreeMap<String, (f64, f64)> {
    let critics = |line: &ProgressLine| -> BTreeMap<String, (f64, f64)> {
        line.diagnostics.iter().map(|(name, d)| (name.clone(), (d.q, d.mc_return))).collect()
    };
    train.iter().rev().map(critics).find(|c| !c.is_empty()).unwrap_or_default()
}

/// One table cell: mean / std of the evaluation return, and of time and distance
/// normalised by the given maxima.
#[derive(Debug, Clone, PartialEq)]
pub struct Cell {
    /// The return as it is (the paper's tables give time and distance; the return is what
    /// the methods maximise).
    pub ret: (f64, f64),
    pub time: (f64, f64),
    pub distance: (f64, f64),
    pub raw_time: (f64, f64),
    pub raw_distance: (f64, f64),
    pub episodes: usize,
    pub seeds: usize,
    /// The values per seed (for intervals and comparisons); time and distance normalised.
    pub ret_by_seed: Seeds,
    pub time_by_seed: Seeds,
    pub distance_by_seed: Seeds,
}

impl Cell {
    /// "mean / std [95% CI]" of the return, and of the normalised time and distance.
    fn return_text(&self) -> String {
        let (lo, hi) = crate::stats::mean_ci(&self.ret_by_seed);
        format!("{:.1} / {:.1} [{lo:.1}, {hi:.1}]", self.ret.0, self.ret.1)
    }

    fn time_text(&self) -> String {
        with_ci(self.time, &self.time_by_seed)
    }

    fn distance_text(&self) -> String {
        with_ci(self.distance, &self.distance_by_seed)
    }
}

fn with_ci(ms: (f64, f64), seeds: &Seeds) -> String {
    let (lo, hi) = crate::stats::mean_ci(seeds);
    format!("{} [{lo:.2}, {hi:.2}]", pair(ms))
}

/// The paper's normalisation: every episode's time and distance divided by the maximum
/// over all episodes of all rows of the table (per task), then mean and std per row.
pub fn normalised_cells(rows: &[(String, Vec<&EvalResult>)]) -> Vec<(String, Cell)> {
    let all: Vec<&EpisodeResult> = rows.iter().flat_map(|(_, rs)| rs.iter().flat_map(|r| r.episodes.iter())).collect();
    let max_t = all.iter().map(|e| e.time).fold(0.0, f64::max);
    let max_d = all.iter().map(|e| e.distance.abs()).fold(0.0, f64::max);
    let norm = |x: f64, m: f64| if m > 0.0 { x / m } else { 0.0 };
    rows.iter()
        .map(|(name, rs)| {
            let eps: Vec<&EpisodeResult> = rs.iter().flat_map(|r| r.episodes.iter()).collect();
            let t: Vec<f64> = eps.iter().map(|e| e.time).collect();
            let d: Vec<f64> = eps.iter().map(|e| e.distance).collect();
            let by_seed = |f: fn(&EpisodeResult) -> f64, m: f64| -> Seeds {
                rs.iter().map(|r| r.episodes.iter().map(|e| norm(f(e), m)).collect()).collect()
            };
            let cell = Cell {
                ret: mean_std(&eps.iter().map(|e| e.ret).collect::<Vec<_>>()),
                time: mean_std(&t.iter().map(|&x| norm(x, max_t)).collect::<Vec<_>>()),
                distance: mean_std(&d.iter().map(|&x| norm(x, max_d)).collect::<Vec<_>>()),
                raw_time: mean_std(&t),
                raw_distance: mean_std(&d),
                episodes: eps.len(),
                seeds: rs.len(),
                ret_by_seed: rs.iter().map(|r| r.episodes.iter().map(|e| e.ret).collect()).collect(),
                time_by_seed: by_seed(|e| e.time, max_t),
                distance_by_seed: by_seed(|e| e.distance, max_d),
            };
            (name.clone(), cell)
        })
        .collect()
}

/// What every method's training cost, mean over its runs: the same environment steps for
/// all (the budget), and the learner updates and ticks that came with them.
fn budget_table(runs: &[RunInfo]) -> String {
    let mut t = String::from(
        "Training budget per run (mean over the method's runs): environment steps (the same for every method), \
         learner updates and ticks.\n\n| Method | trained under | runs | environment steps | updates | ticks |\n|---|---|---|---|---|---|\n",
    );
    for rs in training_groups(runs) {
        let mean = |f: fn(&RunInfo) -> u64| rs.iter().map(|r| f(r) as f64).sum::<f64>() / rs.len() as f64;
        let _ = writeln!(
            t,
            "| **{}** | {} | {} | {:.0} | {:.0} | {:.0} |",
            rs[0].label(),
            rs[0].trained_under_name(),
            rs.len(),
            mean(|r| r.env_steps),
            mean(|r| r.updates),
            mean(|r| r.ticks)
        );
    }
    t
}

/// A run's late mean from its `late_returns`: the mean return of its in-training
/// evaluations due in the last `LATE_SHARE` of its budget (at 100k steps every 5k: 80k to
/// 100k, five evaluations); None without evaluations there.
fn late_mean(late: &[f64]) -> Option<f64> {
    (!late.is_empty()).then(|| late.iter().sum::<f64>() / late.len() as f64)
}

/// The returns of a run's in-training evaluations due in its late window (5 at 100k steps
/// every 5k; 21 with `eval.late_every_steps = 1000`).
fn late_returns(r: &RunInfo) -> Vec<f64> {
    let from = late_window_start(r.total_steps);
    r.evaluations.iter().filter(|e| e.due_step >= from).map(|e| e.mean_return).collect()
}

/// Beside the paper's protocol (many episodes of the final policy), what the in-training
/// evaluations say, per method and training scenario: each seed's late mean (`late_mean`),
/// their mean and std, ADRL's minus it with its interval, the last of them, and how
/// saturated its actions were. A DDPG-family policy's return swings by hundreds between
/// consecutive evaluations, so the final policy alone is a draw; the late mean is the
/// steadier figure. The reference policies' return under the table-1 scenario closes each
/// task.
fn in_training_table(runs: &[RunInfo], references: &[EvalResult], table1_scenario: &str) -> String {
    let mut t = String::new();
    let mut tasks: Vec<Task> = runs.iter().filter(|r| !r.evaluations.is_empty()).map(|r| r.task).collect();
    tasks.sort();
    tasks.dedup();
    for task in tasks {
        let _ = writeln!(
            t,
            "### {}\n\n| Method | trained under | seeds | late mean per seed | late mean: mean / std | ADRL - method, late mean | last in-training evaluation: mean / std over seeds | actions at a bound, last | evaluation steps |\n|---|---|---|---|---|---|---|---|---|",
            task.name()
        );
        let groups: Vec<Vec<&RunInfo>> = training_groups(runs)
            .into_iter()
            .map(|rs| rs.into_iter().filter(|r| r.task == task && !r.evaluations.is_empty()).collect::<Vec<_>>())
            .filter(|rs| !rs.is_empty())
            .collect();
        // ADRL without a variant, with the most views, trained as the row was.
        let adrl_of = |under: &str| {
            groups
                .iter()
                .rfind(|g| g[0].algo == Algo::Adrl && g[0].variant.is_empty() && g[0].trained_under_name() == under)
        };
        for rs in &groups {
            let versus = match adrl_of(&rs[0].trained_under_name()) {
                Some(a) if a[0].label() != rs[0].label() => late_difference(a, rs),
                _ => "-".to_string(),
            };
            t.push_str(&in_training_row(rs, &versus));
        }
        for (label, split) in reference_rows(references, task, |s| s.name() == table1_scenario) {
            let rets: Vec<f64> = split.iter().flat_map(|r| r.episodes.iter().map(|e| e.ret)).collect();
            let (m, sd) = mean_std(&rets);
            let sat = split.first().map_or(0.0, |r| r.saturated_actions);
            // Against the base setting's references only, and without an interval: a clean
            // late mean against noisy episodes of a fixed policy is a floor, not a test.
            let adrl_late = adrl_of("none").map(|a| late_means(a)).filter(|l| !l.is_empty());
            let versus = match adrl_late {
                Some(l) if split.iter().all(|r| r.env_overrides.is_empty()) => format!("{:+.1}", mean_std(&l).0 - m),
                _ => "-".to_string(),
            };
            let _ = writeln!(
                t,
                "| **{label}** | - | - | - | {m:.1} / {sd:.1} (episodes) | {versus} | - | {:.0}% | - |",
                100.0 * sat
            );
        }
        let _ = writeln!(t);
    }
    if t.is_empty() {
        return t;
    }
    format!(
        "## In-training evaluations: the late mean beside the final policy\n\nEvery run's deterministic \
         evaluations during training (`eval.every_steps`): the late mean is the mean return of those due in the \
         last {:.0}% of its environment steps, per seed, then mean / std over seeds; `last in-training \
         evaluation` is the last of them (`eval.during_training_episodes` episodes under the training \
         scenario, not Table 1's final evaluation). A DDPG-family policy's return swings by hundreds between \
         consecutive evaluations, so the final policy alone (the paper's protocol, Table 1) is one draw of it. `ADRL - method` is ADRL's late \
         mean minus the row's, trained the same way, with its 95% interval from a bootstrap over seeds (each \
         seed's late mean one value; `*`: significant at 5%; `(1 seed)`: not tested; `-`: no plain ADRL \
         row or no late evaluations to compare). The reference policies' return under `{table1_scenario}` \
         (mean / std over episodes) closes each task; against them ADRL's clean late mean meets noisy \
         episodes of a fixed policy, a floor rather than a test, so that cell has no interval.\n\n{t}",
        100.0 * LATE_SHARE
    )
}

/// Each seed's late mean (seeds without late evaluations left out).
fn late_means(rs: &[&RunInfo]) -> Vec<f64> {
    rs.iter().filter_map(|r| late_mean(&late_returns(r))).collect()
}

/// ADRL's late mean minus the method's, with a bootstrap interval over seeds: a seed's
/// late mean is one value (its evaluations are consecutive policies of one run, not draws
/// from the method), so the point estimate is the difference of the columns beside it.
fn late_difference(adrl: &[&RunInfo], method: &[&RunInfo]) -> String {
    let one_value_per_seed = |rs: &[&RunInfo]| -> Seeds { late_means(rs).into_iter().map(|m| vec![m]).collect() };
    let (a, b) = (one_value_per_seed(adrl), one_value_per_seed(method));
    if a.is_empty() || b.is_empty() {
        return "-".to_string();
    }
    fmt_difference_to(&a, &b, 1)
}

/// One method's row of `in_training_table`, `versus` its ADRL-minus-method cell.
fn in_training_row(rs: &[&RunInfo], versus: &str) -> String {
    let windows: Vec<Vec<f64>> = rs.iter().map(|r| late_returns(r)).collect();
    let late: Vec<f64> = windows.iter().filter_map(|w| late_mean(w)).collect();
    let finals: Vec<&EvaluationLine> = rs.iter().filter_map(|r| r.evaluations.last()).collect();
    let fin = mean_std(&finals.iter().map(|e| e.mean_return).collect::<Vec<_>>());
    let sat = finals.iter().map(|e| e.saturated_actions).sum::<f64>() / finals.len() as f64;
    let steps = finals.iter().map(|e| e.due_step).max().unwrap_or(0);
    let counts: Vec<usize> = windows.iter().map(Vec::len).collect();
    let (fewest, most) = (counts.iter().min().unwrap_or(&0), counts.iter().max().unwrap_or(&0));
    let window = if fewest == most { format!("{most}") } else { format!("{fewest}-{most}") };
    let late_text = if late.is_empty() {
        "-".into()
    } else {
        let (m, sd) = mean_std(&late);
        format!("{m:.1} / {sd:.1}")
    };
    format!(
        "| **{}** | {} | {} | {} | {late_text} | {versus} | {:.1} / {:.1} | {:.0}% | to {steps}, {window} in the late window |\n",
        rs[0].label(),
        rs[0].trained_under_name(),
        rs.len(),
        late.iter().map(|x| format!("{x:.1}")).collect::<Vec<_>>().join(", "),
        fin.0,
        fin.1,
        100.0 * sat
    )
}

/// `runs` grouped by method (with its N_w and variant) and training scenario, in the
/// paper's method order, runs trained clean first. No group is empty.
fn training_groups(runs: &[RunInfo]) -> Vec<Vec<&RunInfo>> {
    let mut groups = BTreeMap::<_, Vec<&RunInfo>>::new();
    for r in runs {
        let order = (r.method(), r.trained_under.is_some(), r.trained_under_name());
        groups.entry(order).or_default().push(r);
    }
    groups.into_values().collect()
}

fn pair((m, s): (f64, f64)) -> String {
    format!("{m:.2} / {s:.2}")
}

pub fn run(args: ReportArgs) -> Result<()> {
    let dirs = find_runs(&args.runs)?;
    let runs: Vec<RunInfo> = dirs.iter().map(|d| load_run(d)).collect::<Result<_>>()?;
    let references = find_references(&args.runs)?;
    let md = write_report(&runs, &references, &args.out, &args.table1_scenario)?;
    println!("wrote {}", md.display());
    Ok(())
}

/// The reference policies' results in `<path>/reference/` of every path (and of the folder
/// holding a run folder given directly), each file once.
pub fn find_references(paths: &[PathBuf]) -> Result<Vec<EvalResult>> {
    let mut folders: Vec<PathBuf> = Vec::new();
    for p in paths {
        let folder = if is_run(p) { p.parent().unwrap_or(p).join("reference") } else { p.join("reference") };
        if !folders.contains(&folder) {
            folders.push(folder);
        }
    }
    let mut out = Vec::new();
    for folder in folders {
        for f in json_files(&folder) {
            let r: EvalResult = serde_json::from_slice(&std::fs::read(&f)?).with_context(|| {
                format!("{} is not a reference result; delete it and rerun adrl eval --policy", f.display())
            })?;
            if ReferencePolicy::of_name(&r.algo).is_some() {
                out.push(r);
            }
        }
    }
    Ok(out)
}

/// Each run's best in-training policy on unseen episodes (`eval-best/`), beside the
/// evaluation it was chosen at; empty if no run has one.
fn best_policy_table(runs: &[RunInfo]) -> String {
    let mut t = String::new();
    for r in runs {
        for e in &r.best_evals {
            let col = |f: fn(&EpisodeResult) -> f64| mean_std(&e.episodes.iter().map(f).collect::<Vec<_>>());
            let farthest = e.episodes.iter().map(|x| x.distance).fold(f64::NAN, f64::max);
            let chosen = e.chosen_at.as_ref().map_or("-".to_string(), |c| {
                format!(
                    "{} steps: {:.1}, {:.1} m ({} episodes)",
                    c.env_steps, c.mean_return, c.mean_distance, c.episodes
                )
            });
            let (ret, dist, time) = (col(|x| x.ret), col(|x| x.distance), col(|x| x.time));
            let _ = writeln!(
                t,
                "| {} | {} | {chosen} | {:.1} / {:.1} | {:.1} / {:.1} (at most {farthest:.1}) | {:.1} / {:.1} | {} |",
                r.dir.file_name().map_or(String::new(), |n| n.to_string_lossy().into_owned()),
                e.scenario.name(),
                ret.0,
                ret.1,
                dist.0,
                dist.1,
                time.0,
                time.1,
                e.episodes.len()
            );
        }
    }
    if t.is_empty() {
        return t;
    }
    format!(
        "## The best in-training policy, on unseen episodes\n\nEach run keeps the policy of its best in-training \
         evaluation (`best/`) and plays it on episodes it was not chosen on (`eval-best/`): what the run could do \
         at its best, without the selection's bias; not the paper's protocol (the final policy, Table 1). Mean / \
         std over episodes.\n\n| run | scenario | chosen at (in-training return, distance) | return | distance (m) | \
         time (s) | episodes |\n|---|---|---|---|---|---|---|\n{t}\n"
    )
}

/// The reference policies' rows of one table: per environment setting (the base settings
/// first, then each method's own, `EvalResult::env_overrides`) and per policy (zero, then
/// random) its result on `task` under the first scenario `fits`, split into one group per
/// episode. A reference policy is not trained, so its episodes are independent draws of one
/// fixed policy: each is a unit of the bootstrap (a method's unit is a seed). A row that
/// plays the episodes of a row with some of its settings (a setting the policy does not
/// feel, e.g. the keypoints' layout) is left out.
fn reference_rows(
    refs: &[EvalResult],
    task: Task,
    fits: impl Fn(&crate::eval::Scenario) -> bool,
) -> Vec<(String, Vec<EvalResult>)> {
    let mut settings: Vec<&[String]> = vec![&[]];
    for r in refs {
        if !settings.contains(&r.env_overrides.as_slice()) {
            settings.push(&r.env_overrides);
        }
    }
    // Fewer settings first, so a row that plays another's episodes keeps the shorter label.
    settings[1..].sort_by(|a, b| (a.len(), a).cmp(&(b.len(), b)));
    let find = |p: ReferencePolicy, setting: &[String]| {
        refs.iter()
            .find(|r| r.algo == p.name() && r.task == task.name() && r.env_overrides == setting && fits(&r.scenario))
    };
    let returns = |r: &EvalResult| r.episodes.iter().map(|e| e.ret).collect::<Vec<_>>();
    let mut rows = Vec::new();
    let mut played: Vec<(ReferencePolicy, &[String], Vec<f64>)> = Vec::new();
    for setting in settings {
        for p in ReferencePolicy::ALL {
            let Some(r) = find(p, setting) else { continue };
            let within = |fewer: &[String]| fewer.iter().all(|s| setting.contains(s));
            if played.iter().any(|(q, fewer, ret)| *q == p && within(fewer) && *ret == returns(r)) {
                continue;
            }
            played.push((p, setting, returns(r)));
            let split = r.episodes.iter().map(|e| EvalResult { episodes: vec![e.clone()], ..r.clone() }).collect();
            let label = match setting {
                [] => p.label().to_string(),
                s => format!("{}, {}", p.label(), s.join(", ")),
            };
            rows.push((label, split));
        }
    }
    rows
}

fn is_reference_label(label: &str) -> bool {
    ReferencePolicy::ALL.iter().any(|p| label.starts_with(p.label()))
}

/// Write report.md and the figures; returns report.md's path.
pub fn write_report(runs: &[RunInfo], references: &[EvalResult], out: &Path, table1_scenario: &str) -> Result<PathBuf> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut tasks: Vec<Task> = runs.iter().map(|r| r.task).collect();
    tasks.sort();
    tasks.dedup();
    // Table 1 and the sections after Table 2 compare methods trained on clean observations;
    // runs trained under a scenario (Table 2's) would otherwise join their method's rows.
    let trained_clean: Vec<&RunInfo> = runs.iter().filter(|r| r.trained_under.is_none()).collect();
    let mut md = String::new();
    writeln!(md, "# Results\n")?;
    writeln!(
        md,
        "{} runs: {}.\n",
        runs.len(),
        runs.iter().map(|r| r.dir.file_name().unwrap_or_default().to_string_lossy()).collect::<Vec<_>>().join(", ")
    )?;
    md += &table1_section(&trained_clean, references, &tasks, table1_scenario)?;
    writeln!(md, "{}", budget_table(runs))?;
    let best = best_policy_table(runs);
    let curves = in_training_table(runs, references, table1_scenario) + &best;
    if !curves.is_empty() {
        writeln!(md, "{curves}")?;
    }
    // Table 2 (and the sections after it) only where the runs have something to show.
    md += &table2_section(runs, references, &tasks)?;
    md += &irrelevant_section(&trained_clean, references, &tasks, table1_scenario, out)?;
    md += &attention_section(runs, &tasks)?;
    md += &perturbed_view::section(runs, &tasks);
    let critics = critics_table(runs, &tasks);
    if !critics.is_empty() {
        writeln!(
            md,
            "## Critics at the end of training: Q against the return that followed\n\n\
             Each network's mean Q(s, a) over stored transitions of finished episodes, divided by the mean \
             discounted return that followed them (of r^c for ADRL; the run's last progress line): 1 is \
             calibrated, above 1 overestimates (a little is expected: the return is the exploring policy's). \
             Mean over seeds, the seeds' range in brackets. ADRL's eq:pool weights view w by exp(g_w f_w), \
             f_w its worker's Q (eq:critic), so a worker whose critic overestimates more draws weight to its \
             view; compare with the attention table above.\n\n{critics}"
        )?;
    }
    md += &curves_section(runs, &tasks, out)?;
    let path = out.join("report.md");
    std::fs::write(&path, md)?;
    Ok(path)
}

/// Table 1: methods x tasks under `table1_scenario`, with the reference rows.
fn table1_section(
    trained_clean: &[&RunInfo],
    references: &[EvalResult],
    tasks: &[Task],
    table1_scenario: &str,
) -> Result<String> {
    let mut md = String::new();
    writeln!(md, "## Table 1: methods x tasks (evaluation scenario `{table1_scenario}`)\n")?;
    writeln!(
        md,
        "Per task: mean / standard deviation over all evaluation episodes of all seeds of the return, and of \
         the time and the distance moved before termination, each divided by the maximum over all episodes \
         of the task's table (the paper's normalisation; the paper gives these two, not the return), with \
         the 95% confidence interval of the mean in brackets. \
         The last columns give ADRL's mean minus the method's, with its 95% interval; `*` marks a \
         difference whose interval excludes 0 (significant at 5%); `(1 seed)` marks one that is not tested, \
         since a side has one seed. Intervals come from a hierarchical \
         bootstrap over seeds, then episodes within a seed ({} replicates): episodes of one seed share its \
         policy, so the seeds are the unit of replication. The last rows are the reference policies (the \
         constant zero action, uniform random actions) under the same protocol: a method's number means \
         something only above them; their episodes are independent draws of one fixed policy, each its own \
         unit of the bootstrap.\n",
        crate::stats::REPLICATES
    )?;
    let mut methods: Vec<((usize, usize, String), String)> =
        trained_clean.iter().map(|r| (r.method(), r.label())).collect();
    methods.sort();
    methods.dedup();
    for &task in tasks {
        let reference = reference_rows(references, task, |s| s.name() == table1_scenario);
        let mut rows: Vec<(String, Vec<&EvalResult>)> = methods
            .iter()
            .map(|(m, label)| {
                let rs: Vec<&EvalResult> = trained_clean
                    .iter()
                    .filter(|r| r.task == task && &r.method() == m)
                    .flat_map(|r| r.evals.iter().filter(|e| e.scenario.name() == table1_scenario))
                    .collect();
                (label.clone(), rs)
            })
            .filter(|(_, rs)| !rs.is_empty())
            .collect();
        if rows.is_empty() {
            continue;
        }
        rows.extend(reference.iter().map(|(label, rs)| (label.clone(), rs.iter().collect())));
        table1_task(&mut md, task, &normalised_cells(&rows))?;
    }
    Ok(md)
}

/// One task's Table 1, normalised and in seconds and metres.
fn table1_task(md: &mut String, task: Task, cells: &[(String, Cell)]) -> Result<()> {
    let adrl = cells.iter().find(|(l, _)| l == Algo::Adrl.label()).map(|(_, c)| c.clone());
    writeln!(md, "### {}\n", task.name())?;
    writeln!(
        md,
        "| Method | return | time | distance | ADRL - method, return | ADRL - method, time | ADRL - method, distance | seeds | episodes |\n|---|---|---|---|---|---|---|---|---|"
    )?;
    let mut raw = String::from("| Method | time (s) | distance (m) |\n|---|---|---|\n");
    for (label, c) in cells {
        let (dr, dt, dd) = match &adrl {
            Some(a) if label != Algo::Adrl.label() => differences(a, c),
            _ => ("-".to_string(), "-".to_string(), "-".to_string()),
        };
        let seeds = if is_reference_label(label) { "-".to_string() } else { c.seeds.to_string() };
        writeln!(
            md,
            "| **{label}** | {} | {} | {} | {dr} | {dt} | {dd} | {seeds} | {} |",
            c.return_text(),
            c.time_text(),
            c.distance_text(),
            c.episodes
        )?;
        writeln!(raw, "| **{label}** | {} | {} |", pair(c.raw_time), pair(c.raw_distance))?;
    }
    writeln!(md, "\nThe same in seconds and metres (mean / std):\n\n{raw}")?;
    Ok(())
}

/// ADRL's cell minus another's: return, time, distance (with intervals and significance).
fn differences(adrl: &Cell, c: &Cell) -> (String, String, String) {
    (
        fmt_difference_to(&adrl.ret_by_seed, &c.ret_by_seed, 1),
        fmt_difference(&adrl.time_by_seed, &c.time_by_seed),
        fmt_difference(&adrl.distance_by_seed, &c.distance_by_seed),
    )
}

/// Table 2: ADRL, ACT-AVG and DDPG under each noise scenario (empty without such runs).
fn table2_section(runs: &[RunInfo], references: &[EvalResult], tasks: &[Task]) -> Result<String> {
    let mut t2 = String::new();
    for &task in tasks {
        let reference_splits = table2_references(runs, references, task);
        let rows = table2_rows(runs, task, &reference_splits);
        if !rows.is_empty() {
            table2_task(&mut t2, task, &rows)?;
        }
    }
    if t2.is_empty() {
        return Ok(t2);
    }
    Ok(format!(
        "## Table 2: noise scenarios, ADRL vs ACT-AVG and DDPG\n\nMean / std [95% CI] as in Table 1; \
         DDPG is the paper's ADRL with N_w = 1. \
         `trained under` is the scenario a run was trained in (`none`: clean observations, the \
         paper's Table 1 runs evaluated under noise); the reference policies (zero action, uniform \
         random) lead each scenario, the same in all of them since they look at no camera. The \
         differences are ADRL's (with the most views) \
         minus the row's, under the same scenario, trained the same way (`*`: significant at 5%; \
         `(1 seed)`: not tested).\n\n{t2}\n"
    ))
}

fn table2_runs(runs: &[RunInfo], task: Task) -> impl Iterator<Item = &RunInfo> {
    runs.iter().filter(move |r| r.task == task && matches!(r.algo, Algo::Adrl | Algo::ActAvg | Algo::Ddpg))
}

/// The reference policies under each scenario of `task`'s Table 2, as rows with N_w = 0
/// (they look at no camera), so that they lead it.
fn table2_references(
    runs: &[RunInfo],
    references: &[EvalResult],
    task: Task,
) -> Vec<(Table2Key, String, Vec<EvalResult>)> {
    let mut scenarios: Vec<(f64, f64)> = table2_runs(runs, task)
        .flat_map(|r| r.evals.iter().filter(|e| e.scenario.irrelevant_views == 0))
        .map(|e| (e.scenario.env_noise_var, e.scenario.perturbed_view_var))
        .collect();
    scenarios.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
    scenarios.dedup();
    scenarios
        .iter()
        .flat_map(|&(e, pv)| {
            let fits = move |s: &crate::eval::Scenario| {
                s.env_noise_var == e && s.perturbed_view_var == pv && s.irrelevant_views == 0
            };
            reference_rows(references, task, fits)
                .into_iter()
                .enumerate()
                .map(move |(i, (label, split))| ((e, pv, 0, 100 + i), label, split))
        })
        .collect()
}

/// `task`'s Table 2 rows in the paper's order (N_w, then sigma_P^2, then sigma_E^2), runs
/// trained clean first; empty without a run for it.
fn table2_rows<'a>(
    runs: &'a [RunInfo],
    task: Task,
    reference_splits: &'a [(Table2Key, String, Vec<EvalResult>)],
) -> Vec<Table2Row<'a>> {
    let mut rows: Vec<Table2Row> = Vec::new();
    for r in table2_runs(runs, task) {
        for e in r.evals.iter().filter(|e| e.scenario.irrelevant_views == 0) {
            let s = &e.scenario;
            let key = (s.env_noise_var, s.perturbed_view_var, r.actors, method_key(r.algo, r.actors).0);
            let trained = r.trained_under_name();
            // N_w has its own column.
            let label = with_variant(r.algo.label().to_string(), &r.variant);
            match rows.iter_mut().find(|row| row.0 == key && row.1 == label && row.3 == trained) {
                Some(row) => row.2.push(e),
                None => rows.push(Table2Row(key, label, vec![e], trained)),
            }
        }
    }
    if rows.is_empty() {
        return rows;
    }
    for (key, label, split) in reference_splits {
        rows.push(Table2Row(*key, label.clone(), split.iter().collect(), "-".into()));
    }
    rows.sort_by(|a, b| {
        let key = |r: &Table2Row| (r.0.2, r.0.1, r.0.0, r.3 != "none", r.3.clone(), r.0.3, r.1.clone());
        key(a).partial_cmp(&key(b)).expect("finite")
    });
    rows
}

/// One task's Table 2, normalised over its rows.
fn table2_task(t2: &mut String, task: Task, rows: &[Table2Row]) -> Result<()> {
    let named: Vec<(String, Vec<&EvalResult>)> =
        rows.iter().enumerate().map(|(i, row)| (i.to_string(), row.2.clone())).collect();
    let cells = normalised_cells(&named);
    writeln!(t2, "### {} (normalised over the rows of this table)\n", task.name())?;
    writeln!(
        t2,
        "| Method | trained under | sigma_E^2 | sigma_P^2 | N_w | return | time | distance | time (s) | distance (m) | ADRL - method, return | ADRL - method, time | ADRL - method, distance | seeds |"
    )?;
    writeln!(t2, "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")?;
    for (i, (Table2Row(key, label, _, trained), (_, c))) in rows.iter().zip(&cells).enumerate() {
        let sp = if key.1 > 0.0 { format!("{}", key.1) } else { "---".into() };
        // Every other row of a scenario is compared with ADRL's (the most views) at the
        // same noise, trained the same way: ACT-AVG, DDPG (ADRL with N_w = 1), variants.
        let reference = rows
            .iter()
            .zip(&cells)
            .enumerate()
            .filter(|(_, (r, _))| (r.0.0, r.0.1) == (key.0, key.1) && &r.3 == trained && r.1 == Algo::Adrl.label())
            .max_by_key(|(_, (r, _))| r.0.2);
        let (dr, dt, dd) = match reference {
            Some((j, (_, (_, adrl)))) if j != i => differences(adrl, c),
            _ => ("-".into(), "-".into(), "-".into()),
        };
        let (n_w, seeds) = match is_reference_label(label) {
            true => ("-".to_string(), "-".to_string()),
            false => (key.2.to_string(), c.seeds.to_string()),
        };
        writeln!(
            t2,
            "| **{label}** | {trained} | {} | {sp} | {n_w} | {} | {} | {} | {} | {} | {dr} | {dt} | {dd} | {seeds} |",
            key.0,
            c.return_text(),
            c.time_text(),
            c.distance_text(),
            pair(c.raw_time),
            pair(c.raw_distance),
        )?;
    }
    writeln!(t2)?;
    Ok(())
}

/// One series of the irrelevant-views figure: its name, (k, mean return) points and their
/// 95% intervals.
type IrrelevantSeries = (String, Vec<(f64, f64)>, Vec<(f64, f64)>);

/// Each multi-view method evaluated with cameras turned away (empty without such
/// evaluations), and its figure.
fn irrelevant_section(
    trained_clean: &[&RunInfo],
    references: &[EvalResult],
    tasks: &[Task],
    table1_scenario: &str,
    out: &Path,
) -> Result<String> {
    let mut iv = String::new();
    // Table 1's scenario with some cameras turned away (rather than parsing its name).
    let table1_with_irrelevant = |s: &crate::eval::Scenario| {
        crate::eval::Scenario { irrelevant_views: 0, ..s.clone() }.name() == table1_scenario
    };
    let mut series: Vec<IrrelevantSeries> = Vec::new();
    for &task in tasks {
        // One series per method and view count (N_w = 1 and N_w = 4 runs do not average
        // together), in the paper's order: k irrelevant views -> one group of episodes per seed.
        let mut by_method: BTreeMap<(usize, usize), (String, ByK<'_>)> = BTreeMap::new();
        for r in trained_clean.iter().filter(|r| r.task == task && r.variant.is_empty()) {
            for e in r.evals.iter().filter(|e| table1_with_irrelevant(&e.scenario)) {
                let (_, by_k) = by_method
                    .entry(method_key(r.algo, r.actors))
                    .or_insert_with(|| (method_label(r.algo, r.actors), BTreeMap::new()));
                by_k.entry(e.scenario.irrelevant_views).or_default().push(&e.episodes);
            }
        }
        let refs = reference_rows(references, task, |s| s.name() == table1_scenario);
        for (label, by_k) in by_method.values().filter(|(_, by_k)| by_k.len() >= 2) {
            series.push(irrelevant_table(&mut iv, task, label, by_k, &refs)?);
        }
    }
    if !series.is_empty() {
        let path = out.join("irrelevant-views.png");
        let (lines, intervals): (Vec<_>, Vec<_>) = series.into_iter().map(|(n, s, i)| ((n, s), i)).unzip();
        crate::plot::line_chart_xy(
            &path,
            "Evaluation return with irrelevant views",
            "irrelevant views",
            "mean return",
            &lines,
            &intervals,
        )?;
        writeln!(iv, "![irrelevant views](irrelevant-views.png)\n")?;
    }
    if iv.is_empty() {
        return Ok(iv);
    }
    Ok(format!(
        "## Irrelevant views: the methods evaluated with cameras turned away\n\nEach method trained with all \
         its cameras (the paper shows ADRL alone), evaluated with the last k of them turned away from the robot \
         (on Car-Track, fixed roadside cameras that see the car only as it passes): the return (mean / std over \
         episodes, 95% CI over seeds x episodes), its change against k = 0 with the interval of that \
         difference (`*`: significant at 5%), time and distance before termination, and the paper's average \
         reward per step.\n\n{iv}\n"
    ))
}

/// Irrelevant views k -> the episodes of each seed's evaluation.
type ByK<'a> = BTreeMap<usize, Vec<&'a Vec<EpisodeResult>>>;

/// The irrelevant-views table of one method (`label`) on `task`, against the reference
/// policies; its figure series.
fn irrelevant_table(
    iv: &mut String,
    task: Task,
    label: &str,
    by_k: &ByK<'_>,
    refs: &[(String, Vec<EvalResult>)],
) -> Result<IrrelevantSeries> {
    writeln!(iv, "### {}, {label}\n", task.name())?;
    writeln!(
        iv,
        "| irrelevant views | return [95% CI] | change vs 0 | k - 0 [95% CI] | time (s) | distance (m) | reward per step | seeds |"
    )?;
    writeln!(iv, "|---|---|---|---|---|---|---|---|")?;
    let seeds_of = |k: &usize, f: fn(&EpisodeResult) -> f64| -> Seeds {
        by_k[k].iter().map(|eps| eps.iter().map(f).collect()).collect()
    };
    let all = |s: &Seeds| s.iter().flatten().copied().collect::<Vec<f64>>();
    let base = by_k.contains_key(&0).then(|| mean_std(&all(&seeds_of(&0, |e| e.ret))).0);
    for k in by_k.keys() {
        let ret = seeds_of(k, |e| e.ret);
        let (m, sd) = mean_std(&all(&ret));
        let (lo, hi) = crate::stats::mean_ci(&ret);
        let change = base.map(|b| format!("{:+.0}%", 100.0 * (m - b) / b.abs().max(1e-9))).unwrap_or("-".into());
        let versus = match (k, by_k.contains_key(&0)) {
            (1.., true) => fmt_difference_to(&ret, &seeds_of(&0, |e| e.ret), 1),
            _ => "-".to_string(),
        };
        let per_step = mean_std(&all(&seeds_of(k, |e| e.ret / e.length.max(1) as f64)));
        writeln!(
            iv,
            "| {k} | {m:.1} / {sd:.1} [{lo:.1}, {hi:.1}] | {change} | {versus} | {} | {} | {:.3} / {:.3} | {} |",
            pair(mean_std(&all(&seeds_of(k, |e| e.time)))),
            pair(mean_std(&all(&seeds_of(k, |e| e.distance)))),
            per_step.0,
            per_step.1,
            ret.len()
        )?;
    }
    if !refs.is_empty() {
        let text: Vec<String> = refs
            .iter()
            .map(|(label, split)| {
                let seeds: Seeds = split.iter().map(|r| r.episodes.iter().map(|e| e.ret).collect()).collect();
                let (lo, hi) = crate::stats::mean_ci(&seeds);
                let m = mean_std(&seeds.iter().flatten().copied().collect::<Vec<_>>()).0;
                format!("{label} {m:.1} [{lo:.1}, {hi:.1}]")
            })
            .collect();
        writeln!(iv, "\nAgainst: {} (they look at no camera: the same for every k).", text.join("; "))?;
    }
    writeln!(iv)?;
    Ok((
        format!("{} {label}, mean and 95% interval", task.name()),
        by_k.keys().map(|k| (*k as f64, mean_std(&all(&seeds_of(k, |e| e.ret))).0)).collect(),
        by_k.keys().map(|k| crate::stats::mean_ci(&seeds_of(k, |e| e.ret))).collect(),
    ))
}

/// ADRL's (4 views) attention weights per evaluation scenario: does a degraded view lose
/// weight? Empty without such runs.
fn attention_section(runs: &[RunInfo], tasks: &[Task]) -> Result<String> {
    let mut att = String::new();
    for &task in tasks {
        let mut by_scenario: BTreeMap<String, Vec<&Vec<f64>>> = BTreeMap::new();
        for r in runs.iter().filter(|r| r.task == task && r.algo == Algo::Adrl && r.actors == 4) {
            for e in r.evals.iter().filter(|e| e.attention.len() == 4) {
                let name = match &r.trained_under {
                    None => e.scenario.name(),
                    Some(t) => format!("{} (trained under {})", e.scenario.name(), t.name()),
                };
                let name = with_variant(name, &r.variant);
                by_scenario.entry(name).or_default().push(&e.attention);
            }
        }
        if by_scenario.is_empty() {
            continue;
        }
        let names = adrl_common::envs::camera_names(task);
        writeln!(att, "### {} (mean over seeds; views {})\n", task.name(), names.join(", "))?;
        let heads: Vec<String> = names.iter().map(|n| format!("p({n})")).collect();
        writeln!(att, "| scenario | {} | seeds |\n|---|---|---|---|---|---|", heads.join(" | "))?;
        for (name, ws) in &by_scenario {
            let mean: Vec<String> =
                (0..4).map(|v| format!("{:.3}", ws.iter().map(|w| w[v]).sum::<f64>() / ws.len() as f64)).collect();
            writeln!(att, "| {name} | {} | {} |", mean.join(" | "), ws.len())?;
        }
        writeln!(att)?;
    }
    if att.is_empty() {
        return Ok(att);
    }
    Ok(format!("## ADRL's attention weights during evaluation\n\n{att}\n"))
}

/// The training curves' figures: average episode return, mean over seeds.
fn curves_section(runs: &[RunInfo], tasks: &[Task], out: &Path) -> Result<String> {
    let mut md = String::from("## Training curves: average episode return, mean over seeds\n\n");
    // Runs trained clean (Table 1's) and runs trained under a scenario (Table 2's) in two
    // charts: together they are too many curves to read.
    for &task in tasks {
        for clean in [true, false] {
            let mut series = Vec::new();
            for group in training_groups(runs).into_iter().filter(|g| g[0].trained_under.is_none() == clean) {
                let label = match &group[0].trained_under {
                    None => group[0].label(),
                    Some(t) => format!("{}, trained under {}", group[0].label(), t.name()),
                };
                let rs: Vec<&RunInfo> =
                    group.into_iter().filter(|r| r.task == task && !r.training.is_empty()).collect();
                if let Some(curve) = mean_curve(&rs, 20) {
                    series.push((format!("{label} ({} seeds)", rs.len()), curve));
                }
            }
            if series.is_empty() {
                continue;
            }
            let (file, title) = if clean {
                (format!("training-{}.png", task.name()), format!("{}: training return", task.name()))
            } else {
                (
                    format!("training-{}-under-noise.png", task.name()),
                    format!("{}: training return, runs trained under noise", task.name()),
                )
            };
            crate::plot::line_chart(&out.join(&file), &title, "return", &series)?;
            writeln!(md, "![{title}]({file})\n")?;
        }
    }
    Ok(md)
}

/// Q over the return that followed, per network (ADRL's global one or a single-network
/// method's, then each worker's), one row per method and training scenario (see the
/// section's text).
fn critics_table(runs: &[RunInfo], tasks: &[Task]) -> String {
    let mut t = String::new();
    for &task in tasks {
        let names = adrl_common::envs::camera_names(task);
        // "global" (ADRL) and "net" (one network) share the first column.
        let nets: Vec<Vec<String>> = std::iter::once(vec!["global".to_string(), "net".to_string()])
            .chain((0..names.len()).map(|w| vec![format!("worker{w}")]))
            .collect();
        let mut rows = String::new();
        for group in training_groups(runs) {
            let (label, trained) = (group[0].label(), group[0].trained_under_name());
            let rs: Vec<&RunInfo> = group.into_iter().filter(|r| r.task == task && !r.critics.is_empty()).collect();
            if rs.is_empty() {
                continue;
            }
            let cells: Vec<String> = nets
                .iter()
                .map(|column| {
                    let ratios: Vec<f64> = rs
                        .iter()
                        .filter_map(|r| {
                            let (q, g) = column.iter().find_map(|net| r.critics.get(net))?;
                            (g.abs() > 1e-6).then(|| q / g)
                        })
                        .collect();
                    if ratios.is_empty() {
                        return "-".to_string();
                    }
                    let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
                    let (lo, hi) = ratios.iter().fold((f64::MAX, f64::MIN), |(l, h), &x| (l.min(x), h.max(x)));
                    format!("{mean:.1} [{lo:.1}, {hi:.1}]")
                })
                .collect();
            let _ = writeln!(rows, "| {label} | {trained} | {} | {} |", cells.join(" | "), rs.len());
        }
        if rows.is_empty() {
            continue;
        }
        let heads: Vec<String> = std::iter::once("global or one network".to_string())
            .chain(names.iter().map(|n| format!("worker ({n})")))
            .collect();
        let _ = writeln!(t, "### {}\n", task.name());
        let _ = writeln!(t, "| method | trained under | {} | seeds |", heads.join(" | "));
        let _ = writeln!(t, "|---|---|{}---|\n{rows}", "---|".repeat(heads.len()));
    }
    t
}

/// A Table 2 row: (sigma_E^2, sigma_P^2, N_w, method order), the method, its evaluations,
/// the scenario its runs were trained under ("none": clean).
/// Table 2's row key: (sigma_E^2, sigma_P^2, N_w, the method's place in the paper's order).
type Table2Key = (f64, f64, usize, usize);
struct Table2Row<'a>(Table2Key, String, Vec<&'a EvalResult>, String);

/// Mean return per tick bin for each run, then the mean over runs, bin by bin.
fn mean_curve(runs: &[&RunInfo], bins: usize) -> Option<Vec<(f64, f64)>> {
    let max_tick = runs.iter().flat_map(|r| r.training.iter().map(|p| p.0)).fold(0.0, f64::max);
    if max_tick <= 0.0 {
        return None;
    }
    let width = max_tick / bins as f64;
    let mut sums = vec![(0.0, 0usize); bins];
    for r in runs {
        let mut per = vec![(0.0, 0usize); bins];
        for &(t, ret) in &r.training {
            let b = ((t / width) as usize).min(bins - 1);
            per[b].0 += ret;
            per[b].1 += 1;
        }
        for (s, p) in sums.iter_mut().zip(per) {
            if p.1 > 0 {
                s.0 += p.0 / p.1 as f64;
                s.1 += 1;
            }
        }
    }
    let curve: Vec<(f64, f64)> = sums
        .iter()
        .enumerate()
        .filter(|(_, s)| s.1 > 0)
        .map(|(i, s)| ((i as f64 + 0.5) * width, s.0 / s.1 as f64))
        .collect();
    (!curve.is_empty()).then_some(curve)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::Scenario;

    pub(super) fn result(times: &[f64], dists: &[f64]) -> EvalResult {
        EvalResult {
            run: "r".into(),
            algo: "adrl".into(),
            task: "hopper-stairs".into(),
            actors: 4,
            seed: 1,
            scenario: Scenario {
                env_noise_var: 0.01,
                perturbed_view_var: 0.0,
                perturbed_view: None,
                irrelevant_views: 0,
                track: None,
                episode_seed: None,
            },
            episodes: times
                .iter()
                .zip(dists)
                .map(|(&time, &distance)| EpisodeResult {
                    ret: 10.0 * time,
                    time,
                    distance,
                    length: 10,
                    terminated: true,
                })
                .collect(),
            mean_return: 0.0,
            mean_time: 0.0,
            mean_distance: 0.0,
            attention: vec![],
            saturated_actions: 0.0,
            actions: Default::default(),
            chosen_at: None,
            env_overrides: vec![],
            played_under: None,
        }
    }

    #[test]
    fn normalisation_divides_by_the_maximum_over_every_row() {
        let a = result(&[2.0, 4.0], &[1.0, 3.0]);
        let b1 = result(&[8.0], &[6.0]);
        let b2 = result(&[4.0], &[-1.5]);
        let rows = vec![("A".to_string(), vec![&a]), ("B".to_string(), vec![&b1, &b2])];
        let cells = normalised_cells(&rows);
        // max time 8, max |distance| 6; standard deviations are the sample ones (n - 1).
        let (_, ca) = &cells[0];
        let sqrt2 = 2f64.sqrt();
        assert!((ca.time.0 - 0.375).abs() < 1e-12 && (ca.time.1 - 0.125 * sqrt2).abs() < 1e-12, "{ca:?}");
        assert!((ca.distance.0 - 1.0 / 3.0).abs() < 1e-12);
        let (_, cb) = &cells[1];
        assert!((cb.time.0 - 0.75).abs() < 1e-12 && (cb.time.1 - 0.25 * sqrt2).abs() < 1e-12);
        assert!((cb.distance.0 - (1.0 - 0.25) / 2.0).abs() < 1e-12);
        assert_eq!((cb.episodes, cb.seeds), (2, 2));
        assert!((cb.raw_time.0 - 6.0).abs() < 1e-12 && (cb.raw_time.1 - 2.0 * sqrt2).abs() < 1e-12);
        // The return is not normalised, and keeps its seeds apart (for the intervals).
        assert!((cb.ret.0 - 60.0).abs() < 1e-12 && (cb.ret.1 - 20.0 * sqrt2).abs() < 1e-12, "{cb:?}");
        assert_eq!(cb.ret_by_seed, vec![vec![80.0], vec![40.0]]);
        assert!(cb.return_text().starts_with("60.0 / 28.3 ["), "{}", cb.return_text());
        // The best episode of all is exactly 1.
        let best = normalised_cells(&[("B".to_string(), vec![&b1])]);
        assert_eq!(best[0].1.time, (1.0, 0.0));
    }

    pub(super) fn run_info(dir: &str, trained_under: Option<Scenario>, eval: EvalResult) -> RunInfo {
        RunInfo {
            dir: PathBuf::from(dir),
            algo: Algo::Adrl,
            task: Task::HopperStairs,
            actors: 4,
            evals: vec![eval],
            training: vec![(10.0, 5.0), (20.0, 6.0)],
            env_steps: 100,
            updates: 10,
            ticks: 25,
            trained_under,
            critics: BTreeMap::from([("global".into(), (20.0, 10.0)), ("worker2".into(), (60.0, 10.0))]),
            variant: String::new(),
            evaluations: Vec::new(),
            best_evals: Vec::new(),
            total_steps: 100,
            seed: 1,
            attention_trace: Vec::new(),
        }
    }

    #[test]
    fn a_runs_best_policy_gets_a_row_with_the_evaluation_it_was_chosen_at() {
        let mut r = run_info("ddpg-n1-car-track-s2", None, result(&[4.0], &[2.0]));
        assert_eq!(best_policy_table(std::slice::from_ref(&r)), "", "no best policy, no section");
        let mut best = result(&[30.0, 50.0], &[10.0, 20.0]);
        best.chosen_at = Some(adrl_learner::checkpoint::BestPolicy {
            env_steps: 40000,
            episodes: 10,
            mean_return: 436.1,
            mean_distance: 231.1,
        });
        r.best_evals.push(best);
        let table = best_policy_table(&[r]);
        assert!(table.contains("| ddpg-n1-car-track-s2 |") && table.contains("40000 steps: 436.1, 231.1 m"), "{table}");
        assert!(table.contains("| 400.0 / 141.4 | 15.0 / 7.1 (at most 20.0) |"), "the episodes' mean / std: {table}");
    }

    #[test]
    fn runs_trained_under_a_scenario_stay_out_of_table_1_and_apart_in_table_2() {
        // The same method evaluated under the same scenario, once trained clean (Table 1) and
        // once trained under that scenario (Table 2): the report must not pool them.
        let clean = run_info("adrl-n4-hopper-stairs-s1", None, result(&[4.0, 4.0], &[2.0, 2.0]));
        let noisy = result(&[1.0], &[0.5]).scenario;
        let trained = run_info("adrl-n4-hopper-stairs-s1-trained-noise0.01", Some(noisy), result(&[1.0], &[0.5]));
        assert_eq!((clean.trained_under_name(), trained.trained_under_name()), ("none".into(), "noise0.01".into()));
        let out = std::env::temp_dir().join(format!("adrl-report-test-{}", std::process::id()));
        let md = std::fs::read_to_string(write_report(&[clean, trained], &[], &out, "noise0.01").unwrap()).unwrap();
        // Their training curves go into two charts.
        let charts = ["training-hopper-stairs.png", "training-hopper-stairs-under-noise.png"];
        let drawn: Vec<bool> = charts.iter().map(|c| out.join(c).exists() && md.contains(&format!("]({c})"))).collect();
        let _ = std::fs::remove_dir_all(&out);
        assert_eq!(drawn, [true, true], "{md}");
        let table1 = &md[md.find("## Table 1").unwrap()..md.find("## Table 2").unwrap()];
        // Only the clean run: return 40 over 1 seed and 2 episodes, not 30 over 2 seeds.
        assert!(table1.contains("| **ADRL** | 40.0 / 0.0 ["), "{table1}");
        assert!(table1.contains("| 1 | 2 |"), "{table1}");
        assert!(
            table1.contains("| **ADRL** | none | 1 |") && table1.contains("| **ADRL** | noise0.01 | 1 |"),
            "{table1}"
        );
        let table2 = &md[md.find("## Table 2").unwrap()..];
        assert!(table2.contains("| **ADRL** | none | 0.01 | --- | 4 | 40.0 / 0.0 ["), "{table2}");
        assert!(table2.contains("| **ADRL** | noise0.01 | 0.01 | --- | 4 | 10.0 / 0.0 ["), "{table2}");
        assert!(table2.find("| **ADRL** | none").unwrap() < table2.find("| **ADRL** | noise0.01").unwrap(), "{table2}");
        // The critics: Q / return per network and training scenario; worker0 has none.
        let critics = &md[md.find("## Critics").unwrap()..];
        assert!(critics.contains("| ADRL | none | 2.0 [2.0, 2.0] | - | - | 6.0 [6.0, 6.0] | - | 1 |"), "{critics}");
        assert!(critics.contains("| ADRL | noise0.01 | 2.0 [2.0, 2.0] |"), "{critics}");
    }

    #[test]
    fn the_reference_policies_are_rows_of_table_1_and_table_2_each_episode_a_unit() {
        let run = run_info("adrl-n4-hopper-stairs-s1", None, result(&[4.0, 4.0], &[2.0, 2.0]));
        let reference = |algo: &str, times: &[f64]| EvalResult { algo: algo.into(), actors: 0, ..result(times, times) };
        // Zero: returns 20 and 30 (two independent episodes); random: 5; another task's: left out.
        let refs = vec![
            reference("zero", &[2.0, 3.0]),
            reference("random", &[0.5]),
            EvalResult { task: "walker-wall".into(), ..reference("zero", &[9.0]) },
        ];
        let out = std::env::temp_dir().join(format!("adrl-report-ref-test-{}", std::process::id()));
        let md = std::fs::read_to_string(write_report(&[run], &refs, &out, "noise0.01").unwrap()).unwrap();
        let _ = std::fs::remove_dir_all(&out);
        let table1 = &md[md.find("## Table 1").unwrap()..md.find("## Table 2").unwrap()];
        assert!(table1.contains("| **zero action (reference)** | 25.0 / 7.1 ["), "{table1}");
        assert!(table1.contains("| **uniform random (reference)** | 5.0 / 0.0 ["), "{table1}");
        // ADRL (40) minus zero (25): the zero policy's two episodes are two units, so the
        // difference is tested (ADRL's one seed still marks it).
        let zero_row = table1.lines().find(|l| l.starts_with("| **zero action")).unwrap();
        assert!(zero_row.contains("| +15.0 [") && zero_row.ends_with("| - | 2 |"), "{zero_row}");
        assert!(!table1.contains("90.0"), "another task's reference joined: {table1}");
        let table2 = &md[md.find("## Table 2").unwrap()..];
        assert!(table2.contains("| **zero action (reference)** | - | 0.01 | --- | - | 25.0 / 7.1 ["), "{table2}");
        assert!(table2.find("zero action").unwrap() < table2.find("| **ADRL**").unwrap(), "{table2}");
    }

    #[test]
    fn each_environment_setting_of_the_methods_gets_its_own_reference_rows() {
        let reference = |algo: &str, times: &[f64], setting: &[&str]| EvalResult {
            algo: algo.into(),
            actors: 0,
            chosen_at: None,
            env_overrides: setting.iter().map(|s| s.to_string()).collect(),
            ..result(times, times)
        };
        let refs = vec![
            reference("zero", &[2.0], &[]),
            reference("random", &[0.5], &[]),
            // Rectified pedals: the zero action never moves; random plays the base episodes.
            reference("zero", &[0.0], &["car_pedals=rectified"]),
            reference("random", &[0.5], &["car_pedals=rectified"]),
            // One more setting the zero action does not feel: the shorter label stays.
            reference("zero", &[0.0], &["car_observe_stall_clock=true", "car_pedals=rectified"]),
            // Another mapping whose zero action also stands: its own row, the same episodes.
            reference("zero", &[0.0], &["car_pedals=one-axis"]),
        ];
        let rows = reference_rows(&refs, Task::HopperStairs, |_| true);
        let labels: Vec<&str> = rows.iter().map(|(l, _)| l.as_str()).collect();
        assert_eq!(
            labels,
            [
                "zero action (reference)",
                "uniform random (reference)",
                "zero action (reference), car_pedals=one-axis",
                "zero action (reference), car_pedals=rectified"
            ]
        );
        assert_eq!(rows[3].1[0].episodes[0].ret, 0.0);
        assert!(labels.iter().all(|l| is_reference_label(l)));
    }

    #[test]
    fn the_late_mean_averages_the_evaluations_of_the_last_fifth_of_the_budget() {
        let line = |step: u64, ret: f64| EvaluationLine {
            env_steps: step + 3,
            due_step: step,
            tick: step,
            updates: step,
            episodes: 10,
            mean_return: ret,
            std_return: 0.0,
            returns: vec![],
            distances: vec![],
            mean_length: 0.0,
            mean_time: 0.0,
            mean_distance: 0.0,
            saturated_actions: 0.25,
            attention: vec![],
            wall_seconds: 1.0,
        };
        let mut a = run_info("adrl-n4-hopper-stairs-s1", None, result(&[4.0], &[2.0]));
        a.evaluations = (1..=10).map(|k| line(10 * k, k as f64 * 100.0)).collect();
        let mut b = run_info("adrl-n4-hopper-stairs-s2", None, result(&[4.0], &[2.0]));
        // b evaluates every 5 steps in the late window (eval.late_every_steps).
        let dense = (1..=8).map(|k| 10 * k).chain([85, 90, 95, 100]);
        b.evaluations = dense.map(|s| line(s, 50.0)).collect();
        // Due at 80, 90, 100 of a 100-step budget: (800 + 900 + 1000) / 3.
        assert_eq!(late_mean(&late_returns(&a)), Some(900.0));
        assert_eq!((late_returns(&a).len(), late_returns(&b).len()), (3, 5));
        let mut c = run_info("act-avg-n4-hopper-stairs-s1", None, result(&[4.0], &[2.0]));
        c.algo = Algo::ActAvg;
        c.evaluations = (1..=10).map(|k| line(10 * k, 100.0)).collect();
        let table = in_training_table(&[a, b, c], &[], "noise0.01");
        assert!(
            table.contains("| **ADRL** | none | 2 | 900.0, 50.0 | 475.0 / 601.0 | - | 525.0 / 671.8 | 25% | to 100, 3-5 in the late window |"),
            "{table}"
        );
        // ADRL's late mean minus ACT-AVG's, 475 - 100; not tested with one seed on a side.
        assert!(table.contains("| **ACT-AVG** | none | 1 | 100.0 | 100.0 / 0.0 | +375.0 ["), "{table}");
        assert!(table.contains("] (1 seed) | 100.0 / 0.0 |"), "{table}");
        // An ADRL run with no evaluation in its late window has no late mean to compare.
        let mut early = run_info("adrl-n4-hopper-stairs-s1", None, result(&[4.0], &[2.0]));
        early.evaluations = (1..=5).map(|k| line(10 * k, 100.0)).collect();
        let mut c = run_info("act-avg-n4-hopper-stairs-s1", None, result(&[4.0], &[2.0]));
        c.algo = Algo::ActAvg;
        c.evaluations = (1..=10).map(|k| line(10 * k, 100.0)).collect();
        let table = in_training_table(&[early, c], &[], "noise0.01");
        assert!(table.contains("| **ADRL** | none | 1 |  | - | - | 100.0 / 0.0 |"), "{table}");
        assert!(table.contains("| **ACT-AVG** | none | 1 | 100.0 | 100.0 / 0.0 | - | 100.0 / 0.0 |"), "{table}");
    }

    #[test]
    fn every_method_with_turned_away_cameras_gets_its_irrelevant_views_table() {
        let with_k = |name: &str, algo: Algo, seed: u64, rets: [f64; 2]| {
            let mut r = run_info(name, None, result(&[rets[0] / 10.0; 4], &[1.0; 4]));
            r.algo = algo;
            r.seed = seed;
            let mut away = result(&[rets[1] / 10.0; 4], &[0.5; 4]);
            away.scenario.irrelevant_views = 1;
            r.evals.push(away);
            r
        };
        let runs = [
            with_k("adrl-n4-hopper-stairs-s1", Algo::Adrl, 1, [100.0, 50.0]),
            with_k("adrl-n4-hopper-stairs-s2", Algo::Adrl, 2, [110.0, 60.0]),
            with_k("act-avg-n4-hopper-stairs-s1", Algo::ActAvg, 1, [200.0, 200.0]),
        ];
        let refs: Vec<&RunInfo> = runs.iter().collect();
        let out = std::env::temp_dir().join(format!("adrl-report-irrelevant-test-{}", std::process::id()));
        std::fs::create_dir_all(&out).unwrap();
        let md = irrelevant_section(&refs, &[], &[Task::HopperStairs], "noise0.01", &out).unwrap();
        let _ = std::fs::remove_dir_all(&out);
        // ADRL first (the paper's order), then ACT-AVG, each with its own runs only.
        let (adrl, act) =
            (md.find("### hopper-stairs, ADRL\n").unwrap(), md.find("### hopper-stairs, ACT-AVG\n").unwrap());
        assert!(adrl < act, "{md}");
        // k = 1 against k = 0: -50 for ADRL, two seeds that agree, so significant.
        assert!(md[adrl..act].contains("| 1 | 55.0 / 5.3 [") && md[adrl..act].contains("| -48% | -50.0 ["), "{md}");
        assert!(md[adrl..act].contains("]* |"), "{md}");
        // ACT-AVG loses nothing, and one seed is not a test.
        assert!(md[act..].contains("| +0% | +0.0 [+0.0, +0.0] (1 seed) |"), "{md}");
    }

    #[test]
    fn a_variant_of_a_method_gets_rows_of_its_own_compared_with_the_method() {
        let plain = run_info("adrl-n4-hopper-stairs-s1", None, result(&[4.0, 4.0], &[2.0, 2.0]));
        let mut control = run_info("adrl-eps0.1-n4-hopper-stairs-s1", None, result(&[1.0], &[0.5]));
        control.variant = "eps0.1".into();
        assert_eq!(control.label(), "ADRL [eps0.1]");
        let out = std::env::temp_dir().join(format!("adrl-report-variant-test-{}", std::process::id()));
        let md = std::fs::read_to_string(write_report(&[control, plain], &[], &out, "noise0.01").unwrap()).unwrap();
        let _ = std::fs::remove_dir_all(&out);
        let table1 = &md[md.find("## Table 1").unwrap()..md.find("## Table 2").unwrap()];
        let row = |label: &str| table1.lines().find(|l| l.starts_with(&format!("| **{label}** | "))).unwrap_or("");
        // The method first, then its variant, each with its own runs only.
        assert!(row("ADRL").starts_with("| **ADRL** | 40.0 / 0.0 ["), "{table1}");
        assert!(row("ADRL [eps0.1]").starts_with("| **ADRL [eps0.1]** | 10.0 / 0.0 ["), "{table1}");
        assert!(table1.find("| **ADRL** |").unwrap() < table1.find("| **ADRL [eps0.1]** |").unwrap());
        // ADRL minus the variant: 40 - 10.
        assert_eq!(row("ADRL [eps0.1]").split(" | ").nth(4).map(|c| c.starts_with("+30.0")), Some(true), "{table1}");
        assert!(table1.contains("| **ADRL [eps0.1]** | none | 1 |"), "{table1}");
        let table2 = &md[md.find("## Table 2").unwrap()..];
        let row2 = |label: &str| table2.lines().find(|l| l.starts_with(&format!("| **{label}** | "))).unwrap_or("");
        // Table 2 compares it with ADRL too (ADRL - method, return: the 11th cell).
        assert!(row2("ADRL [eps0.1]").starts_with("| **ADRL [eps0.1]** | none | 0.01 |"), "{table2}");
        assert_eq!(row2("ADRL [eps0.1]").split(" | ").nth(10).map(|c| c.starts_with("+30.0")), Some(true), "{table2}");
        assert_eq!(row2("ADRL").split(" | ").nth(10), Some("-"), "{table2}");
    }

    #[test]
    fn labels_name_the_view_count_only_where_it_differs_from_the_papers() {
        assert_eq!(method_label(Algo::Adrl, 4), "ADRL");
        assert_eq!(method_label(Algo::Adrl, 1), "ADRL (N_w=1)");
        assert_eq!(method_label(Algo::D3pg, 4), "D3PG");
        assert_eq!(method_label(Algo::Ddpg, 1), "DDPG");
    }
}
