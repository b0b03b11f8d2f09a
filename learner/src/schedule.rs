//! The two-stage schedule: M iterations, each M_w episodes of the workers' stage then M_c
//! episodes of the global stage, with M_w/M_c going from 10 at the first iteration to 0.1 at
//! the last (paper, Setup paragraph). The ratio moves geometrically, so the middle
//! iteration of an odd M splits evenly.

use adrl_common::config::AdrlConfig;
use adrl_common::protocol::Stage;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone)]
pub struct Schedule {
    pub iterations: usize,
    pub episodes_per_iteration: usize,
    pub ratio_first: f64,
    pub ratio_last: f64,
}

/// Where a run is in the schedule; goes into checkpoints.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SchedulePosition {
    pub iteration: usize,
    pub lockstep: bool,
    /// Episodes finished in the current stage (workers' stage: averaged over live actors).
    pub episodes_in_stage: f64,
}

impl Schedule {
    pub fn new(cfg: &AdrlConfig) -> Schedule {
        Schedule {
            iterations: cfg.iterations,
            episodes_per_iteration: cfg.episodes_per_iteration,
            ratio_first: cfg.stage_ratio_first,
            ratio_last: cfg.stage_ratio_last,
        }
    }

    /// M_w / M_c at iteration `it` (0-based).
    pub fn ratio(&self, it: usize) -> f64 {
        if self.iterations <= 1 {
            return self.ratio_first;
        }
        let t = it as f64 / (self.iterations - 1) as f64;
        (self.ratio_first.ln() * (1.0 - t) + self.ratio_last.ln() * t).exp()
    }

    /// (M_w, M_c) at iteration `it`: each stage gets at least one episode.
    pub fn episodes(&self, it: usize) -> (usize, usize) {
        let e = self.episodes_per_iteration;
        let r = self.ratio(it);
        let m_w = ((e as f64 * r / (1.0 + r)).round() as usize).clamp(1, e - 1);
        (m_w, e - m_w)
    }

    pub fn start(&self) -> SchedulePosition {
        SchedulePosition { iteration: 0, lockstep: false, episodes_in_stage: 0.0 }
    }

    pub fn stage(pos: &SchedulePosition) -> Stage {
        if pos.lockstep { Stage::Lockstep } else { Stage::Independent }
    }

    /// Count finished episodes; move to the next stage when this one has its share.
    /// Returns true when the stage changed. `None` position means the schedule is over.
    pub fn advance(&self, pos: &mut SchedulePosition, finished: f64) -> bool {
        pos.episodes_in_stage += finished;
        let (m_w, m_c) = self.episodes(pos.iteration);
        let quota = if pos.lockstep { m_c } else { m_w } as f64;
        if pos.episodes_in_stage + 1e-9 < quota {
            return false;
        }
        pos.episodes_in_stage = 0.0;
        if pos.lockstep {
            pos.iteration += 1;
        }
        pos.lockstep = !pos.lockstep;
        true
    }

    pub fn finished(&self, pos: &SchedulePosition) -> bool {
        pos.iteration >= self.iterations
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn papers_ratios_at_first_middle_and_last_iteration() {
        let s = Schedule::new(&AdrlConfig { iterations: 101, episodes_per_iteration: 22, ..Default::default() });
        assert!((s.ratio(0) - 10.0).abs() < 1e-9);
        assert!((s.ratio(50) - 1.0).abs() < 1e-9);
        assert!((s.ratio(100) - 0.1).abs() < 1e-9);
        assert_eq!(s.episodes(0), (20, 2));
        assert_eq!(s.episodes(50), (11, 11));
        assert_eq!(s.episodes(100), (2, 20));
        // The paper's M = 100: the ratio still runs 10 -> 0.1 end to end.
        let p = Schedule::new(&AdrlConfig::default());
        assert_eq!(p.episodes(0), (20, 2));
        assert_eq!(p.episodes(99), (2, 20));
    }

    #[test]
    fn stages_alternate_and_the_schedule_ends() {
        let s = Schedule::new(&AdrlConfig { iterations: 2, episodes_per_iteration: 4, ..Default::default() });
        let mut pos = s.start();
        assert_eq!(s.episodes(0), (3, 1));
        assert!(!s.advance(&mut pos, 2.5));
        assert!(s.advance(&mut pos, 0.5) && pos.lockstep);
        assert!(s.advance(&mut pos, 1.0) && !pos.lockstep && pos.iteration == 1);
        assert_eq!(s.episodes(1), (1, 3));
        assert!(s.advance(&mut pos, 1.0) && pos.lockstep);
        assert!(!s.finished(&pos));
        assert!(s.advance(&mut pos, 3.0));
        assert!(s.finished(&pos));
    }
}
