//! The learner's ends of the protocol: steps in; controls and parameter blobs out, over
//! iceoryx2 to the actors on this host and over zenoh (`runtime.listen`) to the others.

use std::time::Duration;

use adrl_common::config::Config;
use adrl_common::protocol::{self, Control, ControlKind, PROTOCOL_VERSION, ParamPublisher, RunChannels};
use anyhow::{Context, Result};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::{Node, ipc};

use super::liveness::Io;
use crate::algorithms;

pub struct Ports {
    steps: protocol::StepSubscriber,
    listener: Listener<ipc::Service>,
    control: protocol::ControlPublisher,
    notifier: Notifier<ipc::Service>,
    /// (actor, worker, publisher) for every actor that runs a network.
    params: Vec<(usize, usize, ParamPublisher)>,
    remote: Option<protocol::remote::LearnerEndpoint>,
    // Dropped last: the ports above belong to it.
    _node: Node<ipc::Service>,
}

impl Ports {
    /// Open them for run `run_id`, whose workers have `nparams` parameters each.
    pub fn open(cfg: &Config, run_id: &str, nparams: usize) -> Result<Ports> {
        let views = cfg.run.actors;
        let chans = RunChannels::new(run_id)?;
        let node = chans.node("learner")?;
        let steps = chans.steps_subscriber(&node)?;
        let listener = chans.listener(&node, "steps")?;
        let control = chans.control_publisher(&node)?;
        let notifier = chans.notifier(&node, "control")?;
        // One publisher per actor that runs a worker network (none under central inference).
        let params: Vec<(usize, usize, ParamPublisher)> = (0..views)
            .filter_map(|a| algorithms::actor_plan(cfg, a).network.map(|w| (a, w)))
            .map(|(a, w)| Ok((a, w, chans.param_publisher(&node, a, nparams)?)))
            .collect::<Result<_>>()?;
        let with_network: Vec<usize> = params.iter().map(|(a, _, _)| *a).collect();
        let remote = match &cfg.runtime.listen {
            Some(endpoint) => Some(open_remote(cfg, run_id, endpoint, &with_network)?),
            None => None,
        };
        Ok(Ports { steps, listener, control, notifier, params, remote, _node: node })
    }

    /// Where the tick loop reads the actors' steps.
    pub fn io(&self) -> Io<'_> {
        Io { steps: &self.steps, listener: &self.listener, remote: self.remote.as_ref(), held: None }
    }

    /// A control to every actor, stamped with its send time.
    pub fn send(&self, c: &Control) {
        let c = Control { sent_at_ns: protocol::now_ns(), ..*c };
        if let Err(e) = self.control.send_copy(c) {
            eprintln!("learner: control message for tick {} not delivered to every actor: {e:?}", c.tick);
        }
        let _ = self.notifier.notify();
        if let Some(r) = &self.remote
            && let Err(e) = r.send_control(&c)
        {
            eprintln!("learner: control message for tick {} not sent to the remote actors: {e:#}", c.tick);
        }
    }

    /// Tell everyone to stop, a few times: a restarted actor may be connecting right now.
    pub fn say_goodbye(&self, tick: u64) {
        let bye = Control {
            version: PROTOCOL_VERSION,
            kind: ControlKind::Shutdown,
            expect_mask: u32::MAX,
            tick,
            ..Default::default()
        };
        for _ in 0..3 {
            let _ = self.control.send_copy(bye);
            let _ = self.notifier.notify();
            if let Some(r) = &self.remote {
                let _ = r.send_control(&bye);
            }
            std::thread::sleep(Duration::from_millis(30));
        }
    }

    /// Each actor's worker blob (`blobs`: worker -> parameters), as version `version`.
    pub fn publish_params(&self, version: u64, blobs: &[(usize, Vec<f32>)]) -> Result<()> {
        // One blob per worker network: DDPG/D3PG send the same one to every actor.
        let blob_of =
            |w: usize| blobs.iter().find(|(i, _)| *i == w).map(|(_, b)| b).context("no parameters for a worker");
        for (a, w, p) in &self.params {
            let blob = blob_of(*w)?;
            protocol::send_params(p, *w, version, blob)?;
            if let Some(r) = &self.remote {
                r.send_params(*a, *w, version, blob)?;
            }
        }
        Ok(())
    }
}

/// The zenoh endpoint for the actors on other hosts, admitting only what the config grants.
fn open_remote(
    cfg: &Config,
    run_id: &str,
    endpoint: &str,
    with_network: &[usize],
) -> Result<protocol::remote::LearnerEndpoint> {
    let rt = &cfg.runtime;
    // The remote ones among the actors that run a network.
    let remote_with_network: Vec<usize> =
        with_network.iter().copied().filter(|a| rt.remote_views.contains(a)).collect();
    let admission = protocol::remote::Admission::of(rt)?;
    let e = protocol::remote::LearnerEndpoint::open(
        endpoint,
        &admission,
        run_id,
        cfg.run.actors,
        cfg.to_toml(),
        &remote_with_network,
    )?;
    eprintln!(
        "learner: listening on {endpoint} for actors on other hosts (views {:?}): adrl actor --connect {endpoint} --run-id {run_id} --view W",
        rt.remote_views
    );
    Ok(e)
}
