//! The paper's equations, in one place: attention pooling (eq:pool) over the workers'
//! critic values (eq:critic), the deviation of each worker's action from the others'
//! (eq:delta0), the modified reward (eq:r_c), and the exploration levels derived from the
//! deviation. Tensor versions train; the plain versions serve the acting path and tests.

use tch::{Kind, Tensor};

/// eq:pool — p^(w) = exp(g_w f_w) / sum_l exp(g_l f_l) over the live views only; dead or
/// masked views get weight 0 and the softmax renormalises over the rest.
/// `g`: [N], `f`: [B, N] (f_w = Q^(w)(s^(w), a^(w)), eq:critic), `live`: [B, N] bool.
pub fn attention_weights(g: &Tensor, f: &Tensor, live: &Tensor) -> Tensor {
    let logits = f * g.unsqueeze(0);
    let masked = logits.masked_fill(&live.logical_not(), f64::NEG_INFINITY);
    // A row with no live view would be NaN; give it zeros instead (nothing to attend to).
    let p = masked.softmax(1, Kind::Float);
    p.nan_to_num(0.0, 0.0, 0.0)
}

/// eq:pool — x_k = sum_w p^(w) x^(w). `p`: [B, N], `x`: [B, N, F] -> [B, F].
pub fn pooled_state(p: &Tensor, x: &Tensor) -> Tensor {
    (x * p.unsqueeze(-1)).sum_dim_intlist(1, false, Kind::Float)
}

/// eq:pool on plain numbers (the learner's acting path, one step).
pub fn attention_weights_plain(g: &[f64], f: &[f64], live: &[bool]) -> Vec<f64> {
    let max = (0..g.len()).filter(|&w| live[w]).map(|w| g[w] * f[w]).fold(f64::NEG_INFINITY, f64::max);
    let e: Vec<f64> = (0..g.len()).map(|w| if live[w] { (g[w] * f[w] - max).exp() } else { 0.0 }).collect();
    let z: f64 = e.iter().sum();
    if z > 0.0 { e.iter().map(|v| v / z).collect() } else { vec![0.0; g.len()] }
}

/// eq:delta0 — delta^(w)(A_k) = || a^(w) - mean_{v != w, v live} a^(v) ||^2 for each live w
/// (0 for dead views, and for a single live view, which has nobody to deviate from).
pub fn deviations(actions: &[Vec<f32>], live: &[bool]) -> Vec<f64> {
    let n_live = live.iter().filter(|&&l| l).count();
    (0..actions.len())
        .map(|w| {
            if !live[w] || n_live < 2 {
                return 0.0;
            }
            let dim = actions[w].len();
            (0..dim)
                .map(|d| {
                    let others: f64 =
                        (0..actions.len()).filter(|&v| v != w && live[v]).map(|v| actions[v][d] as f64).sum::<f64>()
                            / (n_live - 1) as f64;
                    (actions[w][d] as f64 - others).powi(2)
                })
                .sum()
        })
        .collect()
}

/// eq:r_c — r^c_k = r_k - gamma_r * (1/N_w) sum_w delta^(w)(A_k), averaged over live views.
pub fn modified_reward(reward: f64, deviation_weight: f64, deltas: &[f64], live: &[bool]) -> f64 {
    let n_live = live.iter().filter(|&&l| l).count();
    if n_live == 0 {
        return reward;
    }
    let mean: f64 = deltas.iter().zip(live).filter(|(_, l)| **l).map(|(d, _)| d).sum::<f64>() / n_live as f64;
    reward - deviation_weight * mean
}

/// eps^(w), linearly proportional to the mean of delta^(w) over the last T_w instances
/// (paper, Method section): eps^(w) = eps_scale * mean_T(delta^(w)) / dim(a), clamped to
/// [eps_min, eps_max]. Dividing by the action dimension makes delta a mean squared
/// per-dimension disagreement (0 when the workers agree, 4 at most for actions in [-1, 1]),
/// so one scale fits every task. eps^c is the mean of the eps^(w). Before any deviation is
/// measured, eps^(w) is `init` (`exploration.noise_std`, the DDPG level); a step with fewer than
/// two live views has nobody to deviate from and records nothing, so a run with one view stays at it
/// (ADRL with N_w = 1 is DDPG), and a transient loss of views keeps the windowed mean.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct ExplorationLevels {
    window: usize,
    scale: f64,
    min: f64,
    max: f64,
    init: f64,
    action_dim: usize,
    history: Vec<std::collections::VecDeque<f64>>,
}

impl ExplorationLevels {
    pub fn new(
        workers: usize,
        action_dim: usize,
        cfg: &adrl_common::config::AdrlConfig,
        init: f64,
    ) -> ExplorationLevels {
        ExplorationLevels {
            window: cfg.eps_window,
            scale: cfg.eps_scale,
            min: cfg.eps_min,
            max: cfg.eps_max,
            init,
            action_dim: action_dim.max(1),
            history: vec![Default::default(); workers],
        }
    }

