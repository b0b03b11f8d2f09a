//! An actor process: one camera view of its own MuJoCo instance.
//!
//! It waits for the learner's `Control` each tick, applies its own exploratory action
//! (workers' stage), the global action (lockstep) or the action the learner chose for it
//! (directed: the on-policy baselines), renders its camera, evaluates its copy of worker w's
//! network for x^(w), a^(w) and f_w (eq:critic) unless the learner does the inference, and
//! publishes one step message. New worker parameters are swapped in between steps.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use adrl_common::config::Config;
use adrl_common::envs::MultiViewEnv;
use adrl_common::nets::{NetSpec, WorkerNet};
use adrl_common::profile::{PhaseCost, Stopwatch, thread_preemptions};
use adrl_common::protocol::{
    self, Control, ControlKind, MAX_ACTION, PROTOCOL_VERSION, RunChannels, Stage, StepHeader, flags,
};
use anyhow::{Context, Result};
use rand::{RngExt, SeedableRng, rngs::StdRng};
use rand_distr::StandardNormal;
use tch::Device;

/// How an actor ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActorExit {
    /// The learner said so, or Ctrl-C.
    Shutdown,
    /// No control message within the learner deadline: the learner is gone.
    LearnerSilent,
}

/// Independent-stage reset seed of actor `id`'s `episode`-th episode.
pub fn independent_seed(base: u64, id: usize, episode: u64) -> u64 {
    base.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ ((id as u64) << 48) ^ episode.wrapping_mul(0xbf58_476d_1ce4_e5b9)
}

/// How an actor ended, and what its steps cost.
pub struct ActorEnd {
    pub exit: ActorExit,
    pub profile: ActorProfile,
}

/// What this actor's steps cost, per step (a reset counts as one): CPU of its thread (what
/// the work took of a core) and wall time (preemptions included), by phase. Set against the
/// parts measured alone (`adrl bench`), it says which part costs more inside a training.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ActorProfile {
    pub actor: usize,
    pub camera: String,
    pub incarnation: u32,
    pub steps: u64,
    pub wall_s: f64,
    /// Keyed by `STEP_PHASES`.
    pub cpu_ms_per_step: std::collections::BTreeMap<&'static str, f64>,
    pub wall_ms_per_step: std::collections::BTreeMap<&'static str, f64>,
    /// Involuntary context switches of the thread per step.
    pub preemptions_per_step: Option<f64>,
}

/// The phases of a step in `ActorProfile`, in its maps' keys: physics (the step less its
/// rendering), rendering (or projecting keypoints), forward (the worker's network and its
/// input), sending, parameters (loading a new blob), waiting (for the next control), other
/// (the rest of the loop).
pub const STEP_PHASES: [&str; 7] = ["physics", "rendering", "forward", "sending", "parameters", WAITING, "other"];
/// The phase spent waiting for the learner, not working.
pub const WAITING: &str = "waiting";

/// The phases' costs while the actor runs.
#[derive(Default)]
struct StepCosts {
    /// `env.reset` or `env.step`, rendering included.
    env: PhaseCost,
    forward: PhaseCost,
    sending: PhaseCost,
    parameters: PhaseCost,
    waiting: PhaseCost,
    steps: u64,
}

impl StepCosts {
    fn profile(
        &self,
        actor: usize,
        camera: &str,
        incarnation: u32,
        whole: PhaseCost,
        rendering: PhaseCost,
        preemptions: Option<u64>,
    ) -> ActorProfile {
        // In STEP_PHASES's order (the array type keeps the two the same length); "other",
        // last, is the loop's time outside the measured phases.
        let mut costs: [PhaseCost; STEP_PHASES.len()] = [
            self.env.less(&rendering),
            rendering,
            self.forward,
            self.sending,
            self.parameters,
            self.waiting,
            PhaseCost::default(),
        ];
        let last = costs.len() - 1;
        let measured = costs[..last].iter().fold(PhaseCost::default(), |a, c| PhaseCost {
            cpu: a.cpu + c.cpu,
            wall: a.wall + c.wall,
            count: 0,
        });
        costs[last] = whole.less(&measured);
        let n = self.steps.max(1) as f64;
        let per_step = |f: &dyn Fn(&PhaseCost) -> std::time::Duration| {
            STEP_PHASES.iter().zip(&costs).map(|(k, c)| (*k, f(c).as_secs_f64() * 1e3 / n)).collect()
        };
        ActorProfile {
            actor,
            camera: camera.to_string(),
            incarnation,
            steps: self.steps,
            wall_s: whole.wall.as_secs_f64(),
            cpu_ms_per_step: per_step(&|c| c.cpu),
            wall_ms_per_step: per_step(&|c| c.wall),
            preemptions_per_step: preemptions.map(|p| p as f64 / n),
        }
    }
}

