//! How long an actor waits for a learner that went silent, and what it says meanwhile.

use std::time::Duration;

use adrl_common::config::Config;

/// How long the actor waits for a learner that went silent, and what it says meanwhile: one
/// line after 5 s, then each time the silence has doubled, naming the deadline's key.
pub(crate) struct LearnerSilence {
    deadline: Duration,
    key: &'static str,
    remote: bool,
    next_note: Duration,
}

impl LearnerSilence {
    const FIRST_NOTE: Duration = Duration::from_secs(5);

    pub fn new(cfg: &Config, remote: bool) -> LearnerSilence {
        let (ms, key) = if remote {
            (cfg.runtime.remote_learner_deadline_ms, "runtime.remote_learner_deadline_ms")
        } else {
            (cfg.runtime.learner_deadline_ms, "runtime.learner_deadline_ms")
        };
        LearnerSilence { deadline: Duration::from_millis(ms), key, remote, next_note: Self::FIRST_NOTE }
    }

    pub fn heard(&mut self) {
        self.next_note = Self::FIRST_NOTE;
    }

    /// After `silent` without a control: whether to say something, or to give up.
    pub fn check(&mut self, id: usize, silent: Duration) -> Silence {
        let (s, limit) = (silent.as_secs_f64(), self.deadline.as_secs_f64());
        if silent > self.deadline {
            return Silence::GiveUp(format!(
                "actor {id}: no word from the learner for {s:.1} s ({}); exiting",
                self.key
            ));
        }
        if silent < self.next_note || silent + Self::FIRST_NOTE >= self.deadline {
            return Silence::Quiet;
        }
        self.next_note = silent * 2;
        let how = if self.remote { "; the connection is retried by itself" } else { "" };
        Silence::Note(format!(
            "actor {id}: no word from the learner for {s:.0} s: waiting for it{how} (exits after {limit:.0} s, {})",
            self.key
        ))
    }
}

#[derive(Debug, PartialEq)]
pub(crate) enum Silence {
    Quiet,
    Note(String),
    GiveUp(String),
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(silence: &mut LearnerSilence, secs: f64) -> Silence {
        silence.check(2, Duration::from_secs_f64(secs))
    }

    #[test]
    fn a_silent_learner_is_noted_as_the_wait_doubles_and_given_up_at_the_deadline() {
        let mut cfg = Config::default();
        cfg.runtime.remote_learner_deadline_ms = 60_000;
        let mut remote = LearnerSilence::new(&cfg, true);
        assert_eq!(at(&mut remote, 4.0), Silence::Quiet);
        let Silence::Note(line) = at(&mut remote, 5.0) else { panic!("no note at 5 s") };
        assert!(line.contains("waiting for it") && line.contains("runtime.remote_learner_deadline_ms"), "{line}");
        assert_eq!(at(&mut remote, 9.0), Silence::Quiet);
        assert!(matches!(at(&mut remote, 10.0), Silence::Note(_)));
        assert!(matches!(at(&mut remote, 20.0), Silence::Note(_)));
        // No note just before the deadline (the exit line follows it), then the exit.
        assert_eq!(at(&mut remote, 58.0), Silence::Quiet);
        let Silence::GiveUp(line) = at(&mut remote, 60.5) else { panic!("not given up past the deadline") };
        assert!(line.contains("exiting"), "{line}");
        // Heard again: the notes start over.
        remote.heard();
        assert!(matches!(at(&mut remote, 5.0), Silence::Note(_)));
    }

    #[test]
    fn a_local_actor_waits_the_local_deadline_a_remote_one_longer() {
        let cfg = Config::default();
        let (mut local, mut remote) = (LearnerSilence::new(&cfg, false), LearnerSilence::new(&cfg, true));
        let past_local = cfg.runtime.learner_deadline_ms as f64 / 1e3 + 1.0;
        let Silence::GiveUp(line) = at(&mut local, past_local) else {
            panic!("a local actor waited past its deadline")
        };
        assert!(line.contains("runtime.learner_deadline_ms"), "{line}");
        assert!(!matches!(at(&mut remote, past_local), Silence::GiveUp(_)), "a remote actor gave up as early");
    }
}
