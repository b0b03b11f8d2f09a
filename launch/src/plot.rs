//! `adrl plot`: learning curves and attention weights of a run, as PNG, from its metrics.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use plotters::prelude::*;

#[derive(clap::Args, Debug)]
pub struct PlotArgs {
    /// The run folder (runs/<id>).
    #[arg(long)]
    pub run: PathBuf,
    /// Where to write the PNGs (default: the run's plots/ folder).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub(crate) fn read_jsonl(path: &Path) -> Result<Vec<serde_json::Value>> {
    let text = std::fs::read_to_string(path).with_context(|| {
        format!("cannot read {}; is this a run folder that has trained for a while?", path.display())
    })?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).with_context(|| format!("{} line {}: not JSON", path.display(), i + 1)))
        .collect()
}

/// The x of a metrics line: its environment step (older runs logged only ticks).
fn step_of(line: &serde_json::Value) -> f64 {
    line["env_steps"].as_f64().or(line["tick"].as_f64()).unwrap_or(0.0)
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
    line_chart_xy(path, title, "environment step", y_label, series)
}

pub(crate) fn line_chart_xy(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<()> {
    let pts: Vec<&(f64, f64)> = series.iter().flat_map(|(_, s)| s.iter()).collect();
    if pts.is_empty() {
        bail!("nothing to plot for {title}");
    }
    let (x0, x1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let (y0, y1) = pts.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| (a.min(p.1), b.max(p.1)));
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
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
    root.present()?;
    Ok(())
}

/// Write learning.png and attention.png; returns the paths written.
pub fn plot_run(run: &Path, out: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out)?;
    let episodes = read_jsonl(&run.join("metrics/episodes.jsonl"))?;
    let mut workers = Vec::new();
    let mut global = Vec::new();
    for e in &episodes {
        let p = (step_of(e), e["return"].as_f64().unwrap_or(0.0));
        if e["who"] == "global" { global.push(p) } else { workers.push(p) }
    }
    let mut series = vec![("workers' episodes (mean of 20)".to_string(), smooth(&workers, 20))];
    if !global.is_empty() {
        series.push(("global (lockstep) episodes (mean of 5)".to_string(), smooth(&global, 5)));
    }
    let mut written = Vec::new();
    let learning = out.join("learning.png");
    line_chart(&learning, "Episode return", "return", &series)?;
    written.push(learning);

    let train = read_jsonl(&run.join("metrics/train.jsonl"))?;
    let views = train.iter().filter_map(|t| t["attention"].as_array().map(|a| a.len())).max().unwrap_or(0);
    let attention: Vec<(String, Vec<(f64, f64)>)> = (0..views)
        .map(|v| {
            let s = train
                .iter()
                // Lines without lockstep steps carry no weights (older runs wrote zeros).
                .filter(|t| t["attention"].as_array().is_some_and(|a| a.iter().any(|x| x.as_f64() != Some(0.0))))
                .filter_map(|t| Some((step_of(t), t["attention"].get(v)?.as_f64()?)))
                .collect();
            (format!("view {v} ({})", adrl_common::envs::CAMERA_NAMES.get(v).unwrap_or(&"?")), s)
        })
        .collect();
    if attention.iter().any(|(_, s)| !s.is_empty()) {
        let path = out.join("attention.png");
        line_chart(&path, "Attention weight p^(w) per view (global stage)", "mean weight", &attention)?;
        written.push(path);
    }
    written.extend(plot_diagnostics(&train, out)?);
    let evals = run.join("metrics/eval.jsonl");
    if evals.exists() {
        let points: Vec<(f64, f64)> =
            read_jsonl(&evals)?.iter().filter_map(|e| Some((step_of(e), e["mean_return"].as_f64()?))).collect();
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
fn plot_diagnostics(train: &[serde_json::Value], out: &Path) -> Result<Vec<PathBuf>> {
    let mut names: Vec<String> = train
        .iter()
        .filter_map(|t| t["diagnostics"].as_object())
        .flat_map(|d| d.keys().cloned().collect::<Vec<_>>())
        .collect();
    names.sort();
    names.dedup();
    // The global network and the first worker: enough to see a myopic critic.
    names.retain(|n| n == "global" || n == "net" || n == "worker0");
    if names.is_empty() {
        return Ok(Vec::new());
    }
    let series = |name: &str, key: &str| -> Vec<(f64, f64)> {
        train.iter().filter_map(|t| Some((step_of(t), t["diagnostics"][name][key].as_f64()?))).collect()
    };
    let mut q = Vec::new();
    let mut sat = Vec::new();
    for n in &names {
        q.push((format!("{n}: Q(s, a)"), series(n, "q")));
        q.push((format!("{n}: discounted return"), series(n, "mc_return")));
        sat.push((format!("{n}: share of |a| > 0.99"), series(n, "saturated")));
    }
    let (qp, sp) = (out.join("diagnostics.png"), out.join("saturation.png"));
    line_chart(&qp, "Critic: mean Q of stored transitions vs the return that followed", "value", &q)?;
    line_chart(&sp, "Policy: actions at the bounds", "share", &sat)?;
    Ok(vec![qp, sp])
}

pub fn run(args: PlotArgs) -> Result<()> {
    let out = args.out.unwrap_or_else(|| args.run.join("plots"));
    for p in plot_run(&args.run, &out)? {
        println!("wrote {}", p.display());
    }
    Ok(())
}
