//! The actor <-> learner protocol over iceoryx2 (and, for actors on other hosts, the same
//! messages over zenoh: `remote`): every message layout and service name, in one module
//! both sides import (iceoryx2 checks type names and settings at every open).
//!
//! Stepping is driven by the learner, one tick at a time:
//! 1. learner -> all actors: `Control` (Step with per-worker eps, or the global action in
//!    lockstep, or one action per actor in the directed stage; Reset with a common seed;
//!    Shutdown; KeepAlive while the learner evaluates, checkpoints or reads its replay
//!    back), then a `control` event;
//! 2. each actor -> learner: one `StepHeader` + payload [frame u8 | features f32 LE], then a
//!    `steps` event. The reply carries the step just taken (applied action, reward, flags)
//!    and the new state (frame, x^(w), a^(w) = mu^(w)(s), f_w = Q^(w)(s, a^(w)), eq:critic).
//! 3. learner -> actor w: its worker's parameters on `params/w` (history 1, so an actor that
//!    (re)starts gets the newest blob at once).

use std::time::Duration;

use anyhow::{Context, Result, anyhow};
use iceoryx2::port::BackpressureAction;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};

use adrl_config::MAX_VIEWS;

pub mod remote;
pub mod transport;

pub use transport::{ActorTransport, LearnerTransport, Received, Via};

/// Bumped whenever a layout below changes; both sides reject other versions.
pub const PROTOCOL_VERSION: u32 = 6;
/// Largest action dimension of any task (Ant-Maze: 8).
pub const MAX_ACTION: usize = 8;
/// Publishers on the steps service: every actor, a restarted actor whose dead predecessor
/// is not cleaned up yet, and room for a stray (foreign) publisher we must survive.
const MAX_STEP_PUBLISHERS: usize = 2 * MAX_VIEWS + 2;
const MAX_SUBSCRIBERS: usize = 2 * MAX_VIEWS + 4;
/// Per publisher-subscriber buffer. The tick protocol keeps at most two samples in flight
/// per actor; the slack absorbs a burst without ever overwriting (safe overflow is off).
const STEP_BUFFER: usize = 16;

pub mod flags {
    /// First observation of an episode (no action/reward before it).
    pub const FIRST: u32 = 1;
    pub const TERMINATED: u32 = 2;
    pub const TRUNCATED: u32 = 4;
    /// Sent once by a starting actor: "I exist, let me join at the next episode".
    pub const HELLO: u32 = 8;
    /// The actor is leaving (clean shutdown).
    pub const BYE: u32 = 16;
}

#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
pub enum ControlKind {
    #[default]
    Step = 1,
    /// Everyone resets with `seed` (lockstep) or with its own seed (independent).
    Reset = 2,
    Shutdown = 3,
    /// The learner is alive but busy between ticks (an in-training evaluation): nobody
    /// steps or answers, every actor keeps its episode and stays joined. Sent about once a
    /// second, so an evaluation longer than `runtime.learner_deadline_ms` is not taken for
    /// a dead learner.
    KeepAlive = 4,
}

#[derive(Debug, Default, Clone, Copy, PartialEq, Eq, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
pub enum Stage {
    /// Workers' stage: each actor runs its own episodes with its own policy.
    #[default]
    Independent = 0,
    /// Global stage: all actors apply the learner's global action to identical worlds.
    Lockstep = 1,
    /// Each actor runs its own episodes and applies the action the learner chose for it
    /// (`Control::actions`): central inference for the on-policy baselines (PPO, A3C).
    Directed = 2,
}