impl ActorProfile {
    /// One line for the actor's log.
    pub fn line(&self) -> String {
        let cpu: Vec<String> =
            self.cpu_ms_per_step.iter().filter(|(k, _)| **k != WAITING).map(|(k, v)| format!("{k} {v:.2}")).collect();
        format!(
            "actor {}: {} steps in {:.0} s; per step, ms of its thread's CPU: {}; waiting {:.2} ms; {} preemptions",
            self.actor,
            self.steps,
            self.wall_s,
            cpu.join(", "),
            self.wall_ms_per_step[WAITING],
            self.preemptions_per_step.map_or("?".into(), |p| format!("{p:.1}")),
        )
    }
}

struct Episode {
    index: u64,
    step: u64,
    /// a^(w) = mu^(w)(s) for the current state, computed when the state arrived.
    worker_action: Vec<f32>,
}

/// How an actor reaches the learner.
pub enum Transport {
    /// On the learner's host: iceoryx2 shared memory.
    Local,
    /// On another host: zenoh over TCP (`adrl actor --connect`).
    Remote(Box<protocol::remote::ActorEndpoint>),
}

/// How long the actor waits for a learner that went silent, and what it says meanwhile: one
/// line after 5 s, then each time the silence has doubled, naming the deadline's key.
struct LearnerSilence {
    deadline: Duration,
    key: &'static str,
    remote: bool,
    next_note: Duration,
}

impl LearnerSilence {
    const FIRST_NOTE: Duration = Duration::from_secs(5);

    fn new(cfg: &Config, remote: bool) -> LearnerSilence {
        let (ms, key) = if remote {
            (cfg.runtime.remote_learner_deadline_ms, "runtime.remote_learner_deadline_ms")
        } else {
            (cfg.runtime.learner_deadline_ms, "runtime.learner_deadline_ms")
        };
        LearnerSilence { deadline: Duration::from_millis(ms), key, remote, next_note: Self::FIRST_NOTE }
    }

    fn heard(&mut self) {
        self.next_note = Self::FIRST_NOTE;
    }