    /// The deviations recorded by `saved` (a checkpoint's), under this config's settings:
    /// a resumed run with other `adrl.eps_*` values uses them.
    pub fn keep_history_of(&mut self, saved: ExplorationLevels) {
        for (h, mut s) in self.history.iter_mut().zip(saved.history) {
            while s.len() > self.window {
                s.pop_front();
            }
            *h = s;
        }
    }

    /// Record one step's deviations of the live views; a step with fewer than two live
    /// views has no deviation and is not recorded.
    pub fn record(&mut self, deltas: &[f64], live: &[bool]) {
        if live.iter().filter(|l| **l).count() < 2 {
            return;
        }
        for (w, h) in self.history.iter_mut().enumerate() {
            if live[w] {
                if h.len() == self.window {
                    h.pop_front();
                }
                h.push_back(deltas[w]);
            }
        }
    }

    pub fn mean_deviation(&self, w: usize) -> Option<f64> {
        let h = &self.history[w];
        (!h.is_empty()).then(|| h.iter().sum::<f64>() / h.len() as f64)
    }

    pub fn eps(&self, w: usize) -> f64 {
        match self.mean_deviation(w) {
            Some(m) => (self.scale * m / self.action_dim as f64).clamp(self.min, self.max),
            None => self.init,
        }
    }