/// Learner -> actors, once per tick.
#[derive(Debug, Default, Clone, Copy, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("adrl::Control")]
pub struct Control {
    pub version: u32,
    pub kind: ControlKind,
    pub stage: Stage,
    /// Actors (bit w = actor w) that must answer this tick.
    pub expect_mask: u32,
    pub tick: u64,
    /// Lockstep reset seed (independent resets derive their own from it).
    pub seed: u64,
    pub eps: [f32; MAX_VIEWS],
    /// The global action a^c in lockstep.
    pub action: [f32; MAX_ACTION],
    /// Per-actor actions in the directed stage.
    pub actions: [[f32; MAX_ACTION]; MAX_VIEWS],
    /// Independent and directed steps: actors (bit w) that must start a new episode now,
    /// because the learner knows no episode of theirs it could continue (it restarted, they
    /// just joined, or one of their steps was lost).
    pub reset_mask: u32,
    /// Independent stage: actors (bit w) that act uniformly at random this tick instead of
    /// mu(s) + eps N(0, 1) (the `exploration.random_steps` warm-up).
    pub random_mask: u32,
    /// `runtime.deterministic` (1): the actors act on this tick with parameters of version
    /// `param_version`, published before it; an actor that has none or older ones waits for
    /// them. 0: with whichever they have.
    pub wait_for_params: u32,
    pub param_version: u64,
    /// Wall-clock time of the send (ns since the epoch): the actors, idle while they wait
    /// for it, measure the learner -> actor latency.
    pub sent_at_ns: u64,
}

/// Actor -> learner, once per tick; the payload is [frame u8 | features f32 LE].
#[derive(Debug, Default, Clone, Copy, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("adrl::StepHeader")]
pub struct StepHeader {
    pub version: u32,
    pub actor_id: u32,
    /// Process id of the sender: a restarted actor is a new incarnation.
    pub incarnation: u32,
    pub flags: u32,
    pub stage: Stage,
    pub action_dim: u32,
    pub frame_len: u32,
    pub feature_len: u32,
    pub tick: u64,
    pub episode: u64,
    pub step: u64,
    /// Version of the worker parameters that produced the actions and values.
    pub param_version: u64,
    pub state_hash: u64,
    pub reward: f64,
    pub time: f64,
    pub distance: f64,
    /// The action applied in the step just taken (its own or the global one).
    pub applied_action: [f32; MAX_ACTION],
    /// a^(w) = mu^(w)(s^(w)) for the new state (no exploration noise).
    pub worker_action: [f32; MAX_ACTION],
    /// f_w = Q^(w)(s^(w), a^(w)), eq:critic.
    pub q_value: f32,
    pub _pad: u32,
    /// Wall-clock time of the send (ns since the epoch): transport latency on one host.
    pub sent_at_ns: u64,
    /// Latency (ns) of the control message this step answers, as the actor measured it.
    pub control_latency_ns: u64,
}

/// Learner -> actor w: header of a parameter blob (f32 LE, sorted variable names).
#[derive(Debug, Default, Clone, Copy, ZeroCopySend, Serialize, Deserialize)]
#[repr(C)]
#[type_name("adrl::ParamHeader")]
pub struct ParamHeader {
    pub protocol_version: u32,
    pub worker: u32,
    pub version: u64,
    pub num_floats: u64,
}

/// Why a received sample was not used; each is counted by the learner.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejected {
    WrongVersion,
    UnknownActor,
    WrongSize,
    /// A remote (zenoh) message that does not decode as a step message.
    Malformed,
    /// A message for a view its transport was not granted: a network peer claiming a view
    /// outside `runtime.remote_views` (a local one, say), or a local process one of them.
    NotGranted,
    /// A second remote claimant of a view whose actor is alive.
    ViewTaken,
}

impl StepHeader {
    /// Checks a sample from the shared service before anything trusts it: a foreign or stale
    /// process may publish there.
    pub fn check(&self, payload_len: usize, actors: usize, frame_len: usize) -> Result<(), Rejected> {
        if self.version != PROTOCOL_VERSION {
            return Err(Rejected::WrongVersion);
        }
        if self.actor_id as usize >= actors {
            return Err(Rejected::UnknownActor);
        }
        let hello_or_bye = self.flags & (flags::HELLO | flags::BYE) != 0;
        let expected = self.frame_len as usize + 4 * self.feature_len as usize;
        if payload_len != expected
            || (!hello_or_bye && self.frame_len as usize != frame_len)
            || self.action_dim as usize > MAX_ACTION
        {
            return Err(Rejected::WrongSize);
        }
        Ok(())
    }
}

/// Names and iceoryx2 settings of one run. Service names carry the run id, and the
/// iceoryx2 file prefix does too, so two runs never mix and a run's files can be found.
#[derive(Debug, Clone)]
pub struct RunChannels {
    pub run_id: String,
    config: Config,
}

