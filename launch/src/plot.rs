//! `adrl plot`: learning curves and attention weights of a run, as PNG, from its metrics;
//! with several runs (seeds), their in-training evaluations side by side and in a table.

use std::path::{Path, PathBuf};

use adrl_learner::records::{EpisodeLine, EvaluationLine, ProgressLine, read_lines};
use adrl_learner::training::Diagnostics;
use anyhow::{Context, Result, bail};
use plotters::prelude::*;

#[derive(clap::Args, Debug)]
pub struct PlotArgs {
    /// The run folder (runs/<id>). Given more than once (seeds of one config): their
    /// `metrics/eval.jsonl` curves in one figure, `evaluation-runs.png`, and a table,
    /// `evaluation.md`, in --out.
    #[arg(long, required = true)]
    pub run: Vec<PathBuf>,
    /// Where to write the PNGs (default: the run's plots/ folder; needed for several runs).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Moving average over the last `k` points.
fn smooth(points: &[(f64, f64)], k: usize) -> Vec<(f64, f64)> {
    (0..points.len())
        .map(|i| {
            let lo = i.saturating_sub(k - 1);
            let ys = &points[lo..=i];
            (points[i].0, ys.iter().map(|p| p.1).sum::<f64>() / ys.len() as f64)
        })
        .collect()
}

pub(crate) fn line_chart(path: &Path, title: &str, y_label: &str, series: &[(String, Vec<(f64, f64)>)]) -> Result<()> {
    line_chart_xy(path, title, "environment step", y_label, series, &[])
}

/// Lines of (x, y) points; `intervals[i]`, where given, holds series i's (lo, hi) per
/// point, drawn as vertical error bars (a 95% interval, say).
pub(crate) fn line_chart_xy(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
    intervals: &[Vec<(f64, f64)>],
) -> Result<()> {
    let pts: Vec<&(f64, f64)> = series.iter().flat_map(|(_, s)| s.iter()).collect();
    if pts.is_empty() {
        bail!("nothing to plot for {title}");
    }
    let (x0, x1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let ends = intervals.iter().flatten().flat_map(|&(lo, hi)| [lo, hi]).filter(|v| v.is_finite());
    let ys = pts.iter().map(|p| p.1).chain(ends);
    let (y0, y1) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| (a.min(y), b.max(y)));
    // Error bars at the ends of the x range stay inside the plot.
    let (x0, x1) = if intervals.is_empty() { (x0, x1) } else { (x0 - 0.05 * (x1 - x0), x1 + 0.05 * (x1 - x0)) };
    let pad = ((y1 - y0) * 0.05).max(1e-3);
    let root = BitMapBackend::new(path, (900, 500)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1.max(x0 + 1.0), (y0 - pad)..(y1 + pad))?;
    chart.configure_mesh().x_desc(x_label).y_desc(y_label).draw()?;
    for (i, (name, s)) in series.iter().enumerate() {
        let colour = Palette99::pick(i).to_rgba();
        chart
            .draw_series(LineSeries::new(s.iter().copied(), colour.stroke_width(2)))?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
        if let Some(bars) = intervals.get(i) {
            let bars = s.iter().zip(bars).filter(|(_, (lo, hi))| lo.is_finite() && hi.is_finite());
            chart.draw_series(
                bars.map(|(&(x, y), &(lo, hi))| ErrorBar::new_vertical(x, lo, y, hi, colour.stroke_width(2), 12)),
            )?;
        }
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
    root.present()?;
    Ok(())
}

/// Write learning.png and attention.png; returns the paths written.
pub fn plot_run(run: &Path, out: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out)?;
    let episodes: Vec<EpisodeLine> = read_lines(&run.join("metrics/episodes.jsonl"))?;
    let mut workers = Vec::new();
    let mut global = Vec::new();
    for e in &episodes {
        let p = (e.step() as f64, if e.ret.is_nan() { 0.0 } else { e.ret });
        if e.who == "global" { global.push(p) } else { workers.push(p) }
    }
    let mut series = vec![("workers' episodes (mean of 20)".to_string(), smooth(&workers, 20))];
    if !global.is_empty() {
        series.push(("global (lockstep) episodes (mean of 5)".to_string(), smooth(&global, 5)));
    }
    let mut written = Vec::new();
    let learning = out.join("learning.png");
    line_chart(&learning, "Episode return", "return", &series)?;
    written.push(learning);

    let train: Vec<ProgressLine> = read_lines(&run.join("metrics/train.jsonl"))?;
    let views = train.iter().map(|t| t.attention.len()).max().unwrap_or(0);
    let names = adrl_common::config::Config::load_run(run)
        .map_or(adrl_common::envs::CAMERA_NAMES, |c| adrl_common::envs::camera_names(c.env.task));
    let attention: Vec<(String, Vec<(f64, f64)>)> = (0..views)
        .map(|v| {
            let s = train
                .iter()
                // Lines without lockstep steps carry no weights (older runs wrote zeros).
                .filter(|t| t.attention.iter().any(|x| *x != 0.0))
                .filter_map(|t| Some((t.step() as f64, *t.attention.get(v)?)).filter(|(_, p)| !p.is_nan()))
                .collect();
            (format!("view {v} ({})", names.get(v).unwrap_or(&"?")), s)
        })
        .collect();
    if attention.iter().any(|(_, s)| !s.is_empty()) {
        let path = out.join("attention.png");
        line_chart(&path, "Attention weight p^(w) per view (global stage)", "mean weight", &attention)?;
        written.push(path);
    }
    written.extend(plot_diagnostics(&train, out)?);
    let evals = run.join("metrics/eval.jsonl");
    if adrl_learner::records::metrics_exist(&evals) {
        let lines: Vec<EvaluationLine> = read_lines(&evals)?;
        let points: Vec<(f64, f64)> =
            lines.iter().map(|e| (e.env_steps as f64, e.mean_return)).filter(|(_, r)| !r.is_nan()).collect();
        if !points.is_empty() {
            let path = out.join("evaluation.png");
            let series = vec![("deterministic policy (mean of the episodes)".to_string(), points)];
            line_chart(&path, "Evaluation return during training", "return", &series)?;
            written.push(path);
        }
    }
    Ok(written)
}

/// diagnostics.png (the critics' Q against the discounted return that followed) and
/// saturation.png (the policies' share of actions at the bounds), from train.jsonl.
fn plot_diagnostics(train: &[ProgressLine], out: &Path) -> Result<Vec<PathBuf>> {
    let mut names: Vec<String> = train.iter().flat_map(|t| t.diagnostics.keys().cloned()).collect();
    names.sort();
    names.dedup();
    // The global network and the first worker: enough to see a myopic critic.
    names.retain(|n| n == "global" || n == "net" || n == "worker0");
    if names.is_empty() {
        return Ok(Vec::new());
    }
    let series = |name: &str, field: fn(&Diagnostics) -> f64| -> Vec<(f64, f64)> {
        let points = train.iter().filter_map(|t| Some((t.step() as f64, field(t.diagnostics.get(name)?))));
        points.filter(|(_, v)| !v.is_nan()).collect()
    };
    let mut q = Vec::new();
    let mut sat = Vec::new();
    for n in &names {
        q.push((format!("{n}: Q(s, a)"), series(n, |d| d.q)));
        q.push((format!("{n}: discounted return"), series(n, |d| d.mc_return)));
        sat.push((format!("{n}: share of |a| > 0.99"), series(n, |d| d.saturated)));
        // Older runs did not measure it: the series is then empty and left out.
        let dead = series(n, |d| d.dead);
        if !dead.is_empty() {
            sat.push((format!("{n}: share with no gradient (|u| > {})", adrl_learner::training::DEAD_TANH), dead));
        }
    }
    let (qp, sp) = (out.join("diagnostics.png"), out.join("saturation.png"));
    line_chart(&qp, "Critic: mean Q of stored transitions vs the return that followed", "value", &q)?;
    line_chart(&sp, "Policy: actions at the bounds", "share", &sat)?;
    Ok(vec![qp, sp])
}

/// One in-training evaluation: environment step, mean return, the episodes' returns,
/// mean episode length and distance moved.
#[derive(Clone)]
struct EvalPoint {
    step: f64,
    mean: f64,
    returns: Vec<f64>,
    length: f64,
    distance: f64,
}
type EvalCurve = Vec<EvalPoint>;

fn eval_curve(run: &Path) -> Result<EvalCurve> {
    let lines: Vec<EvaluationLine> = read_lines(&run.join("metrics/eval.jsonl"))
        .with_context(|| format!("{}: no in-training evaluations (set eval.every_steps)", run.display()))?;
    Ok(lines
        .iter()
        .filter(|e| !e.mean_return.is_nan())
        .map(|e| EvalPoint {
            // Where the evaluation was due (runs of several seeds share those steps; older
            // runs did not say).
            step: if e.due_step > 0 { e.due_step } else { e.env_steps } as f64,
            mean: e.mean_return,
            returns: e.returns.clone(),
            length: e.mean_length,
            distance: e.mean_distance,
        })
        .collect())
}

/// Several runs' evaluation curves: each run, and the mean over runs at the steps all of
/// them reached; the table gives every step and, for the last common one, mean, std over
/// runs and the 95% interval of the mean (bootstrap over runs x episodes).
pub fn plot_runs(runs: &[PathBuf], out: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out)?;
    let curves: Vec<(String, EvalCurve)> = runs
        .iter()
        .map(|r| Ok((r.file_name().and_then(|s| s.to_str()).unwrap_or("run").to_string(), eval_curve(r)?)))
        .collect::<Result<_>>()?;
    let mut common: Vec<f64> = curves[0].1.iter().map(|p| p.step).collect();
    common.retain(|s| curves.iter().all(|(_, c)| c.iter().any(|p| p.step == *s)));
    let at = |c: &EvalCurve, s: f64| c.iter().find(|p| p.step == s).expect("common step").clone();
    let mean: Vec<(f64, f64)> = common
        .iter()
        .map(|&s| (s, curves.iter().map(|(_, c)| at(c, s).mean).sum::<f64>() / curves.len() as f64))
        .collect();
    let mut series: Vec<(String, Vec<(f64, f64)>)> =
        curves.iter().map(|(n, c)| (n.clone(), c.iter().map(|p| (p.step, p.mean)).collect())).collect();
    series.push((format!("mean of {} runs", curves.len()), mean.clone()));
    let png = out.join("evaluation-runs.png");
    line_chart(&png, "Evaluation return during training (deterministic policy)", "return", &series)?;

