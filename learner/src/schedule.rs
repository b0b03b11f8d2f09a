//! ADRL's two-stage schedule, spread over the run's budget of environment steps: M
//! iterations, each a workers' stage then a global stage, with M_w / M_c going from 10 at
//! the first iteration to 0.1 at the last (paper, Setup paragraph), geometrically, so the
//! middle iteration of an odd M splits evenly.
//!
//! The paper counts M_w and M_c in episodes: in the workers' stage every one of the N
//! workers runs its own episodes at once, in the global stage one world runs. Here the
//! ratio is kept in ticks (an episode of each worker takes as many ticks as one global
//! episode) and converted to environment steps: a workers'-stage tick is N steps, a global
//! tick one. Iteration i gets budget B_i = total / M; its global stage gets
//! B_i / (N r_i + 1) steps and its workers' stage the rest (r_i = M_w / M_c). The position
//! is a function of the environment steps taken, so a resumed run (or a changed budget)
//! lands where it should, and training never stops before the budget is spent.

use adrl_common::config::AdrlConfig;
use adrl_common::protocol::Stage;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone)]
pub struct Schedule {
    pub iterations: usize,
    pub ratio_first: f64,
    pub ratio_last: f64,
    /// Environment steps of the whole schedule (`run.total_steps`).
    pub total_steps: u64,
    /// N: environment steps per workers'-stage tick.
    pub workers: usize,
    /// Cumulative end (in environment steps) of every stage: workers 0, global 0, workers 1, ...
    ends: Vec<u64>,
}

/// Where a run is in the schedule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SchedulePosition {
    /// 0-based; equals `iterations` when the schedule is over.
    pub iteration: usize,
    pub lockstep: bool,
    /// Environment step at which the current stage ends.
    pub stage_end: u64,
}

impl Schedule {
    pub fn new(cfg: &AdrlConfig, total_steps: u64, workers: usize) -> Schedule {
        let mut s = Schedule {
            iterations: cfg.iterations,
            ratio_first: cfg.stage_ratio_first,
            ratio_last: cfg.stage_ratio_last,
            total_steps,
            workers: workers.max(1),
            ends: Vec::new(),
        };
        let m = s.iterations as u64;
        let mut end = 0;
        for it in 0..s.iterations {
            let budget = total_steps * (it as u64 + 1) / m - total_steps * it as u64 / m;
            let (w, g) = s.split(it, budget);
            end += w;
            s.ends.push(end);
            end += g;
            s.ends.push(end);
        }
        s
    }

    /// M_w / M_c at iteration `it` (0-based).
    pub fn ratio(&self, it: usize) -> f64 {
        if self.iterations <= 1 {
            return self.ratio_first;
        }
        let t = it as f64 / (self.iterations - 1) as f64;
        (self.ratio_first.ln() * (1.0 - t) + self.ratio_last.ln() * t).exp()
    }

    /// (workers' stage, global stage) environment steps of iteration `it` with `budget`.
    fn split(&self, it: usize, budget: u64) -> (u64, u64) {
        let nr = self.workers as f64 * self.ratio(it);
        let global = (budget as f64 / (nr + 1.0)).round() as u64;
        (budget - global.min(budget), global.min(budget))
    }

    /// (workers' stage, global stage) environment steps of iteration `it`.
    pub fn stage_steps(&self, it: usize) -> (u64, u64) {
        let start = if it == 0 { 0 } else { self.ends[2 * it - 1] };
        (self.ends[2 * it] - start, self.ends[2 * it + 1] - self.ends[2 * it])
    }

    /// The position after `env_steps` environment steps.
    pub fn position(&self, env_steps: u64) -> SchedulePosition {
        match self.ends.iter().position(|&end| env_steps < end) {
            Some(k) => SchedulePosition { iteration: k / 2, lockstep: k % 2 == 1, stage_end: self.ends[k] },
            None => SchedulePosition { iteration: self.iterations, lockstep: false, stage_end: self.total_steps },
        }
    }

    pub fn stage(pos: &SchedulePosition) -> Stage {
        if pos.lockstep { Stage::Lockstep } else { Stage::Independent }
    }

    pub fn finished(&self, pos: &SchedulePosition) -> bool {
        pos.iteration >= self.iterations
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(iterations: usize) -> AdrlConfig {
        AdrlConfig { iterations, ..Default::default() }
    }

    #[test]
    fn papers_ratios_at_first_middle_and_last_iteration() {
        let s = Schedule::new(&cfg(101), 1_010_000, 4);
        assert!((s.ratio(0) - 10.0).abs() < 1e-9);
        assert!((s.ratio(50) - 1.0).abs() < 1e-9);
        assert!((s.ratio(100) - 0.1).abs() < 1e-9);
        // 10,000 steps per iteration; ticks of the two stages in the ratio M_w / M_c:
        // workers' ticks = steps / 4.
        for it in [0, 50, 100] {
            let (w, g) = s.stage_steps(it);
            assert_eq!(w + g, 10_000);
            let ticks_ratio = (w as f64 / 4.0) / g as f64;
            assert!((ticks_ratio - s.ratio(it)).abs() / s.ratio(it) < 0.01, "it {it}: {w} / {g}");
        }
        // The paper's M = 100: the ratio still runs 10 -> 0.1 end to end.
        let p = Schedule::new(&cfg(100), 30_000_000, 4);
        assert!((p.ratio(0) - 10.0).abs() < 1e-9 && (p.ratio(99) - 0.1).abs() < 1e-9);
    }

    #[test]
    fn stages_alternate_cover_the_budget_exactly_and_the_schedule_ends() {
        let s = Schedule::new(&cfg(3), 1000, 2);
        let total: u64 = (0..3).map(|it| s.stage_steps(it).0 + s.stage_steps(it).1).sum();
        assert_eq!(total, 1000, "every environment step of the budget belongs to a stage");
        let mut last = s.position(0);
        assert_eq!((last.iteration, last.lockstep), (0, false));
        let mut switches = 0;
        for e in 1..1000 {
            let p = s.position(e);
            if p != last {
                switches += 1;
                assert_eq!(p.lockstep, !last.lockstep, "stages alternate");
                assert_eq!(e, last.stage_end, "a stage ends at its boundary");
                last = p;
            }
        }
        assert_eq!(switches, 5, "3 iterations of 2 stages");
        assert!(!s.finished(&s.position(999)) && s.finished(&s.position(1000)));
        assert_eq!(s.position(1000).iteration, 3);
    }
}