/// Root folder of iceoryx2's non-shm files (sockets, node monitors) for all ADRL runs.
pub const IOX_ROOT: &str = "/tmp/adrl-iox2/";

/// Prefix of every iceoryx2 file of a run (in /dev/shm and under `IOX_ROOT`).
pub fn iox_prefix(run_id: &str) -> String {
    // FNV-1a: short and stable; the socket path limit (108 bytes) forbids long prefixes.
    let mut h: u32 = 0x811c_9dc5;
    for b in run_id.bytes() {
        h = (h ^ b as u32).wrapping_mul(0x0100_0193);
    }
    format!("adrl_{h:08x}_")
}

pub type StepPublisher = Publisher<ipc::Service, [u8], StepHeader>;
pub type StepSubscriber = Subscriber<ipc::Service, [u8], StepHeader>;
pub type ControlPublisher = Publisher<ipc::Service, Control, ()>;
pub type ControlSubscriber = Subscriber<ipc::Service, Control, ()>;
pub type ParamPublisher = Publisher<ipc::Service, [u8], ParamHeader>;
pub type ParamSubscriber = Subscriber<ipc::Service, [u8], ParamHeader>;

fn ioerr<E: std::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> anyhow::Error {
    move |e| anyhow!("iceoryx2: {what}: {e:?}")
}

impl RunChannels {
    pub fn new(run_id: &str) -> Result<RunChannels> {
        let mut config = Config::default();
        config.global.prefix = FileName::new(iox_prefix(run_id).as_bytes()).map_err(ioerr("prefix"))?;
        config.global.set_root_path(&Path::new(IOX_ROOT.as_bytes()).map_err(ioerr("root path"))?);
        install_global_config(&config, run_id)?;
        Ok(RunChannels { run_id: run_id.to_string(), config })
    }

    pub fn node(&self, name: &str) -> Result<Node<ipc::Service>> {
        NodeBuilder::new()
            .name(&NodeName::new(name).map_err(ioerr("node name"))?)
            // Ctrl-C is ours (ctrlc): the loops check a flag and shut down in order.
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .config(&self.config)
            .create::<ipc::Service>()
            .map_err(ioerr("create node"))
    }

    fn name(&self, what: &str) -> Result<ServiceName> {
        ServiceName::new(&format!("adrl/{}/{what}", self.run_id)).map_err(ioerr("service name"))
    }

    pub fn steps_publisher(&self, node: &Node<ipc::Service>, frame_len: usize) -> Result<StepPublisher> {
        let svc = self.steps_service(node)?;
        svc.publisher_builder()
            .initial_max_slice_len(frame_len.max(64))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(2)
            // Never freeze an actor on a dead learner: give up on a full buffer after 1 s;
            // the learner sees the gap in the tick numbers and reports it.
            .set_backpressure_handler(|info| {
                if info.elapsed_time > Duration::from_secs(1) {
                    BackpressureAction::DiscardDataAndFail
                } else {
                    BackpressureAction::Retry
                }
            })
            .create()
            .map_err(ioerr("steps publisher"))
    }

    pub fn steps_subscriber(&self, node: &Node<ipc::Service>) -> Result<StepSubscriber> {
        self.steps_service(node)?
            .subscriber_builder()
            .buffer_size(STEP_BUFFER)
            .create()
            .map_err(ioerr("steps subscriber"))
    }

    fn steps_service(
        &self,
        node: &Node<ipc::Service>,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], StepHeader>> {
        node.service_builder(&self.name("steps")?)
            .publish_subscribe::<[u8]>()
            .user_header::<StepHeader>()
            .max_publishers(MAX_STEP_PUBLISHERS)
            .max_subscribers(MAX_SUBSCRIBERS)
            .max_nodes(MAX_STEP_PUBLISHERS + MAX_SUBSCRIBERS)
            .subscriber_max_buffer_size(STEP_BUFFER)
            .subscriber_max_borrowed_samples(2)
            .history_size(0)
            .enable_safe_overflow(false)
            .open_or_create()
            .map_err(ioerr("steps service"))
    }

    pub fn control_publisher(&self, node: &Node<ipc::Service>) -> Result<ControlPublisher> {
        self.control_service(node)?.publisher_builder().create().map_err(ioerr("control publisher"))
    }