    let mut md = String::from("| environment step | ");
    md += &curves.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>().join(" | ");
    md += " | mean | std |\n|---|";
    md += &"---|".repeat(curves.len() + 2);
    md += "\n";
    for &s in &common {
        let v: Vec<f64> = curves.iter().map(|(_, c)| at(c, s).mean).collect();
        let (m, sd) = crate::eval::mean_std(&v);
        let cells: Vec<String> = v.iter().map(|x| format!("{x:.1}")).collect();
        md += &format!("| {s:.0} | {} | {m:.1} | {sd:.1} |\n", cells.join(" | "));
    }
    if let Some(&last) = common.last() {
        let points: Vec<EvalPoint> = curves.iter().map(|(_, c)| at(c, last)).collect();
        let seeds: crate::stats::Seeds = points.iter().map(|p| p.returns.clone()).collect();
        let (lo, hi) = crate::stats::mean_ci(&seeds);
        let v: Vec<f64> = points.iter().map(|p| p.mean).collect();
        let (m, sd) = crate::eval::mean_std(&v);
        let avg = |f: fn(&EvalPoint) -> f64| points.iter().map(f).sum::<f64>() / points.len() as f64;
        md += &format!(
            "\nAt {last:.0} environment steps: mean return {m:.1}, std over runs {sd:.1}, 95% interval of the mean [{lo:.1}, {hi:.1}] ({} runs x {} episodes, bootstrap over runs then episodes); mean episode length {:.0} steps, distance moved {:.2}.\n",
            curves.len(),
            seeds.iter().map(Vec::len).min().unwrap_or(0),
            avg(|p| p.length),
            avg(|p| p.distance),
        );
    }
    let table = out.join("evaluation.md");
    std::fs::write(&table, md).with_context(|| format!("cannot write {}", table.display()))?;
    Ok(vec![png, table])
}

