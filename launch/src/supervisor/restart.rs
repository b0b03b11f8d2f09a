//! When the supervisor starts a dead process again: pure decisions on exit statuses and
//! clocks, so that they can be tested without processes.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// A learner that keeps dying is a bug to report, not to hide behind restarts: killed this
/// many times within `LEARNER_RESTART_WINDOW`, it is crash-looping and the run stops. Killed
/// less often it is restarted every time, so a long run outlives sporadic kills (an OOM
/// killer, a host's maintenance) however many there are over its days.
pub const MAX_LEARNER_RESTARTS: usize = 3;
pub const LEARNER_RESTART_WINDOW: Duration = Duration::from_secs(60);

/// What to do about a learner that ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LearnerVerdict {
    /// Start it again: the `n`-th restart within the window.
    Restart { n: usize },
    /// It exited by itself (an error such as a bad config or a corrupt checkpoint would
    /// only repeat, a clean exit is the run's end): the run ends with its status.
    Ended,
    /// Killed `MAX_LEARNER_RESTARTS + 1` times within the window: the run ends.
    CrashLooping,
}

/// The learner's recent restarts.
#[derive(Debug, Default)]
pub struct LearnerRestarts {
    recent: VecDeque<Instant>,
}

impl LearnerRestarts {
    /// The verdict on a learner that ended at `now`, killed by a signal (no exit code) or
    /// not; a restart is recorded.
    pub fn decide(&mut self, killed: bool, now: Instant) -> LearnerVerdict {
        if !killed {
            return LearnerVerdict::Ended;
        }
        self.recent.retain(|t| now.duration_since(*t) < LEARNER_RESTART_WINDOW);
        if self.recent.len() >= MAX_LEARNER_RESTARTS {
            return LearnerVerdict::CrashLooping;
        }
        self.recent.push_back(now);
        LearnerVerdict::Restart { n: self.recent.len() }
    }
}

/// An actor's back-off: 0.5 s after its first death, doubling to at most 10 s while it
/// keeps dying young, back to 0.5 s once it has lived `SETTLED`.
#[derive(Debug, Clone)]
pub struct ActorRestart {
    backoff: Duration,
    due: Option<Instant>,
}

const FIRST_BACKOFF: Duration = Duration::from_millis(500);
const MAX_BACKOFF: Duration = Duration::from_secs(10);
const SETTLED: Duration = Duration::from_secs(30);

impl Default for ActorRestart {
    fn default() -> Self {
        ActorRestart { backoff: FIRST_BACKOFF, due: None }
    }
}

impl ActorRestart {
    /// An actor that lived `up` exited at `now` with `code` (None: killed by a signal).
    /// Returns the wait before its restart, or None for an actor told to stop (exit 0).
    /// (An actor that gave up on a silent learner is restarted like a crashed one: the
    /// learner is alive, or the supervisor would have noticed.)
    pub fn exited(&mut self, code: Option<i32>, up: Duration, now: Instant) -> Option<Duration> {
        if code == Some(0) {
            return None;
        }
        if up > SETTLED {
            self.backoff = FIRST_BACKOFF;
        }
        let wait = self.backoff;
        self.due = Some(now + wait);
        self.backoff = (self.backoff * 2).min(MAX_BACKOFF);
        Some(wait)
    }

    /// Whether its restart is due at `now` (true once per death).
    pub fn take_due(&mut self, now: Instant) -> bool {
        let due = self.due.is_some_and(|t| now >= t);
        if due {
            self.due = None;
        }
        due
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_killed_learner_is_restarted_until_it_dies_four_times_within_a_minute() {
        let mut r = LearnerRestarts::default();
        let t0 = Instant::now();
        for n in 1..=3 {
            assert_eq!(r.decide(true, t0 + Duration::from_secs(n as u64)), LearnerVerdict::Restart { n });
        }
        assert_eq!(r.decide(true, t0 + Duration::from_secs(10)), LearnerVerdict::CrashLooping);
    }

    #[test]
    fn sporadic_learner_kills_are_restarted_however_many() {
        let mut r = LearnerRestarts::default();
        let t0 = Instant::now();
        for k in 0..20u64 {
            // One kill every 25 s: at most three within any 60 s.
            let v = r.decide(true, t0 + Duration::from_secs(25 * k));
            assert!(matches!(v, LearnerVerdict::Restart { .. }), "kill {k}: {v:?}");
        }
    }

    #[test]
    fn a_learner_that_exits_by_itself_is_never_restarted() {
        let mut r = LearnerRestarts::default();
        assert_eq!(r.decide(false, Instant::now()), LearnerVerdict::Ended);
        // ... and that does not count as a restart.
        assert_eq!(r.decide(true, Instant::now()), LearnerVerdict::Restart { n: 1 });
    }

    #[test]
    fn an_actor_told_to_stop_is_not_restarted() {
        let mut a = ActorRestart::default();
        let now = Instant::now();
        assert_eq!(a.exited(Some(0), Duration::from_secs(1), now), None);
        assert!(!a.take_due(now + Duration::from_secs(60)));
    }

    #[test]
    fn an_actor_that_keeps_dying_young_waits_longer_up_to_ten_seconds() {
        let mut a = ActorRestart::default();
        let t0 = Instant::now();
        let waits: Vec<f64> =
            (0..7).map(|_| a.exited(None, Duration::from_secs(1), t0).unwrap().as_secs_f64()).collect();
        assert_eq!(waits, [0.5, 1.0, 2.0, 4.0, 8.0, 10.0, 10.0]);
        // After a life longer than 30 s it starts at 0.5 s again.
        assert_eq!(a.exited(Some(1), Duration::from_secs(31), t0), Some(Duration::from_millis(500)));
    }

    #[test]
    fn an_actor_restart_is_due_once_after_its_wait() {
        let mut a = ActorRestart::default();
        let t0 = Instant::now();
        a.exited(Some(3), Duration::from_secs(1), t0);
        assert!(!a.take_due(t0 + Duration::from_millis(499)));
        assert!(a.take_due(t0 + Duration::from_millis(500)));
        assert!(!a.take_due(t0 + Duration::from_secs(5)));
    }
}
