//! The action-combination rules of the ACT baselines (paper, section "Baselines"): the
//! applied action is made from the actions a^(w) of workers trained with DDPG on different
//! views. Only live views vote; ties are broken deterministically (documented per rule).

use adrl_common::config::Algo;

/// Equal bins per action dimension of ACT-MJV, over the action range [-1, 1].
pub const MAJORITY_BINS: usize = 10;

/// The live workers' actions.
fn live_actions<'a>(actions: &'a [Vec<f32>], live: &[bool]) -> Vec<&'a [f32]> {
    actions.iter().zip(live).filter(|(a, l)| **l && !a.is_empty()).map(|(a, _)| a.as_slice()).collect()
}

/// ACT-AVG: the mean of the live workers' actions.
pub fn average(actions: &[Vec<f32>], live: &[bool]) -> Vec<f32> {
    let a = live_actions(actions, live);
    let Some(dim) = a.first().map(|x| x.len()) else { return Vec::new() };
    (0..dim).map(|d| a.iter().map(|x| x[d]).sum::<f32>() / a.len() as f32).collect()
}

/// ACT-CNT: the live worker action with the least total Euclidean distance to the other
/// live workers' actions (the medoid). Ties go to the lowest worker index.
pub fn centre(actions: &[Vec<f32>], live: &[bool]) -> Vec<f32> {
    let a = live_actions(actions, live);
    let dist = |x: &[f32], y: &[f32]| x.iter().zip(y).map(|(p, q)| ((p - q) as f64).powi(2)).sum::<f64>().sqrt();
    let mut best: Option<(f64, usize)> = None;
    for (i, x) in a.iter().enumerate() {
        let total: f64 = a.iter().map(|y| dist(x, y)).sum();
        // Strictly smaller (with a tolerance for rounding) replaces: the first of equals wins.
        if best.is_none_or(|(b, _)| total < b - 1e-6) {
            best = Some((total, i));
        }
    }
    best.map(|(_, i)| a[i].to_vec()).unwrap_or_default()
}

/// Bin of value `v` in [-1, 1] (values outside are clamped; 1.0 belongs to the last bin).
pub fn bin_of(v: f32) -> usize {
    let t = ((v.clamp(-1.0, 1.0) + 1.0) / 2.0 * MAJORITY_BINS as f32) as usize;
    t.min(MAJORITY_BINS - 1)
}

/// Centre of bin `k`.
pub fn bin_centre(k: usize) -> f32 {
    -1.0 + (k as f32 + 0.5) * 2.0 / MAJORITY_BINS as f32
}

/// ACT-MJV: per action dimension, the centre of the bin holding most live workers' values.
/// Ties (common with 4 voters and 10 bins) go to the tied bin nearest the mean of the
/// values, then to the lower bin.
pub fn majority(actions: &[Vec<f32>], live: &[bool]) -> Vec<f32> {
    let a = live_actions(actions, live);
    let Some(dim) = a.first().map(|x| x.len()) else { return Vec::new() };
    (0..dim)
        .map(|d| {
            let mut counts = [0usize; MAJORITY_BINS];
            for x in &a {
                counts[bin_of(x[d])] += 1;
            }
            let mean = a.iter().map(|x| x[d]).sum::<f32>() / a.len() as f32;
            let top = *counts.iter().max().expect("bins");
            let mut best: Option<(f32, usize)> = None;
            for k in (0..MAJORITY_BINS).filter(|&k| counts[k] == top) {
                let gap = (bin_centre(k) - mean).abs();
                // Equal within rounding: the lower bin (seen first) stays.
                if best.is_none_or(|(g, _)| gap < g - 1e-6) {
                    best = Some((gap, k));
                }
            }
            bin_centre(best.expect("a top bin").1)
        })
        .collect()
}

/// A combination rule: (the workers' actions, which views are live) -> the applied action.
pub type Rule = fn(&[Vec<f32>], &[bool]) -> Vec<f32>;

/// The rule of an ACT baseline; None for algorithms that do not combine actions.
pub fn rule_of(algo: Algo) -> Option<Rule> {
    match algo {
        Algo::ActAvg => Some(average),
        Algo::ActCnt => Some(centre),
        Algo::ActMjv => Some(majority),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6)
    }

    #[test]
    fn average_of_live_workers_only() {
        let acts = vec![vec![0.2, -0.4], vec![0.6, 0.0], vec![-1.0, 1.0], vec![]];
        assert!(close(&average(&acts, &[true, true, false, false]), &[0.4, -0.2]));
        assert!(close(&average(&acts, &[true, true, true, false]), &[-0.2 / 3.0, 0.2]));
        assert!(average(&acts, &[false; 4]).is_empty());
    }

    #[test]
    fn centre_is_the_medoid_and_ties_go_to_the_lowest_index() {
        // On a line at 0, 0.1, 0.2, 1: totals 1.3, 1.1, 1.1, 2.7 -> workers 1 and 2 tie: 1 wins.
        let acts = vec![vec![0.0], vec![0.1], vec![0.2], vec![1.0]];
        assert!(close(&centre(&acts, &[true; 4]), &[0.1]));
        // Without worker 0: 0.1 -> 0.1 + 0.9 = 1.0, 0.2 -> 0.1 + 0.8 = 0.9: worker 2.
        assert!(close(&centre(&acts, &[false, true, true, true]), &[0.2]));
        // 2-D: the point nearest the others is (0, 0), not the outlier.
        let acts = vec![vec![1.0, 1.0], vec![0.0, 0.0], vec![-0.2, 0.1], vec![0.1, -0.3]];
        assert!(close(&centre(&acts, &[true; 4]), &[0.0, 0.0]));
        // Two voters are always tied: the first live one wins.
        assert!(close(&centre(&acts, &[false, false, true, true]), &[-0.2, 0.1]));
    }

    #[test]
    fn majority_picks_the_fullest_bin_centre_with_ties_towards_the_mean() {
        assert_eq!(bin_of(-1.0), 0);
        assert_eq!(bin_of(1.0), 9);
        assert_eq!(bin_of(0.05), 5);
        assert!((bin_centre(5) - 0.1).abs() < 1e-6);
        // Dim 0: three in [0.2, 0.4) -> 0.3. Dim 1: 2 in bin 0, 2 in bin 9: tie, the mean 0
        // is equally far from both centres (-0.9, 0.9) -> the lower bin.
        let acts = vec![vec![0.21, -0.95], vec![0.25, -1.0], vec![0.39, 0.95], vec![-0.7, 1.0]];
        assert!(close(&majority(&acts, &[true; 4]), &[0.3, -0.9]));
        let acts = vec![vec![-0.85], vec![0.05], vec![0.45], vec![0.5]];
        // bins 0, 5, 7, 7 -> bin 7 has two votes: 0.5.
        assert!(close(&majority(&acts, &[true; 4]), &[0.5]));
        let acts = vec![vec![-0.85], vec![0.05], vec![0.45], vec![0.65]];
        // bins 0, 5, 7, 8 all tied at 1; mean 0.075 -> nearest centre is bin 5's 0.1.
        assert!(close(&majority(&acts, &[true; 4]), &[0.1]));
        // A masked view does not vote.
        assert!(close(&majority(&acts, &[false, false, true, true]), &[0.5]));
    }
}
