//! The perturbed view's attention: where eq:pool's weight goes when one camera is noisier,
//! and why. Per ADRL run trained with a perturbed camera: that camera's weight over
//! training and in the final evaluation, the same seed's run trained clean beside it, and
//! the two factors of its logit g_w f_w (eq:pool): g_w, and its worker's critic (f_w =
//! Q^(w), eq:critic) against the return that followed.

use std::fmt::Write as _;

use adrl_common::config::{Algo, Task};
use adrl_learner::records::ProgressLine;

use super::RunInfo;
use crate::eval::mean_std;

/// The mean of `xs`, None when empty.
fn mean(xs: &[f64]) -> Option<f64> {
    (!xs.is_empty()).then(|| mean_std(xs).0)
}

/// One progress line's eq:pool weights (mean over its window's lockstep steps) and g.
#[derive(Debug, Clone, PartialEq)]
pub struct AttentionSample {
    pub env_steps: u64,
    pub p: Vec<f64>,
    pub g: Vec<f64>,
}

/// The progress lines that carry ADRL's attention over all `views` (lockstep windows).
pub fn attention_trace(lines: &[ProgressLine], views: usize) -> Vec<AttentionSample> {
    let whole = |v: &[f64]| v.len() == views && v.iter().all(|x| x.is_finite());
    lines
        .iter()
        .filter(|l| whole(&l.attention))
        .map(|l| AttentionSample {
            env_steps: l.step(),
            p: l.attention.clone(),
            g: if whole(&l.attention_g) { l.attention_g.clone() } else { Vec::new() },
        })
        .collect()
}

/// Parts of a run in which the weight over training is averaged (fifths of its budget).
const PARTS: u64 = 5;

/// Mean weight of view `v` in each fifth of the run's budget (None: no lockstep line there).
fn weight_over_training(r: &RunInfo, v: usize) -> Vec<Option<f64>> {
    let part = r.total_steps.div_ceil(PARTS).max(1);
    (0..PARTS)
        .map(|k| {
            let ws: Vec<f64> = r
                .attention_trace
                .iter()
                .filter(|s| s.env_steps > k * part && s.env_steps <= (k + 1) * part)
                .map(|s| s.p[v])
                .collect();
            mean(&ws)
        })
        .collect()
}

/// View `v`'s weight in the final evaluations of `r` with camera `v` perturbed (`perturbed`)
/// or with no camera perturbed, all cameras facing the robot.
fn weight_in_evaluation(r: &RunInfo, v: usize, perturbed: bool) -> Option<f64> {
    let ws: Vec<f64> = r
        .evals
        .iter()
        .filter(|e| e.scenario.irrelevant_views == 0 && e.attention.len() > v)
        .filter(|e| {
            let p = e.scenario.perturbed_view_var > 0.0 && e.scenario.perturbed_view == Some(v);
            p == perturbed && (perturbed || e.scenario.perturbed_view_var == 0.0)
        })
        .map(|e| e.attention[v])
        .collect();
    mean(&ws)
}

/// "g_v / mean g of the others" at the run's last line with g.
fn g_text(r: &RunInfo, v: usize) -> String {
    let Some(s) = r.attention_trace.iter().rev().find(|s| s.g.len() > v) else { return "-".to_string() };
    let others: Vec<f64> = (0..s.g.len()).filter(|&w| w != v).map(|w| s.g[w]).collect();
    match mean(&others) {
        Some(m) => format!("{:.3} / {m:.3}", s.g[v]),
        None => "-".to_string(),
    }
}

/// "Q/return of worker v / mean of the others' ratios" at the end of training.
fn critic_text(r: &RunInfo, v: usize) -> String {
    let ratio = |w: usize| r.critics.get(&format!("worker{w}")).map(|(q, ret)| q / ret).filter(|x| x.is_finite());
    let others: Vec<f64> = (0..r.actors).filter(|&w| w != v).filter_map(ratio).collect();
    match (ratio(v), mean(&others)) {
        (Some(own), Some(m)) => format!("{own:.1} / {m:.1}"),
        _ => "-".to_string(),
    }
}

fn fmt_weights(ws: &[Option<f64>]) -> String {
    ws.iter().map(|w| w.map_or("-".to_string(), |x| format!("{x:.2}"))).collect::<Vec<_>>().join(", ")
}

fn fmt_weight(w: Option<f64>) -> String {
    w.map_or("-".to_string(), |x| format!("{x:.3}"))
}

/// One row: a run trained with camera `v` (named `camera`) perturbed, and its clean twin
/// (same seed, method and variant) if there is one.
fn row(r: &RunInfo, v: usize, camera: &str, clean: Option<&RunInfo>) -> String {
    let name = r.dir.file_name().unwrap_or_default().to_string_lossy();
    let (clean_training, clean_eval) = match clean {
        Some(c) => (
            fmt_weights(&weight_over_training(c, v)),
            // Under the same perturbation if it was evaluated so, else unperturbed.
            match weight_in_evaluation(c, v, true) {
                Some(w) => format!("{w:.3} (perturbed)"),
                None => format!("{} (unperturbed)", fmt_weight(weight_in_evaluation(c, v, false))),
            },
        ),
        None => ("-".to_string(), "-".to_string()),
    };
    format!(
        "| {camera} | {name} | {} | {} | {} | {clean_training} | {clean_eval} | {} | {} |\n",
        r.seed,
        fmt_weights(&weight_over_training(r, v)),
        fmt_weight(weight_in_evaluation(r, v, true)),
        g_text(r, v),
        critic_text(r, v)
    )
}

