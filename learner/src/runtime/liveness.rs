//! Who is there: each actor's slot (absent, joining, live), hellos and goodbyes, the
//! tick's deadline, and the checks every received sample passes before anything trusts it.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use adrl_common::protocol::{self, Control, Received, Rejected, StepHeader, Via, flags};
use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::Learner;
use super::ports::Ports;
use super::report::ActorStats;
use crate::algorithms::Reply;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SlotState {
    Absent,
    Joining,
    Live,
}

pub struct Slot {
    pub state: SlotState,
    pub incarnation: u32,
    pub last_seen: Instant,
    /// Last answer of an incarnation that died; cleared when the actor rejoins.
    pub lost_at: Option<Instant>,
    pub ep_return: f64,
    pub ep_len: u64,
    /// The actor's episode that its own steps continue (independent and directed stages).
    /// None when the learner holds no episode of this actor that a step could continue
    /// (never started, ended, or a step of it was lost): the next step control resets it.
    pub episode: Option<u64>,
}

impl Slot {
    pub fn new(now: Instant) -> Slot {
        Slot {
            state: SlotState::Absent,
            incarnation: 0,
            last_seen: now,
            lost_at: None,
            ep_return: 0.0,
            ep_len: 0,
            episode: None,
        }
    }
}

/// Of the addressed actors (`addressed`), those whose episode the learner does not know
/// and must therefore start anew. An answer that came after its tick closed (a restarted
/// actor answering a control meant for its dead incarnation, or a late one) is dropped as
/// stale, while the actor goes on with the episode that step began or continued: without
/// this reset its next steps would join two episodes in the replay.
pub fn unknown_episodes(slots: &[Slot], addressed: u32) -> u32 {
    mask_of(slots, |s| s.episode.is_none()) & addressed
}

/// Whether a message of view `w` that came `via` may be used, given which transport the
/// view is granted to (`remote`: listed in `runtime.remote_views`) and, for a hello, whether
/// another incarnation holds the view and is alive. Views are granted, not claimed: a
/// network peer never speaks for a local view (nor a local process for a remote one), and
/// a remote view's actor is displaced only once it is dead (a local one's by its restart,
/// which only the supervisor makes).
pub fn admission(via: Via, remote: bool, hello_of_another: Option<bool>) -> Result<(), Rejected> {
    if (via == Via::Remote) != remote {
        return Err(Rejected::NotGranted);
    }
    match hello_of_another {
        Some(true) if via == Via::Remote => Err(Rejected::ViewTaken),
        _ => Ok(()),
    }
}

/// Bit mask of the slots in `state`.
pub fn mask_of(slots: &[Slot], pred: impl Fn(&Slot) -> bool) -> u32 {
    slots.iter().enumerate().filter(|(_, s)| pred(s)).fold(0, |m, (w, _)| m | (1 << w))
}

impl Learner {
    pub(super) fn live_mask(&self) -> u32 {
        mask_of(&self.slots, |s| s.state == SlotState::Live)
    }

    /// Actors that said hello (live or joining).
    pub(super) fn available_mask(&self) -> u32 {
        mask_of(&self.slots, |s| s.state != SlotState::Absent)
    }

    /// Joining actors addressed by `c` are live from now on.
    pub(super) fn admit(&mut self, c: &Control) {
        for w in (0..self.views).filter(|w| c.expect_mask & (1 << w) != 0) {
            if self.slots[w].state == SlotState::Joining {
                self.slots[w].state = SlotState::Live;
                self.counters.actors[w].joins += 1;
                if let Some(t) = self.slots[w].lost_at.take() {
                    let st = &mut self.counters.actors[w];
                    st.last_rejoin_s = t.elapsed().as_secs_f64();
                    eprintln!(
                        "learner: actor {w} rejoined at tick {} ({:?} stage), {:.2} s after its last answer",
                        c.tick, c.stage, st.last_rejoin_s
                    );
                }
            }
        }
    }

    /// Drain the steps services for up to `wait`; answers to `tick` go into `pending`.
    pub(super) fn poll(
        &mut self,
        ports: &mut Ports,
        wait: Duration,
        mut pending: Option<(&Control, &mut BTreeMap<usize, Reply>)>,
    ) -> Result<()> {
        if !wait.is_zero() {
            ports.wait(wait)?;
        }
        ports.drain(&mut |via, received| match received {
            Received::Step(h, payload) => {
                self.accept(via, h, payload, pending.as_mut().map(|(c, r)| (*c, &mut **r)));
            }
            Received::Malformed(len) => self.reject(Rejected::Malformed, &StepHeader::default(), len),
        })
    }