    pub fn control_subscriber(&self, node: &Node<ipc::Service>) -> Result<ControlSubscriber> {
        self.control_service(node)?
            .subscriber_builder()
            .buffer_size(STEP_BUFFER)
            .create()
            .map_err(ioerr("control subscriber"))
    }

    fn control_service(
        &self,
        node: &Node<ipc::Service>,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, Control, ()>> {
        // Safe overflow: a hung (SIGSTOPped) actor must never stall the learner's send. A live
        // actor is at most one tick behind, far from the buffer's end, so it loses nothing.
        node.service_builder(&self.name("control")?)
            .publish_subscribe::<Control>()
            .max_publishers(2)
            .max_subscribers(MAX_SUBSCRIBERS)
            .max_nodes(MAX_STEP_PUBLISHERS + MAX_SUBSCRIBERS)
            .subscriber_max_buffer_size(STEP_BUFFER)
            .history_size(0)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(ioerr("control service"))
    }

    pub fn param_publisher(&self, node: &Node<ipc::Service>, worker: usize, floats: usize) -> Result<ParamPublisher> {
        self.param_service(node, worker)?
            .publisher_builder()
            .initial_max_slice_len(4 * floats)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(ioerr("params publisher"))
    }

    pub fn param_subscriber(&self, node: &Node<ipc::Service>, worker: usize) -> Result<ParamSubscriber> {
        self.param_service(node, worker)?
            .subscriber_builder()
            .history_request(1)
            .create()
            .map_err(ioerr("params subscriber"))
    }

    fn param_service(
        &self,
        node: &Node<ipc::Service>,
        worker: usize,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [u8], ParamHeader>> {
        // Only the newest blob matters: overflow replaces older ones; history 1 serves late joiners.
        node.service_builder(&self.name(&format!("params/{worker}"))?)
            .publish_subscribe::<[u8]>()
            .user_header::<ParamHeader>()
            .max_publishers(2)
            .max_subscribers(4)
            .max_nodes(8)
            .subscriber_max_buffer_size(2)
            .history_size(1)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(ioerr("params service"))
    }

    /// The event that wakes a waiter on `what` ("steps" or "control").
    pub fn event(
        &self,
        node: &Node<ipc::Service>,
        what: &str,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>> {
        node.service_builder(&self.name(what)?)
            .event()
            .max_notifiers(MAX_STEP_PUBLISHERS + 2)
            .max_listeners(MAX_SUBSCRIBERS)
            .max_nodes(MAX_STEP_PUBLISHERS + MAX_SUBSCRIBERS)
            .open_or_create()
            .map_err(ioerr("event service"))
    }

    /// A listener on the event `what` ("steps" or "control"): where a waiter sleeps.
    pub fn listener(&self, node: &Node<ipc::Service>, what: &str) -> Result<Listener<ipc::Service>> {
        self.event(node, what)?.listener_builder().create().map_err(ioerr("event listener"))
    }

    /// A notifier of the event `what`: wakes its listeners.
    pub fn notifier(&self, node: &Node<ipc::Service>, what: &str) -> Result<Notifier<ipc::Service>> {
        self.event(node, what)?.notifier_builder().create().map_err(ioerr("event notifier"))
    }
}

/// Make the run's config iceoryx2's process-wide one too. iceoryx2 falls back on it where a
/// call has no node config (cleaning up after a dead node), and when none is set it looks
/// for a file and warns that it uses defaults: the run's own settings are the right ones
/// there, and nothing to warn about. It is set from a file (the only way iceoryx2 offers),
/// written under `IOX_ROOT` once per run.
fn install_global_config(config: &Config, run_id: &str) -> Result<()> {
    let path = format!("{IOX_ROOT}{}config.toml", iox_prefix(run_id));
    if !std::path::Path::new(&path).exists() {
        std::fs::create_dir_all(IOX_ROOT).with_context(|| format!("cannot create {IOX_ROOT}"))?;
        let text = toml::to_string(config).map_err(|e| anyhow!("iceoryx2 config: {e}"))?;
        // Written to a temporary name and renamed: another process of the run may read it.
        let tmp = format!("{path}.{}", std::process::id());
        std::fs::write(&tmp, text).with_context(|| format!("cannot write {tmp}"))?;
        std::fs::rename(&tmp, &path).with_context(|| format!("cannot write {path}"))?;
    }
    let file = FilePath::new(path.as_bytes()).map_err(ioerr("config path"))?;
    Config::setup_global_config_from_file(&file).map_err(ioerr("global config"))?;
    Ok(())
}

/// Send a step message: header + frame bytes + features (f32 little endian).
pub fn send_step(publisher: &StepPublisher, header: StepHeader, frame: &[u8], features: &[f32]) -> Result<usize> {
    let len = frame.len() + 4 * features.len();
    let mut sample = publisher.loan_slice_uninit(len).map_err(ioerr("loan step sample"))?;
    let payload = sample.payload_mut();
    for (dst, &b) in payload.iter_mut().zip(frame.iter().chain(bytemuck_cast(features))) {
        dst.write(b);
    }
    // SAFETY: the loop above wrote all `len` bytes (frame.len() + 4 * features.len()).
    let mut sample = unsafe { sample.assume_init() };
    *sample.user_header_mut() = StepHeader {
        frame_len: frame.len() as u32,
        feature_len: features.len() as u32,
        sent_at_ns: now_ns(),
        ..header
    };
    sample.send().map_err(ioerr("send step"))
}

/// Wall-clock nanoseconds since the epoch (comparable across processes of one host).
pub fn now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// Split a step payload into the frame and the features.
pub fn split_step_payload(header: &StepHeader, payload: &[u8]) -> (Vec<u8>, Vec<f32>) {
    let f = header.frame_len as usize;
    let frame = payload[..f].to_vec();
    let features = crate::bytes_f32(&payload[f..]);
    (frame, features)
}

/// Publish a parameter blob.
pub fn send_params(publisher: &ParamPublisher, worker: usize, version: u64, params: &[f32]) -> Result<()> {
    let bytes: &[u8] = bytemuck_cast(params);
    let mut sample = publisher.loan_slice_uninit(bytes.len()).map_err(ioerr("loan params sample"))?;
    *sample.user_header_mut() = ParamHeader {
        protocol_version: PROTOCOL_VERSION,
        worker: worker as u32,
        version,
        num_floats: params.len() as u64,
    };
    sample.write_from_slice(bytes).send().map_err(ioerr("send params"))?;
    Ok(())
}

/// Receive the newest parameter blob, if one arrived: (version, floats).
pub fn receive_params(subscriber: &ParamSubscriber) -> Result<Option<(u64, Vec<f32>)>> {
    let mut newest = None;
    while let Some(sample) = subscriber.receive().map_err(ioerr("receive params"))? {
        let h = *sample.user_header();
        if h.protocol_version != PROTOCOL_VERSION || sample.payload().len() != 4 * h.num_floats as usize {
            continue;
        }
        let floats = crate::bytes_f32(sample.payload());
        newest = Some((h.version, floats));
    }
    Ok(newest)
}

/// f32 values as little-endian bytes (the wire and replay layout of vector observations).
pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The inverse of `f32_bytes`.
pub fn bytes_f32(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

pub(crate) fn bytemuck_cast(v: &[f32]) -> &[u8] {
    // SAFETY: f32 has no padding and u8 has alignment 1; the length is scaled by 4.
    // The blob is read back with from_le_bytes, and every supported target is little endian.
    unsafe { std::slice::from_raw_parts(v.as_ptr() as *const u8, std::mem::size_of_val(v)) }
}

/// Remove the iceoryx2 files of a run (after all its processes ended, or of a dead run).
pub fn remove_run_files(run_id: &str) -> Result<usize> {
    remove_prefixed_files(&iox_prefix(run_id))
}

/// Remove every iceoryx2 file whose name starts with `prefix` (see `iox_prefix`).
pub fn remove_prefixed_files(prefix: &str) -> Result<usize> {
    let mut removed = 0;
    for dir in ["/dev/shm".to_string(), IOX_ROOT.to_string(), format!("{IOX_ROOT}services"), format!("{IOX_ROOT}nodes")]
    {
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            if name.starts_with(prefix) {
                let p = e.path();
                let r = if p.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) };
                if r.is_ok() {
                    removed += 1;
                }
            }
        }
    }
    // Node detail folders are named by node id; drop those whose files all had our prefix.
    if let Ok(entries) = std::fs::read_dir(format!("{IOX_ROOT}nodes")) {
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                let ours = std::fs::read_dir(&p)
                    .map(|it| it.flatten().any(|f| f.file_name().to_string_lossy().starts_with(prefix)))
                    .unwrap_or(false);
                if ours && std::fs::remove_dir_all(&p).is_ok() {
                    removed += 1;
                }
            }
        }
    }
    Ok(removed)
}

