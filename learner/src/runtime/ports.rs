//! The learner's ends of the protocol: steps in; controls and parameter blobs out, over
//! iceoryx2 to the actors on this host and over zenoh (`runtime.listen`) to the others.

use std::cell::Cell;
use std::time::{Duration, Instant};

use adrl_common::config::Config;
use adrl_common::protocol::transport::LocalLearnerEnds;
use adrl_common::protocol::{self, Control, ControlKind, LearnerTransport, PROTOCOL_VERSION, Received, Via};
use anyhow::{Context, Result};

use crate::algorithms;

pub struct Ports {
    /// iceoryx2 for this host's actors, then (with `runtime.listen`) zenoh for the others.
    transports: Vec<Box<dyn LearnerTransport>>,
    /// (actor, worker) for every actor that runs a worker network.
    with_network: Vec<(usize, usize)>,
}

impl Ports {
    /// Open them for run `run_id`, whose workers have `nparams` parameters each.
    pub fn open(cfg: &Config, run_id: &str, nparams: usize) -> Result<Ports> {
        // The actors that get parameter blobs (none under central inference).
        let with_network: Vec<(usize, usize)> =
            (0..cfg.run.actors).filter_map(|a| algorithms::actor_plan(cfg, a).network.map(|w| (a, w))).collect();
        let actors: Vec<usize> = with_network.iter().map(|(a, _)| *a).collect();
        let mut transports: Vec<Box<dyn LearnerTransport>> =
            vec![Box::new(LocalLearnerEnds::open(run_id, &actors, nparams)?)];
        if let Some(endpoint) = &cfg.runtime.listen {
            transports.push(Box::new(open_remote(cfg, run_id, endpoint, &actors)?));
        }
        Ok(Ports { transports, with_network })
    }

    /// Wait up to `wait` for a step on any transport. With more than one they are polled in
    /// turns of 1 ms between them (a tick is tens of ms; they offer no joint wait).
    pub fn wait(&mut self, wait: Duration) -> Result<()> {
        if let [only] = self.transports.as_mut_slice() {
            only.wait(wait)?;
            return Ok(());
        }
        let t0 = Instant::now();
        let slice = Duration::from_millis(1) / self.transports.len() as u32;
        while t0.elapsed() < wait {
            for t in &mut self.transports {
                if t.wait(slice.min(wait))? {
                    return Ok(());
                }
            }
        }
        Ok(())
    }

    /// Every step message received so far, with the transport it came by.
    pub fn drain(&mut self, accept: &mut dyn FnMut(Via, Received<'_>)) -> Result<()> {
        for t in &mut self.transports {
            let via = t.via();
            t.drain(&mut |received| accept(via, received))?;
        }
        Ok(())
    }

    /// A control to every actor, stamped with its send time.
    pub fn send(&self, c: &Control) {
        let c = Control { sent_at_ns: protocol::now_ns(), ..*c };
        for t in &self.transports {
            if let Err(e) = t.send_control(&c) {
                let whom = match t.via() {
                    Via::Local => "delivered to every local actor",
                    Via::Remote => "sent to the remote actors",
                };
                eprintln!("learner: control message for tick {} not {whom}: {e:#}", c.tick);
            }
        }
    }

    /// Keep-alives for a pause between ticks (or before the first, while a resumed run
    /// reads its replay back): the first goes out now, the others as
    /// `KeepAlive::beat` is called, paced.
    pub fn keep_alive(&self, cfg: &Config, tick: u64) -> KeepAlive<'_> {
        // A few within the shortest deadline an actor holds us to, and no more than 1/s.
        let deadline =
            Duration::from_millis(cfg.runtime.learner_deadline_ms.min(cfg.runtime.remote_learner_deadline_ms));
        let every = (deadline / 4).min(Duration::from_secs(1));
        let alive = KeepAlive { ports: self, tick, every, last: Cell::new(None) };
        alive.beat();
        alive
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
            for t in &self.transports {
                let _ = t.send_control(&bye);
            }
            std::thread::sleep(Duration::from_millis(30));
        }
    }

    /// Each actor's worker blob (`blobs`: worker -> parameters), as version `version`.
    pub fn publish_params(&self, version: u64, blobs: &[(usize, Vec<f32>)]) -> Result<()> {
        // One blob per worker network: DDPG/D3PG send the same one to every actor.
        let blob_of =
            |w: usize| blobs.iter().find(|(i, _)| *i == w).map(|(_, b)| b).context("no parameters for a worker");
        for &(a, w) in &self.with_network {
            let blob = blob_of(w)?;
            for t in &self.transports {
                t.send_params(a, w, version, blob)?;
            }
        }
        Ok(())
    }
}

/// Paced keep-alives while the learner does something long between two ticks (an
/// in-training evaluation): the actors, waiting for the next control, would otherwise take
/// the silence for a dead learner after `runtime.learner_deadline_ms` and exit.
pub struct KeepAlive<'a> {
    ports: &'a Ports,
    tick: u64,
    every: Duration,
    last: Cell<Option<Instant>>,
}

impl KeepAlive<'_> {
    /// Send one if none went out in the last `every`; cheap enough to call every step.
    pub fn beat(&self) {
        if self.last.get().is_some_and(|t| t.elapsed() < self.every) {
            return;
        }
        self.last.set(Some(Instant::now()));
        // Addressed to nobody: no actor steps, answers or is counted out.
        let c =
            Control { version: PROTOCOL_VERSION, kind: ControlKind::KeepAlive, tick: self.tick, ..Default::default() };
        self.ports.send(&c);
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