    fn reject(&mut self, why: Rejected, h: &StepHeader, len: usize) {
        let r = &mut self.counters.rejected;
        let count = match why {
            Rejected::WrongVersion => &mut r.wrong_version,
            Rejected::UnknownActor => &mut r.unknown_actor,
            Rejected::WrongSize => &mut r.wrong_size,
            Rejected::Malformed => &mut r.malformed,
            Rejected::NotGranted => &mut r.not_granted,
            Rejected::ViewTaken => &mut r.view_taken,
        };
        *count += 1;
        let first_of_its_kind = *count == 1;
        let total = r.total();
        if !(first_of_its_kind || total.is_power_of_two()) {
            return;
        }
        let (w, pid) = (h.actor_id, h.incarnation);
        match why {
            Rejected::NotGranted => eprintln!(
                "learner: refused view {w}'s messages from pid {pid}: that transport is not granted the view (runtime.remote_views = {:?} are the network's); {total} rejected so far",
                self.cfg.runtime.remote_views
            ),
            Rejected::ViewTaken => eprintln!(
                "learner: refused a second claimant of view {w} (pid {pid}): its actor (pid {}) is alive; {total} rejected so far",
                self.slots.get(w as usize).map_or(0, |s| s.incarnation)
            ),
            _ => eprintln!(
                "learner: rejected a step message ({why:?}: version {}, actor {w}, {len} bytes); {total} rejected so far",
                h.version,
            ),
        }
    }

    /// One received step message, from either transport.
    fn accept(
        &mut self,
        via: Via,
        h: StepHeader,
        payload: &[u8],
        pending: Option<(&Control, &mut BTreeMap<usize, Reply>)>,
    ) {
        if let Err(why) = h.check(payload.len(), self.views, self.frame_len) {
            self.reject(why, &h, payload.len());
            return;
        }
        let w = h.actor_id as usize;
        let slot = &self.slots[w];
        let deadline = Duration::from_millis(self.cfg.runtime.actor_deadline_ms);
        let another_alive = (h.flags & flags::HELLO != 0).then(|| {
            slot.state != SlotState::Absent && slot.incarnation != h.incarnation && slot.last_seen.elapsed() < deadline
        });
        if let Err(why) = admission(via, self.cfg.runtime.remote_views.contains(&w), another_alive) {
            self.reject(why, &h, payload.len());
            return;
        }
        if h.flags & flags::HELLO != 0 {
            self.hello(w, h.incarnation);
            return;
        }
        if h.flags & flags::BYE != 0 {
            if self.slots[w].incarnation == h.incarnation && self.slots[w].state != SlotState::Absent {
                eprintln!("learner: actor {w} said goodbye");
                self.slots[w].state = SlotState::Absent;
            }
            return;
        }
        let slot = &mut self.slots[w];
        match pending {
            Some((ctrl, replies))
                if h.tick == ctrl.tick
                    && ctrl.expect_mask & (1 << w) != 0
                    && slot.incarnation == h.incarnation
                    && !replies.contains_key(&w) =>
            {
                slot.last_seen = Instant::now();
                let (frame, features) = protocol::split_step_payload(&h, payload);
                let st = &mut self.counters.actors[w];
                st.received += 1;
                st.param_version_seen = st.param_version_seen.max(h.param_version);
                // Transport only: a message sent while we were busy training waited in
                // the buffer, which is queueing, not transport.
                if h.sent_at_ns >= self.waiting_since_ns {
                    self.latency.record(protocol::now_ns().saturating_sub(h.sent_at_ns));
                }
                self.control_latency.record(h.control_latency_ns);
                replies.insert(w, Reply { header: h, frame, features });
            }
            _ => self.counters.actors[w].stale += 1,
        }
    }

