//! One pair of traits for the protocol's two ends, whatever carries the messages: the
//! actor's (`ActorTransport`) and the learner's (`LearnerTransport`). iceoryx2 shared
//! memory implements both for processes on the learner's host (`LocalActorEnds`,
//! `LocalLearnerEnds`, here), zenoh for actors on other hosts (`remote::ActorEndpoint`,
//! `remote::LearnerEndpoint`). The actor and the learner hold `Box<dyn ...>` and never ask
//! which one they have but through `via()`, for what differs by design (admission, how long
//! a remote actor waits for a silent learner).

use std::time::Duration;

use anyhow::{Result, anyhow};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::{Node, ipc};

use super::{
    Control, ControlPublisher, ControlSubscriber, ParamPublisher, ParamSubscriber, RunChannels, StepHeader,
    StepPublisher, StepSubscriber,
};

/// Which transport a message came by.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Via {
    /// iceoryx2: a process on this host (the supervisor's actors).
    Local,
    /// zenoh: a peer on the network.
    Remote,
}

/// One step message as the learner's end received it.
pub enum Received<'a> {
    Step(StepHeader, &'a [u8]),
    /// Bytes that do not decode as a step message (only a network peer can send those).
    Malformed(usize),
}

/// The actor's end of the protocol.
pub trait ActorTransport {
    fn via(&self) -> Via;
    /// One step message (header + frame + features) to the learner.
    fn send_step(&self, header: StepHeader, frame: &[u8], features: &[f32]) -> Result<()>;
    /// The controls that arrive within `timeout` (the wait ends at the first).
    fn receive_controls(&self, timeout: Duration) -> Result<Vec<Control>>;
    /// The newest parameter blob since the last call: (version, floats).
    fn receive_params(&self) -> Result<Option<(u64, Vec<f32>)>>;
}