/// Files in /dev/shm that belong to the run.
pub fn shm_files_of_run(run_id: &str) -> Vec<String> {
    let prefix = iox_prefix(run_id);
    std::fs::read_dir("/dev/shm")
        .map(|it| {
            it.flatten()
                .map(|e| e.file_name().to_string_lossy().to_string())
                .filter(|n| n.starts_with(&prefix))
                .collect()
        })
        .unwrap_or_default()
}

/// Wait on a listener up to `timeout`; true if something arrived.
pub fn wait_event(listener: &iceoryx2::port::listener::Listener<ipc::Service>, timeout: Duration) -> Result<bool> {
    match listener.timed_wait(|_| {}, timeout) {
        Ok(n) => Ok(n > 0),
        Err(iceoryx2::port::listener::ListenerWaitError::InterruptSignal) => Ok(false),
        Err(e) => Err(anyhow!("iceoryx2: wait: {e:?}")),
    }
    .context("waiting for an event")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A step of actor 1 with a 12-byte frame and 2 features, as an actor sends it.
    fn step() -> StepHeader {
        StepHeader {
            version: PROTOCOL_VERSION,
            actor_id: 1,
            action_dim: 3,
            frame_len: 12,
            feature_len: 2,
            ..Default::default()
        }
    }

    #[test]
    fn a_well_formed_step_passes_its_checks() {
        assert_eq!(step().check(12 + 8, 4, 12), Ok(()));
    }

    #[test]
    fn every_malformed_step_is_refused_with_its_reason() {
        let mut h = step();
        h.version = PROTOCOL_VERSION + 1;
        assert_eq!(h.check(20, 4, 12), Err(Rejected::WrongVersion));
        let mut h = step();
        h.actor_id = 4;
        assert_eq!(h.check(20, 4, 12), Err(Rejected::UnknownActor), "actor ids run 0..actors");
        // The payload is not what the header says it carries.
        assert_eq!(step().check(19, 4, 12), Err(Rejected::WrongSize));
        // A frame of another size than the run's.
        assert_eq!(step().check(20, 4, 16), Err(Rejected::WrongSize));
        let mut h = step();
        h.action_dim = MAX_ACTION as u32 + 1;
        assert_eq!(h.check(20, 4, 12), Err(Rejected::WrongSize));
    }

    #[test]
    fn hellos_and_byes_carry_no_frame_yet_must_match_their_payload() {
        let mut h = step();
        h.flags = flags::HELLO;
        h.frame_len = 0;
        h.feature_len = 0;
        assert_eq!(h.check(0, 4, 12), Ok(()), "a hello has no frame of the run's size");
        assert_eq!(h.check(4, 4, 12), Err(Rejected::WrongSize));
        h.flags = flags::BYE;
        assert_eq!(h.check(0, 4, 12), Ok(()));
    }

    #[test]
    fn a_payload_splits_into_its_frame_and_features() {
        let h = step();
        let mut payload: Vec<u8> = (0..12).collect();
        payload.extend(crate::f32_bytes(&[1.5, -2.0]));
        let (frame, features) = split_step_payload(&h, &payload);
        assert_eq!(frame, (0..12).collect::<Vec<u8>>());
        assert_eq!(features, [1.5, -2.0]);
    }

    #[test]
    fn runs_get_short_distinct_stable_file_prefixes() {
        let (a, b) = (iox_prefix("hopper-stairs-20261221-120000"), iox_prefix("hopper-stairs-20261221-120001"));
        assert_ne!(a, b);
        assert_eq!(a, iox_prefix("hopper-stairs-20261221-120000"), "the prefix finds a run's files again");
        // Socket paths are limited to 108 bytes: the prefix stays short whatever the id.
        assert_eq!(iox_prefix(&"x".repeat(500)).len(), a.len());
        assert!(a.starts_with("adrl_") && a.ends_with('_'));
    }
}