    pub fn eps_global(&self) -> f64 {
        let n = self.history.len().max(1);
        (0..self.history.len()).map(|w| self.eps(w)).sum::<f64>() / n as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn t(v: &[f32], shape: &[i64]) -> Tensor {
        Tensor::from_slice(v).view(shape)
    }

    #[test]
    fn eq_pool_matches_hand_computed_softmax() {
        // g = [1, 2], f = [ln 2, 0] -> logits [ln 2, 0] -> p = [2/3, 1/3].
        let g = t(&[1.0, 2.0], &[2]);
        let f = t(&[std::f32::consts::LN_2, 0.0], &[1, 2]);
        let live = Tensor::ones([1, 2], (Kind::Bool, Device::Cpu));
        let p = attention_weights(&g, &f, &live);
        let p: Vec<f32> = Vec::try_from(p.view(-1)).unwrap();
        assert!((p[0] - 2.0 / 3.0).abs() < 1e-6 && (p[1] - 1.0 / 3.0).abs() < 1e-6, "{p:?}");
        // x = 2/3 [3, 0] + 1/3 [0, 3] = [2, 1].
        let x = t(&[3.0, 0.0, 0.0, 3.0], &[1, 2, 2]);
        let pooled: Vec<f32> = Vec::try_from(pooled_state(&t(&p, &[1, 2]), &x).view(-1)).unwrap();
        assert!((pooled[0] - 2.0).abs() < 1e-5 && (pooled[1] - 1.0).abs() < 1e-5, "{pooled:?}");
        let plain = attention_weights_plain(&[1.0, 2.0], &[std::f64::consts::LN_2, 0.0], &[true, true]);
        assert!((plain[0] - 2.0 / 3.0).abs() < 1e-12);
    }

    #[test]
    fn masked_views_get_zero_weight_and_the_rest_renormalise() {
        let g = t(&[1.0, 1.0, 1.0, 1.0], &[4]);
        let f = t(&[0.0, 1.0, 5.0, 1.0], &[1, 4]);
        let live = t(&[1.0, 1.0, 0.0, 1.0], &[1, 4]).to_kind(Kind::Bool);
        let p: Vec<f32> = Vec::try_from(attention_weights(&g, &f, &live).view(-1)).unwrap();
        let e = [1.0f32, std::f32::consts::E, 0.0, std::f32::consts::E];
        let z: f32 = e.iter().sum();
        for w in 0..4 {
            assert!((p[w] - e[w] / z).abs() < 1e-6, "{p:?}");
        }
        let none = Tensor::zeros([1, 4], (Kind::Bool, Device::Cpu));
        let p: Vec<f32> = Vec::try_from(attention_weights(&g, &f, &none).view(-1)).unwrap();
        assert_eq!(p, vec![0.0; 4]);
        assert_eq!(attention_weights_plain(&[1.0; 2], &[3.0, 1.0], &[false, true]), vec![0.0, 1.0]);
    }

    #[test]
    fn eq_delta0_and_eq_r_c_by_hand() {
        // N = 3, 2-d actions: a1 = (1,0), a2 = (0,0), a3 = (0,1).
        let a = vec![vec![1.0, 0.0], vec![0.0, 0.0], vec![0.0, 1.0]];
        let live = [true, true, true];
        let d = deviations(&a, &live);
        // delta1 = |(1,0) - (0,0.5)|^2 = 1.25; delta2 = |(0,0) - (0.5,0.5)|^2 = 0.5; delta3 = 1.25.
        assert!((d[0] - 1.25).abs() < 1e-12 && (d[1] - 0.5).abs() < 1e-12 && (d[2] - 1.25).abs() < 1e-12);
        // r^c = 2 - 0.1 * (1.25 + 0.5 + 1.25) / 3 = 1.9.
        assert!((modified_reward(2.0, 0.1, &d, &live) - 1.9).abs() < 1e-12);
    }

    #[test]
    fn deviation_with_two_views_and_with_a_masked_view() {
        // N = 2: each worker's deviation is the squared distance to the other.
        let a = vec![vec![0.5, -0.5], vec![-0.5, 0.5]];
        assert_eq!(deviations(&a, &[true, true]), vec![2.0, 2.0]);
        // Masking view 2 of three leaves the N = 2 case of views 0 and 1; view 2 counts 0.
        let a3 = vec![vec![0.5, -0.5], vec![-0.5, 0.5], vec![9.0, 9.0]];
        let d = deviations(&a3, &[true, true, false]);
        assert_eq!(d, vec![2.0, 2.0, 0.0]);
        assert!((modified_reward(1.0, 0.1, &d, &[true, true, false]) - 0.8).abs() < 1e-12);
        // One live view: nobody to deviate from, so no penalty.
        assert_eq!(deviations(&a3, &[false, true, false]), vec![0.0, 0.0, 0.0]);
    }

    #[test]
    fn eps_follows_the_windowed_mean_deviation_per_action_dimension() {
        let cfg = adrl_common::config::AdrlConfig {
            eps_window: 2,
            eps_scale: 1.0,
            eps_min: 0.0,
            eps_max: 1.0,
            ..Default::default()
        };
        // 2-d actions: eps = mean(delta) / 2.
        let mut e = ExplorationLevels::new(3, 2, &cfg, 0.3);
        assert_eq!(e.eps(0), 0.3);
        e.record(&[0.2, 1.0, 0.0], &[true, true, false]);
        e.record(&[0.4, 1.0, 0.0], &[true, true, false]);
        e.record(&[0.6, 1.0, 0.0], &[true, false, true]);
        // Window 2: view 0 keeps [0.4, 0.6] -> 0.5 / 2; view 1 keeps [1, 1] -> 1 / 2.
        assert!((e.eps(0) - 0.25).abs() < 1e-12 && (e.eps(1) - 0.5).abs() < 1e-12);
        assert!((e.eps(2) - 0.0).abs() < 1e-12);
        assert!((e.eps_global() - 0.25).abs() < 1e-12);
    }

    #[test]
    fn eps_moves_between_its_bounds_as_the_deviation_changes_and_stays_at_init_with_one_view() {
        let cfg = adrl_common::config::AdrlConfig {
            eps_window: 10,
            eps_scale: 1.0,
            eps_min: 0.05,
            eps_max: 0.5,
            ..Default::default()
        };
        // A deviation that grows from 0 to 1.5 per dimension (3-d actions) over 100 steps:
        // eps follows it, rising through intermediate values, from eps_min to eps_max.
        let mut e = ExplorationLevels::new(2, 3, &cfg, 0.3);
        let mut seen = Vec::new();
        for k in 0..100 {
            let d = 3.0 * 1.5 * k as f64 / 99.0;
            e.record(&[d, d], &[true, true]);
            seen.push(e.eps(0));
        }
        assert!((seen[0] - 0.05).abs() < 1e-12, "agreeing workers: eps_min");
        assert!((seen[99] - 0.5).abs() < 1e-12, "strong disagreement: eps_max");
        assert!(seen.windows(2).all(|w| w[1] >= w[0]), "monotone in the deviation");
        let between = seen.iter().filter(|&&x| x > 0.06 && x < 0.49).count();
        assert!(between > 20, "eps switched between its bounds instead of moving: {between} values in between");
        // ... and back down when the workers come to agree.
        for _ in 0..10 {
            e.record(&[0.3, 0.3], &[true, true]);
        }
        assert!((e.eps(0) - 0.1).abs() < 1e-9, "{}", e.eps(0));
        // One live view: no deviation, nothing recorded, eps stays at the DDPG level.
        let mut one = ExplorationLevels::new(2, 3, &cfg, 0.3);
        for _ in 0..50 {
            one.record(&deviations(&[vec![0.9; 3], vec![-0.9; 3]], &[true, false]), &[true, false]);
        }
        assert_eq!((one.eps(0), one.eps(1), one.eps_global()), (0.3, 0.3, 0.3));
    }
}