/// The learner's end of the protocol, for the actors one transport carries.
pub trait LearnerTransport {
    fn via(&self) -> Via;
    /// Wait up to `timeout` for a step message; true when one is ready for `drain`.
    fn wait(&mut self, timeout: Duration) -> Result<bool>;
    /// Hand every step message received so far to `accept`, in arrival order.
    fn drain(&mut self, accept: &mut dyn FnMut(Received<'_>)) -> Result<()>;
    /// A control to every actor on this transport.
    fn send_control(&self, control: &Control) -> Result<()>;
    /// Worker `worker`'s blob for actor `actor`; nothing if that actor is not on this
    /// transport.
    fn send_params(&self, actor: usize, worker: usize, version: u64, params: &[f32]) -> Result<()>;
}

/// An actor's iceoryx2 ends on the learner's host.
pub struct LocalActorEnds {
    publisher: StepPublisher,
    notifier: Notifier<ipc::Service>,
    control: ControlSubscriber,
    listener: Listener<ipc::Service>,
    params: ParamSubscriber,
    // Dropped last: the ports above belong to it.
    _node: Node<ipc::Service>,
}

impl LocalActorEnds {
    /// Actor `id` of run `run_id`, whose step payloads take at most `max_payload` bytes.
    pub fn open(run_id: &str, id: usize, max_payload: usize) -> Result<LocalActorEnds> {
        let chans = RunChannels::new(run_id)?;
        let node = chans.node(&format!("actor-{id}"))?;
        Ok(LocalActorEnds {
            publisher: chans.steps_publisher(&node, max_payload)?,
            notifier: chans.notifier(&node, "steps")?,
            control: chans.control_subscriber(&node)?,
            listener: chans.listener(&node, "control")?,
            params: chans.param_subscriber(&node, id)?,
            _node: node,
        })
    }
}

impl ActorTransport for LocalActorEnds {
    fn via(&self) -> Via {
        Via::Local
    }

    fn send_step(&self, header: StepHeader, frame: &[u8], features: &[f32]) -> Result<()> {
        let sent = super::send_step(&self.publisher, header, frame, features).map(|_| ());
        let _ = self.notifier.notify();
        sent
    }

    fn receive_controls(&self, timeout: Duration) -> Result<Vec<Control>> {
        super::wait_event(&self.listener, timeout)?;
        let mut out = Vec::new();
        while let Some(sample) = self.control.receive().map_err(|e| anyhow!("iceoryx2: receive control: {e:?}"))? {
            out.push(*sample.payload());
        }
        Ok(out)
    }

    fn receive_params(&self) -> Result<Option<(u64, Vec<f32>)>> {
        super::receive_params(&self.params)
    }
}

/// The learner's iceoryx2 ends: steps in from this host's actors, controls and parameter
/// blobs out to them.
pub struct LocalLearnerEnds {
    steps: StepSubscriber,
    listener: Listener<ipc::Service>,
    control: ControlPublisher,
    notifier: Notifier<ipc::Service>,
    /// (actor, its publisher) for every actor that runs a worker network.
    params: Vec<(usize, ParamPublisher)>,
    // Dropped last: the ports above belong to it.
    _node: Node<ipc::Service>,
}

impl LocalLearnerEnds {
    /// The learner's ends of run `run_id`; `param_actors` get blobs of `floats` floats.
    pub fn open(run_id: &str, param_actors: &[usize], floats: usize) -> Result<LocalLearnerEnds> {
        let chans = RunChannels::new(run_id)?;
        let node = chans.node("learner")?;
        let params =
            param_actors.iter().map(|&a| Ok((a, chans.param_publisher(&node, a, floats)?))).collect::<Result<_>>()?;
        Ok(LocalLearnerEnds {
            steps: chans.steps_subscriber(&node)?,
            listener: chans.listener(&node, "steps")?,
            control: chans.control_publisher(&node)?,
            notifier: chans.notifier(&node, "control")?,
            params,
            _node: node,
        })
    }
}

impl LearnerTransport for LocalLearnerEnds {
    fn via(&self) -> Via {
        Via::Local
    }

    fn wait(&mut self, timeout: Duration) -> Result<bool> {
        super::wait_event(&self.listener, timeout)
    }

    fn drain(&mut self, accept: &mut dyn FnMut(Received<'_>)) -> Result<()> {
        let mut hello = false;
        while let Some(sample) = self.steps.receive().map_err(|e| anyhow!("iceoryx2: receive: {e:?}"))? {
            hello |= sample.user_header().flags & super::flags::HELLO != 0;
            accept(Received::Step(*sample.user_header(), sample.payload()));
        }
        if hello {
            // A publisher hands its history (the newest blob) to a subscriber that came
            // after it only when it looks for new connections: without this an actor that
            // started after the learner acts with its own initialisation until the next
            // broadcast.
            for (_, p) in &self.params {
                p.update_connections().map_err(|e| anyhow!("iceoryx2: parameters to a new actor: {e:?}"))?;
            }
        }
        Ok(())
    }

    fn send_control(&self, control: &Control) -> Result<()> {
        let sent = self.control.send_copy(*control).map(|_| ()).map_err(|e| anyhow!("iceoryx2: {e:?}"));
        let _ = self.notifier.notify();
        sent
    }

    fn send_params(&self, actor: usize, worker: usize, version: u64, params: &[f32]) -> Result<()> {
        match self.params.iter().find(|(a, _)| *a == actor) {
            Some((_, p)) => super::send_params(p, worker, version, params),
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::Instant;

    use super::*;
    use crate::remote::{ActorEndpoint, Admission, Auth, LearnerEndpoint, Tls};
    use crate::{PROTOCOL_VERSION, Stage};

    /// Every message kind once each way between a learner's end and actor 1's, through the
    /// traits alone: what the runtime relies on from either transport. Lazily connected
    /// ports may lose the first messages, so each is resent until it arrives.
    fn exchange(learner: &mut dyn LearnerTransport, actor: &dyn ActorTransport) {
        let t0 = Instant::now();
        let patient = || assert!(t0.elapsed() < Duration::from_secs(20), "the transports never connected");
        let control = Control { version: PROTOCOL_VERSION, tick: 7, stage: Stage::Lockstep, ..Default::default() };
        let controls = loop {
            learner.send_control(&control).unwrap();
            let got = actor.receive_controls(Duration::from_millis(50)).unwrap();
            if !got.is_empty() {
                break got;
            }
            patient();
        };
        assert_eq!((controls[0].tick, controls[0].stage), (7, Stage::Lockstep));

        let header = StepHeader { version: PROTOCOL_VERSION, actor_id: 1, tick: 7, ..Default::default() };
        let (frame, features) = ([1u8, 2, 3], [0.5f32, -2.0]);
        let mut steps = Vec::new();
        while steps.is_empty() {
            actor.send_step(header, &frame, &features).unwrap();
            learner.wait(Duration::from_millis(50)).unwrap();
            learner
                .drain(&mut |r| match r {
                    Received::Step(h, payload) => steps.push((h, payload.to_vec())),
                    Received::Malformed(len) => panic!("a well-formed step arrived malformed ({len} bytes)"),
                })
                .unwrap();
            patient();
        }
        let (h, payload) = &steps[0];
        assert_eq!((h.actor_id, h.tick, h.frame_len, h.feature_len), (1, 7, 3, 2));
        assert_eq!(crate::split_step_payload(h, payload), (frame.to_vec(), features.to_vec()));

        // Actor 0's blob never reaches actor 1; of its own, the newest arrives.
        learner.send_params(0, 0, 1, &[9.0; 4]).unwrap();
        loop {
            learner.send_params(1, 1, 2, &[1.0, 2.0, 3.0, 4.0]).unwrap();
            learner.send_params(1, 1, 3, &[4.0, 3.0, 2.0, 1.0]).unwrap();
            std::thread::sleep(Duration::from_millis(20));
            match actor.receive_params().unwrap() {
                Some((3, blob)) => break assert_eq!(blob, [4.0, 3.0, 2.0, 1.0]),
                Some((version, blob)) => assert_eq!((version, blob), (2, vec![1.0, 2.0, 3.0, 4.0])),
                None => {}
            }
            patient();
        }
    }

    #[test]
    fn iceoryx2_ends_carry_every_message_kind() {
        let run_id = format!("transport-test-iox-{}", std::process::id());
        let mut learner = LocalLearnerEnds::open(&run_id, &[0, 1], 4).unwrap();
        let actor = LocalActorEnds::open(&run_id, 1, 64).unwrap();
        assert_eq!((learner.via(), actor.via()), (Via::Local, Via::Local));
        exchange(&mut learner, &actor);
        drop((learner, actor));
        let _ = crate::remove_run_files(&run_id);
    }

    #[test]
    fn zenoh_ends_carry_every_message_kind() {
        let run_id = format!("transport-test-zenoh-{}", std::process::id());
        let endpoint = format!("tcp/127.0.0.1:{}", 40000 + std::process::id() % 20000);
        let open = Admission { zenoh_config: None, auth: Auth::None, tls: Tls::None, insecure: false };
        let mut learner = LearnerEndpoint::open(&endpoint, &open, &run_id, 2, String::new(), &[1]).unwrap();
        let (actor, _) =
            ActorEndpoint::connect(&endpoint, None, &Auth::None, &Tls::None, &run_id, 1, Duration::from_secs(20))
                .unwrap();
        assert_eq!((learner.via(), actor.via()), (Via::Remote, Via::Remote));
        exchange(&mut learner, &actor);
    }
}
