//! The statistics of the reports: confidence intervals and differences between methods
//! from a hierarchical bootstrap over seeds x episodes.
//!
//! Evaluation episodes of one seed share that seed's policy, so they are not independent
//! samples of a method: resampling them alone would make every interval far too narrow.
//! Each bootstrap replicate resamples the seeds with replacement, then the episodes within
//! each drawn seed, and takes the mean of all drawn episodes. With 3 seeds the intervals
//! are wide; that is the honest answer at that many seeds.

use rand::{RngExt, SeedableRng, rngs::StdRng};

/// Replicates per interval.
pub const REPLICATES: usize = 2000;

/// Samples of one method: one vector of per-episode values per seed.
pub type Seeds = Vec<Vec<f64>>;

fn replicate(groups: &Seeds, rng: &mut StdRng) -> f64 {
    let mut sum = 0.0;
    let mut n = 0usize;
    for _ in 0..groups.len() {
        let g = &groups[rng.random_range(0..groups.len())];
        for _ in 0..g.len() {
            sum += g[rng.random_range(0..g.len())];
            n += 1;
        }
    }
    sum / n.max(1) as f64
}

fn interval(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    (at(0.025), at(0.975))
}

/// The seeds that have episodes: a seed without any (an old evaluation file) must not count
/// as a replicate of mean 0.
fn with_episodes(groups: &Seeds) -> Seeds {
    groups.iter().filter(|g| !g.is_empty()).cloned().collect()
}

/// 95% interval of the mean (percentile bootstrap, fixed seed: reports regenerate equal).
pub fn mean_ci(groups: &Seeds) -> (f64, f64) {
    let groups = &with_episodes(groups);
    if groups.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mut rng = StdRng::seed_from_u64(0x5eed);
    interval((0..REPLICATES).map(|_| replicate(groups, &mut rng)).collect())
}

/// 95% interval of mean(a) - mean(b), each resampled independently; the difference is
/// significant at 5% when the interval excludes 0.
pub fn difference_ci(a: &Seeds, b: &Seeds) -> (f64, f64) {
    let (a, b) = (&with_episodes(a), &with_episodes(b));
    if a.is_empty() || b.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mut rng = StdRng::seed_from_u64(0xd1ff);
    interval((0..REPLICATES).map(|_| replicate(a, &mut rng) - replicate(b, &mut rng)).collect())
}

/// "+0.12 [0.03, 0.20]*" with a star where the interval excludes 0, and no star but
/// "(1 seed)" where a side has a single seed: its interval then covers that one policy's
/// episodes, so it can tell two policies apart, not two methods.
pub fn fmt_difference(a: &Seeds, b: &Seeds) -> String {
    fmt_difference_to(a, b, 2)
}

/// `fmt_difference` with `decimals` places (returns are in the hundreds, fractions near 1).
pub fn fmt_difference_to(a: &Seeds, b: &Seeds, decimals: usize) -> String {
    let all = |g: &Seeds| g.iter().flatten().copied().collect::<Vec<_>>();
    let (ma, mb) = (crate::eval::mean_std(&all(a)).0, crate::eval::mean_std(&all(b)).0);
    let (lo, hi) = difference_ci(a, b);
    let seeds = |g: &Seeds| g.iter().filter(|episodes| !episodes.is_empty()).count();
    let star = if seeds(a).min(seeds(b)) < 2 {
        " (1 seed)"
    } else if lo > 0.0 || hi < 0.0 {
        "*"
    } else {
        ""
    };
    let d = decimals;
    format!("{:+.d$} [{lo:+.d$}, {hi:+.d$}]{star}", ma - mb)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_difference_with_a_one_seed_side_is_not_called_significant() {
        let two: Seeds = vec![vec![10.0, 10.5, 9.5], vec![11.0, 10.0, 10.5]];
        let other: Seeds = vec![vec![1.0, 1.5, 0.5], vec![2.0, 1.0, 1.5]];
        assert!(fmt_difference_to(&two, &other, 1).ends_with("]*"), "{}", fmt_difference_to(&two, &other, 1));
        let one: Seeds = vec![vec![1.0, 1.6, 0.5], vec![]];
        let text = fmt_difference_to(&two, &one, 1);
        assert!(text.starts_with("+9.2 [") && text.ends_with("] (1 seed)"), "{text}");
    }

    #[test]
    fn a_seed_without_episodes_does_not_pull_the_interval_to_zero() {
        let seeds: Seeds = vec![vec![10.0, 11.0, 9.0], vec![10.5, 9.5]];
        let with_empty: Seeds = vec![vec![10.0, 11.0, 9.0], vec![], vec![10.5, 9.5]];
        assert_eq!(mean_ci(&with_empty), mean_ci(&seeds));
        assert!(mean_ci(&with_empty).0 > 9.0, "{:?}", mean_ci(&with_empty));
        assert!(mean_ci(&vec![vec![]]).0.is_nan());
    }

    #[test]
    fn intervals_cover_the_mean_and_widen_with_disagreeing_seeds() {
        // Three seeds that agree: a narrow interval around 1.
        let agree: Seeds = (0..3).map(|s| (0..50).map(|k| 1.0 + 0.01 * ((k + s) % 5) as f64).collect()).collect();
        let (lo, hi) = mean_ci(&agree);
        assert!(lo < 1.03 && hi > 1.01 && hi - lo < 0.05, "[{lo}, {hi}]");
        // Three seeds that disagree (policies of different quality): wide, whatever the
        // number of episodes per seed.
        let disagree: Seeds = [0.5, 1.0, 1.5].iter().map(|&m| vec![m; 100]).collect();
        let (lo, hi) = mean_ci(&disagree);
        assert!(lo <= 0.7 && hi >= 1.3, "[{lo}, {hi}]");
        // A difference of 1 between agreeing methods is significant; 0 between equals is not.
        let shifted: Seeds = agree.iter().map(|g| g.iter().map(|x| x + 1.0).collect()).collect();
        assert!(fmt_difference(&shifted, &agree).ends_with('*'));
        assert!(!fmt_difference(&agree, &agree).ends_with('*'));
        assert!(mean_ci(&vec![vec![]]).0.is_nan());
    }
}