    fn hello(&mut self, w: usize, incarnation: u32) {
        let slot = &mut self.slots[w];
        if slot.incarnation == incarnation && slot.state != SlotState::Absent {
            slot.last_seen = Instant::now();
            return; // a repeated hello: it is alive
        }
        if slot.state != SlotState::Absent && slot.incarnation != incarnation {
            // A new process took the id before the deadline caught the old one's death.
            let silent = slot.last_seen.elapsed().as_secs_f64();
            self.counters.actors[w].deaths += 1;
            self.counters.actors[w].last_detection_s = silent;
            slot.lost_at = Some(slot.last_seen);
            eprintln!(
                "learner: actor {w} restarted (pid {} -> {incarnation}) {silent:.2} s after its last answer; its old episode is dropped",
                slot.incarnation
            );
        }
        if slot.lost_at.is_some() {
            eprintln!("learner: actor {w} (pid {incarnation}) said hello; it joins at its next episode");
        }
        slot.state = SlotState::Joining;
        slot.incarnation = incarnation;
        slot.last_seen = Instant::now();
        slot.ep_return = 0.0;
        slot.ep_len = 0;
        slot.episode = None;
    }

    /// Wait for one answer per addressed actor; mask those that miss the deadline.
    pub(super) fn collect(
        &mut self,
        ports: &mut Ports,
        ctrl: &Control,
        deadline: Duration,
    ) -> Result<BTreeMap<usize, Reply>> {
        let mut replies = BTreeMap::new();
        self.waiting_since_ns = protocol::now_ns();
        for w in 0..self.views {
            if ctrl.expect_mask & (1 << w) != 0 {
                self.counters.actors[w].expected += 1;
            }
        }
        let t0 = Instant::now();
        let expected = |r: &BTreeMap<usize, Reply>, slots: &[Slot]| {
            (0..slots.len())
                .filter(|w| {
                    ctrl.expect_mask & (1 << w) != 0 && !r.contains_key(w) && slots[*w].state == SlotState::Live
                })
                .count()
        };
        while expected(&replies, &self.slots) > 0 && t0.elapsed() < deadline {
            let left = deadline.saturating_sub(t0.elapsed()).min(Duration::from_millis(50));
            self.poll(ports, left, Some((ctrl, &mut replies)))?;
        }
        for w in 0..self.views {
            if ctrl.expect_mask & (1 << w) != 0 && !replies.contains_key(&w) {
                self.settle()?;
                if let Some(own) = super::training_thread::lock(&self.trainee)?.method.own_episodes() {
                    own.actor_lost(w);
                }
                let slot = &mut self.slots[w];
                // Its answer, if it comes, is stale: the episode it continues is broken.
                slot.episode = None;
                self.counters.actors[w].missed += 1;
                if slot.state == SlotState::Live {
                    let silent = slot.last_seen.elapsed().as_secs_f64();
                    slot.state = SlotState::Absent;
                    slot.lost_at = Some(slot.last_seen);
                    let st: &mut ActorStats = &mut self.counters.actors[w];
                    st.deaths += 1;
                    st.last_detection_s = silent;
                    eprintln!(
                        "learner: actor {w} silent for {silent:.2} s at tick {} (runtime.actor_deadline_ms): its view is masked until it says hello",
                        ctrl.tick
                    );
                }
            }
        }
        Ok(replies)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_view_is_spoken_for_only_by_the_transport_it_is_granted_to_and_a_live_remote_actor_keeps_it() {
        // A network peer never speaks for a local view, a local process never for a remote one.
        assert_eq!(admission(Via::Remote, false, None), Err(Rejected::NotGranted));
        assert_eq!(admission(Via::Remote, false, Some(false)), Err(Rejected::NotGranted));
        assert_eq!(admission(Via::Local, true, None), Err(Rejected::NotGranted));
        assert_eq!(admission(Via::Remote, true, None), Ok(()));
        assert_eq!(admission(Via::Local, false, None), Ok(()));
        // A second remote claimant waits until the first is dead; a local restart takes over.
        assert_eq!(admission(Via::Remote, true, Some(true)), Err(Rejected::ViewTaken));
        assert_eq!(admission(Via::Remote, true, Some(false)), Ok(()));
        assert_eq!(admission(Via::Local, false, Some(true)), Ok(()));
    }

    #[test]
    fn only_addressed_actors_without_a_known_episode_are_reset() {
        let now = Instant::now();
        let mut slots: Vec<Slot> = (0..4).map(|_| Slot::new(now)).collect();
        slots[0].episode = Some(3);
        slots[1].episode = Some(1);
        // 2 and 3 know no episode; 3 is not addressed.
        assert_eq!(unknown_episodes(&slots, 0b0111), 0b0100);
        slots[1].episode = None;
        assert_eq!(unknown_episodes(&slots, 0b1111), 0b1110);
        assert_eq!(unknown_episodes(&slots, 0), 0);
    }
}