pub fn run(args: PlotArgs) -> Result<()> {
    let written = match (args.run.as_slice(), args.out) {
        ([one], out) => plot_run(one, &out.unwrap_or_else(|| one.join("plots")))?,
        (many, Some(out)) => plot_runs(many, &out)?,
        (_, None) => bail!("several --run folders need --out DIR for the figure and table"),
    };
    for p in written {
        println!("wrote {}", p.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_half_written_last_line_is_skipped_and_a_broken_line_before_it_is_an_error() {
        let dir = std::env::temp_dir().join(format!("adrl-jsonl-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("train.jsonl");
        // A running learner's file: two whole lines and a third being appended.
        std::fs::write(&file, "{\"tick\": 1}\n{\"tick\": 2}\n{\"tick\": 3, \"ret").unwrap();
        let lines: Vec<serde_json::Value> = read_lines(&file).unwrap();
        assert_eq!(lines.iter().map(|l| l["tick"].as_u64().unwrap()).collect::<Vec<_>>(), [1, 2]);
        // A broken line with lines after it is corrupt, not being written.
        std::fs::write(&file, "{\"tick\": 1}\n{\"tick\": 3, \"ret\n{\"tick\": 2}\n").unwrap();
        let err = format!("{:#}", read_lines::<serde_json::Value>(&file).unwrap_err());
        assert!(err.contains("train.jsonl line 2: not JSON"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