/// The section (empty without an ADRL run trained with a perturbed camera).
pub fn section(runs: &[RunInfo], tasks: &[Task]) -> String {
    let mut body = String::new();
    for &task in tasks {
        let perturbed = |r: &&RunInfo| {
            r.task == task
                && r.algo == Algo::Adrl
                && r.trained_under.as_ref().is_some_and(|s| s.perturbed_view_var > 0.0 && s.perturbed_view.is_some())
        };
        let rows: Vec<String> = runs
            .iter()
            .filter(perturbed)
            .map(|r| {
                let v = r.trained_under.as_ref().and_then(|s| s.perturbed_view).unwrap_or(0);
                let clean = runs.iter().find(|c| {
                    c.task == task
                        && c.algo == Algo::Adrl
                        && c.actors == r.actors
                        && c.variant == r.variant
                        && c.seed == r.seed
                        && c.trained_under.is_none()
                });
                let camera = adrl_common::envs::camera_names(task).get(v).copied().unwrap_or("?");
                row(r, v, camera, clean)
            })
            .collect();
        if rows.is_empty() {
            continue;
        }
        let _ = writeln!(
            body,
            "### {}\n\n| camera | run | seed | p over training, fifths of the run | p, final evaluation | same seed trained clean: p over training | its p, final evaluation | g, camera / others | worker Q / return, camera / others |\n|---|---|---|---|---|---|---|---|---|\n{}",
            task.name(),
            rows.concat()
        );
    }
    if body.is_empty() {
        return body;
    }
    format!(
        "## The perturbed camera's attention weight, and why it goes there\n\nPer ADRL run trained with one \
         camera perturbed: eq:pool's weight p on that camera while it trained (mean over the lockstep \
         progress lines in each fifth of the run), in its final evaluation under the same scenario, and the \
         same for the same seed's run trained clean (evaluated under the perturbation where it was, else \
         unperturbed). 1/N_w is no preference; the paper has the weight fall. The logit of eq:pool is \
         g_w f_w with f_w = Q^(w) (eq:critic): g is that camera's g against the mean of the others' at the \
         end, and the last column its worker critic's Q over the return that followed against the others' \
         mean ratio, so a weight that rises with a critic that overestimates more is the critic's doing, \
         one that rises with g is learnt.\n\n{body}\n"
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn sample(step: u64, p2: f64, g2: f64) -> AttentionSample {
        let rest = (1.0 - p2) / 3.0;
        AttentionSample { env_steps: step, p: vec![rest, rest, p2, rest], g: vec![1.0, 1.0, g2, 1.0] }
    }

    #[test]
    fn the_perturbed_cameras_weight_is_averaged_per_fifth_and_set_beside_its_clean_twin() {
        let line = |attention: Vec<f64>| ProgressLine {
            tick: 1,
            env_steps: 10,
            updates: 1,
            iteration: None,
            lockstep: None,
            ticks_per_s: 1.0,
            updates_per_s: 1.0,
            live: 4,
            time_shares: Default::default(),
            cpu: None,
            mean_return: 0.0,
            eps: vec![],
            attention,
            attention_g: vec![],
            deviation: 0.0,
            losses: Default::default(),
            worker_replay: vec![],
            global_replay: 0,
            param_version: 0,
            diagnostics: Default::default(),
        };
        // Only whole, finite weight vectors are attention samples.
        let trace = attention_trace(&[line(vec![0.25; 4]), line(vec![]), line(vec![f64::NAN; 4])], 4);
        assert_eq!(trace.len(), 1);
        let scenario = crate::eval::Scenario {
            env_noise_var: 4e-6,
            perturbed_view_var: 4e-5,
            perturbed_view: Some(2),
            irrelevant_views: 0,
            track: None,
            episode_seed: None,
        };
        let base = |name: &str| {
            let mut r = super::super::tests::run_info(name, None, super::super::tests::result(&[4.0], &[2.0]));
            r.dir = PathBuf::from(name);
            r.total_steps = 100;
            r
        };
        let mut hit = base("adrl-n4-hopper-stairs-s1-perturbed");
        hit.trained_under = Some(scenario.clone());
        // Two samples in the first fifth (0.4, 0.6), one in the last (0.1), none between.
        hit.attention_trace = vec![sample(10, 0.4, 2.0), sample(20, 0.6, 2.0), sample(100, 0.1, 0.5)];
        hit.critics = (0..4).map(|w| (format!("worker{w}"), (if w == 2 { 30.0 } else { 10.0 }, 10.0))).collect();
        let mut twin = base("adrl-n4-hopper-stairs-s1");
        twin.attention_trace = vec![sample(50, 0.25, 1.0)];
        let md = section(&[hit, twin], &[Task::HopperStairs]);
        let row = md.lines().find(|l| l.contains("-perturbed |")).unwrap_or_else(|| panic!("{md}"));
        assert!(row.starts_with("| right | adrl-n4-hopper-stairs-s1-perturbed | 1 | 0.50, -, -, -, 0.10 |"), "{row}");
        assert!(row.contains("| - | -, -, 0.25, -, - | - (unperturbed) |"), "{row}");
        assert!(row.ends_with("| 0.500 / 1.000 | 3.0 / 1.0 |"), "{row}");
        // Without an ADRL run trained perturbed there is no section.
        assert!(section(&[base("adrl-n4-hopper-stairs-s1")], &[Task::HopperStairs]).is_empty());
    }
}
