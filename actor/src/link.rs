//! The actor's ends of the protocol: iceoryx2 on the learner's host, zenoh elsewhere.

use std::time::Duration;

use adrl_common::protocol::{self, Control, RunChannels, StepHeader};
use anyhow::Result;

/// The actor's ends of the protocol on either transport.
// One per process, built once: the variants' sizes do not matter.
#[allow(clippy::large_enum_variant)]
pub(crate) enum Link {
    Local {
        publisher: protocol::StepPublisher,
        notifier: iceoryx2::port::notifier::Notifier<iceoryx2::prelude::ipc::Service>,
        control: protocol::ControlSubscriber,
        listener: iceoryx2::port::listener::Listener<iceoryx2::prelude::ipc::Service>,
        params: protocol::ParamSubscriber,
        // Dropped last: the ports above belong to it.
        _node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    },
    Remote(protocol::remote::ActorEndpoint),
}

impl Link {
    pub fn local(run_id: &str, id: usize, max_payload: usize) -> Result<Link> {
        let chans = RunChannels::new(run_id)?;
        let node = chans.node(&format!("actor-{id}"))?;
        let publisher = chans.steps_publisher(&node, max_payload)?;
        let notifier = chans.notifier(&node, "steps")?;
        let control = chans.control_subscriber(&node)?;
        let listener = chans.listener(&node, "control")?;
        let params = chans.param_subscriber(&node, id)?;
        Ok(Link::Local { publisher, notifier, control, listener, params, _node: node })
    }

    pub fn send_step(&self, h: StepHeader, frame: &[u8], features: &[f32]) -> Result<()> {
        match self {
            Link::Local { publisher, notifier, .. } => {
                let sent = protocol::send_step(publisher, h, frame, features).map(|_| ());
                let _ = notifier.notify();
                sent
            }
            Link::Remote(e) => e.send_step(h, frame, features),
        }
    }

    /// The controls that arrive within `timeout` (the wait ends at the first).
    pub fn receive_controls(&self, timeout: Duration) -> Result<Vec<Control>> {
        match self {
            Link::Local { control, listener, .. } => {
                protocol::wait_event(listener, timeout)?;
                let mut out = Vec::new();
                while let Some(sample) =
                    control.receive().map_err(|e| anyhow::anyhow!("iceoryx2: receive control: {e:?}"))?
                {
                    out.push(*sample.payload());
                }
                Ok(out)
            }
            Link::Remote(e) => Ok(e.receive_controls(timeout)),
        }
    }

    pub fn receive_params(&self) -> Result<Option<(u64, Vec<f32>)>> {
        match self {
            Link::Local { params, .. } => protocol::receive_params(params),
            Link::Remote(e) => Ok(e.receive_params()),
        }
    }
}