    /// After `silent` without a control: whether to say something, or to give up.
    fn check(&mut self, id: usize, silent: Duration) -> Silence {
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
enum Silence {
    Quiet,
    Note(String),
    GiveUp(String),
}

/// The actor's ends of the protocol on either transport.
// One per process, built once: the variants' sizes do not matter.
#[allow(clippy::large_enum_variant)]
enum Link {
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
    fn local(run_id: &str, id: usize, max_payload: usize) -> Result<Link> {
        let chans = RunChannels::new(run_id)?;
        let node = chans.node(&format!("actor-{id}"))?;
        let publisher = chans.steps_publisher(&node, max_payload)?;
        let steps_event = chans.event(&node, "steps")?;
        let notifier =
            steps_event.notifier_builder().create().map_err(|e| anyhow::anyhow!("iceoryx2: notifier: {e:?}"))?;
        let control = chans.control_subscriber(&node)?;
        let control_event = chans.event(&node, "control")?;
        let listener =
            control_event.listener_builder().create().map_err(|e| anyhow::anyhow!("iceoryx2: listener: {e:?}"))?;
        let params = chans.param_subscriber(&node, id)?;
        Ok(Link::Local { publisher, notifier, control, listener, params, _node: node })
    }

    fn send_step(&self, h: StepHeader, frame: &[u8], features: &[f32]) -> Result<()> {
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
    fn receive_controls(&self, timeout: Duration) -> Result<Vec<Control>> {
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

    fn receive_params(&self) -> Result<Option<(u64, Vec<f32>)>> {
        match self {
            Link::Local { params, .. } => protocol::receive_params(params),
            Link::Remote(e) => Ok(e.receive_params()),
        }
    }
}

pub fn run(cfg: &Config, run_id: &str, id: usize, transport: Transport, stop: Arc<AtomicBool>) -> Result<ActorEnd> {
    tch::set_num_threads(1);
    // The method says which camera this actor renders and whose network it runs.
    let plan = adrl_learner::algorithms::actor_plan(cfg, id);
    let camera = plan.camera;
    let mut env = MultiViewEnv::new(cfg, &[camera]).with_context(|| format!("actor {id}: building the environment"))?;
    let dim = env.action_dim();
    // None under central inference: the learner picks this actor's actions.
    let mut net = plan.network.map(|_| WorkerNet::new(&NetSpec::new(cfg, &env.shape()), 1, Device::Cpu));
    let mut param_version = 0u64;

    let frame_len = env.shape().obs.bytes();
    let feature_len = net.as_ref().map_or(0, |n| n.reported_dim(plan.features) as usize);
    let link = match transport {
        Transport::Local => Link::local(run_id, id, frame_len + 4 * feature_len)?,
        Transport::Remote(e) => Link::Remote(*e),
    };
    let incarnation = std::process::id();
    let mut noise = StdRng::seed_from_u64(cfg.run.seed ^ (0xac70_0000 + id as u64) ^ incarnation as u64);
    let mut episode: Option<Episode> = None;
    let mut episodes_started = 0u64;
    let base = StepHeader {
        version: PROTOCOL_VERSION,
        actor_id: id as u32,
        incarnation,
        action_dim: dim as u32,
        ..Default::default()
    };
    // A send waits (up to the publisher's 1 s) while the learner's buffer is full: it is
    // busy training (a paper-sized update takes seconds). A wait that ends in delivery is
    // only worth a note, once; a step that is really dropped is an error. A hello that finds
    // no room is dropped quietly: the learner has it, or will get the next one.
    let slow_noted = std::cell::Cell::new(false);
    let send = |h: StepHeader, frame: &[u8], features: &[f32]| -> Result<()> {
        let t0 = Instant::now();
        let marker = h.flags & (flags::HELLO | flags::BYE) != 0;
        match link.send_step(h, frame, features) {
            Ok(_) if t0.elapsed() > Duration::from_millis(200) && !slow_noted.replace(true) => eprintln!(
                "actor {id}: the learner is slow to read (busy training): step {} waited {:.1} s for room, then went through",
                h.tick,
                t0.elapsed().as_secs_f64()
            ),
            Ok(_) => {}
            Err(_) if marker => {}
            Err(e) => eprintln!(
                "actor {id}: step {} dropped: the learner read nothing for {:.1} s ({e:#})",
                h.tick,
                t0.elapsed().as_secs_f64()
            ),
        }
        Ok(())
    };
    // (Field assignment rather than `..base`: struct-update syntax here trips a rustc 1.95 ICE.)
    let marker = |kind: u32, param_version: u64| {
        let mut h = base;
        h.flags = kind;
        h.param_version = param_version;
        send(h, &[], &[])
    };

    let mut learner_silence = LearnerSilence::new(cfg, matches!(link, Link::Remote(_)));
    let mut last_control = Instant::now();
    let mut last_hello = Instant::now();
    let mut joined = false;
    marker(flags::HELLO, param_version)?;
    let camera_name = adrl_common::envs::camera_names(cfg.env.task)[camera];
    eprintln!(
        "actor {id}: up (pid {incarnation}, camera {camera_name}, {})",
        net.as_ref().map_or("actions from the learner".to_string(), |n| format!("{} params", n.num_params()))
    );

    // The profile covers the loop, not the start-up (the GL context, the network).
    let whole = Stopwatch::start();
    let preempted_before = thread_preemptions();
    let mut costs = StepCosts::default();
    let exit = 'ticks: loop {
        if stop.load(Ordering::SeqCst) {
            marker(flags::BYE, param_version)?;
            break 'ticks ActorExit::Shutdown;
        }
        if let Some((v, blob)) = link.receive_params()?
            && let Some(net) = net.as_mut()
        {
            costs
                .parameters
                .time(|| net.load_member_params(0, &blob))
                .with_context(|| format!("actor {id}: parameters version {v}"))?;
            param_version = v;
        }
        // Until the learner addresses us, say hello now and then: subscribers connect
        // lazily, so the first hello can be lost. A learner silent for a second may have been
        // restarted and not know us: say hello again.
        // Every 0.3 s until it joins; after that, while the learner is silent (busy or
        // restarted), every 0.3 s up to 5 s apart, growing with the silence, so that a
        // learner deep in a long update finds a few hellos, not a full buffer.
        let silence = last_control.elapsed();
        let hello_every = if joined {
            (silence / 4).clamp(Duration::from_millis(300), Duration::from_secs(5))
        } else {
            Duration::from_millis(300)
        };
        if (!joined || silence > Duration::from_secs(1)) && last_hello.elapsed() > hello_every {
            marker(flags::HELLO, param_version)?;
            last_hello = Instant::now();
        }
        let mut got_any = false;
        let controls = costs.waiting.time(|| link.receive_controls(Duration::from_millis(100)))?;
        for c in controls {
            let control_latency_ns = protocol::now_ns().saturating_sub(c.sent_at_ns);
            got_any = true;
            if c.version != PROTOCOL_VERSION {
                eprintln!(
                    "actor {id}: control message of protocol version {} ignored (mine: {PROTOCOL_VERSION})",
                    c.version
                );
                continue;
            }
            if c.kind == ControlKind::Shutdown {
                marker(flags::BYE, param_version)?;
                break 'ticks ActorExit::Shutdown;
            }
            if c.expect_mask & (1 << id) == 0 {
                // Not addressed: the learner counts us out (not joined yet, or masked).
                if joined {
                    joined = false;
                    episode = None;
                }
                continue;
            }
            joined = true;
            // Pick up parameters published just before this tick.
            if let Some((v, blob)) = link.receive_params()?
                && let Some(net) = net.as_mut()
            {
                costs.parameters.time(|| net.load_member_params(0, &blob))?;
                param_version = v;
            }
            let reset_seed = match (c.kind, c.stage, &episode) {
                (ControlKind::Reset, Stage::Lockstep, _) => Some(c.seed),
                // The learner lost a step of this episode (or never saw it begin).
                (ControlKind::Step, Stage::Independent | Stage::Directed, _) if c.reset_mask & (1 << id) != 0 => {
                    Some(independent_seed(c.seed, id, episodes_started))
                }
                (ControlKind::Reset, Stage::Independent | Stage::Directed, _)
                | (ControlKind::Step, Stage::Independent | Stage::Directed, None) => {
                    Some(independent_seed(c.seed, id, episodes_started))
                }
                (ControlKind::Step, Stage::Lockstep, None) => {
                    eprintln!("actor {id}: lockstep step {} without an episode; waiting for the next reset", c.tick);
                    continue;
                }
                _ => None,
            };
            let mut h = base;
            h.tick = c.tick;
            h.stage = c.stage;
            h.control_latency_ns = control_latency_ns;
            h.param_version = param_version;
            let env_step = Stopwatch::start();
            if let Some(seed) = reset_seed {
                env.reset(seed)?;
                episodes_started += 1;
                h.flags = flags::FIRST;
                let ep = Episode { index: episodes_started, step: 0, worker_action: Vec::new() };
                episode = Some(ep);
            } else {
                let ep = episode.as_mut().expect("checked above");
                let action: Vec<f32> = match c.stage {
                    Stage::Lockstep => c.action[..dim].to_vec(),
                    Stage::Directed => c.actions[id][..dim].to_vec(),
                    Stage::Independent if c.random_mask & (1 << id) != 0 => {
                        (0..dim).map(|_| noise.random_range(-1.0f32..=1.0)).collect()
                    }
                    Stage::Independent => {
                        let eps = c.eps[id];
                        ep.worker_action
                            .iter()
                            .map(|&a| (a + eps * noise.sample::<f32, _>(StandardNormal)).clamp(-1.0, 1.0))
                            .collect()
                    }
                };
                let out = env.step(&action)?;
                ep.step += 1;
                h.reward = out.reward;
                h.time = out.time;
                h.distance = out.distance;
                h.flags = if out.terminated { flags::TERMINATED } else { 0 }
                    | if out.truncated { flags::TRUNCATED } else { 0 };
                h.applied_action[..dim].copy_from_slice(&action);
            }
            costs.env.add_since(&env_step);
            // Under central inference the learner runs the policy on the frames it receives.
            let (x, a, f) = match net.as_ref() {
                Some(net) if c.stage != Stage::Directed => {
                    costs.forward.time(|| net.evaluate(&env.observation(0), plan.features))
                }
                _ => (Vec::new(), vec![0.0; dim], 0.0),
            };
            let ep = episode.as_mut().expect("episode");
            h.episode = ep.index;
            h.step = ep.step;
            h.state_hash = env.state_hash();
            h.worker_action[..dim.min(MAX_ACTION)].copy_from_slice(&a[..dim]);
            h.q_value = f;
            ep.worker_action = a;
            let done = h.flags & (flags::TERMINATED | flags::TRUNCATED) != 0;
            costs.sending.time(|| send(h, env.frame(0), &x))?;
            costs.steps += 1;
            if done {
                episode = None;
            }
        }
        if got_any {
            last_control = Instant::now();
            learner_silence.heard();
        } else {
            match learner_silence.check(id, last_control.elapsed()) {
                Silence::Quiet => {}
                Silence::Note(line) => eprintln!("{line}"),
                Silence::GiveUp(line) => {
                    eprintln!("{line}");
                    break 'ticks ActorExit::LearnerSilent;
                }
            }
        }
    };
    let preemptions = preempted_before.zip(thread_preemptions()).map(|(a, b)| b.saturating_sub(a));
    let mut whole_cost = PhaseCost::default();
    whole_cost.add_since(&whole);
    let profile = costs.profile(id, camera_name, incarnation, whole_cost, env.render_cost(), preemptions);
    eprintln!("{}", profile.line());
    Ok(ActorEnd { exit, profile })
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
