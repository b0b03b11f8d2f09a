//! An actor process: one camera view of its own MuJoCo instance.
//!
//! It waits for the learner's `Control` each tick, applies its own exploratory action
//! (workers' stage), the global action (lockstep) or the action the learner chose for it
//! (directed: the on-policy baselines), renders its camera, evaluates its copy of worker w's
//! network for x^(w), a^(w) and f_w (eq:critic) unless the learner does the inference, and
//! publishes one step message. New worker parameters are swapped in between steps.
//!
//! What a control asks is decided in `control` (pure); this file carries it out.

mod control;
mod profile;
mod silence;

use std::cell::Cell;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use adrl_common::config::Config;
use adrl_common::envs::MultiViewEnv;
use adrl_common::nets::{ActorPlan, NetSpec, WorkerNet};
use adrl_common::profile::{PhaseCost, Stopwatch, thread_preemptions};
use adrl_common::protocol::transport::LocalActorEnds;
use adrl_common::protocol::{
    self, ActorTransport, Control, MAX_ACTION, PROTOCOL_VERSION, Stage, StepHeader, Via, flags,
};
use anyhow::{Context, Result};
use rand::{SeedableRng, rngs::StdRng};
use tch::Device;

use control::Order;
pub use control::independent_seed;
use profile::StepCosts;
pub use profile::{ActorProfile, STEP_PHASES, WAITING};
use silence::{LearnerSilence, Silence};

/// How an actor ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActorExit {
    /// The learner said so, or Ctrl-C.
    Shutdown,
    /// No control message within the learner deadline: the learner is gone.
    LearnerSilent,
}

/// How an actor ended, and what its steps cost.
pub struct ActorEnd {
    pub exit: ActorExit,
    pub profile: ActorProfile,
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

/// The actor's sending side: its link, and what it has said about a slow learner.
struct Outbox {
    link: Box<dyn ActorTransport>,
    id: usize,
    /// Every message's fixed fields (protocol version, actor, incarnation, action size).
    base: StepHeader,
    slow_noted: Cell<bool>,
}

impl Outbox {
    /// A send waits (up to the publisher's 1 s) while the learner's buffer is full: it is
    /// busy training (a paper-sized update takes seconds). A wait that ends in delivery is
    /// only worth a note, once; a step that is really dropped is an error. A hello that finds
    /// no room is dropped quietly: the learner has it, or will get the next one.
    fn send(&self, h: StepHeader, frame: &[u8], features: &[f32]) -> Result<()> {
        let (id, t0) = (self.id, Instant::now());
        let marker = h.flags & (flags::HELLO | flags::BYE) != 0;
        match self.link.send_step(h, frame, features) {
            Ok(_) if t0.elapsed() > Duration::from_millis(200) && !self.slow_noted.replace(true) => eprintln!(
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
    }

    /// A HELLO or BYE.
    fn marker(&self, kind: u32, param_version: u64) -> Result<()> {
        // (Field assignment rather than `..base`: struct-update syntax here trips a rustc 1.95 ICE.)
        let mut h = self.base;
        h.flags = kind;
        h.param_version = param_version;
        self.send(h, &[], &[])
    }
}

/// Until the learner addresses us, say hello now and then: subscribers connect lazily, so
/// the first hello can be lost. A learner silent for a second may have been restarted and
/// not know us: say hello again. Every 0.3 s until it joins; after that, while the learner
/// is silent (busy or restarted), every 0.3 s up to 5 s apart, growing with the silence, so
/// that a learner deep in a long update finds a few hellos, not a full buffer.
fn hello_due(joined: bool, silence: Duration, since_hello: Duration) -> bool {
    let every = if joined {
        (silence / 4).clamp(Duration::from_millis(300), Duration::from_secs(5))
    } else {
        Duration::from_millis(300)
    };
    (!joined || silence > Duration::from_secs(1)) && since_hello > every
}

/// The seed of actor `id`'s exploration noise when it joins at `tick`.
fn noise_seed(run_seed: u64, id: usize, tick: u64) -> u64 {
    run_seed ^ (0xac70_0000 + id as u64) ^ tick.wrapping_mul(0x9e37_79b9_7f4a_7c15)
}

/// One actor: its environment, its copy of the worker's network, and where it is in its
/// episode.
struct Actor {
    id: usize,
    plan: ActorPlan,
    env: MultiViewEnv,
    dim: usize,
    /// None under central inference: the learner picks this actor's actions.
    net: Option<WorkerNet>,
    param_version: u64,
    /// Parameters from the learner arrived (before, the network is its own initialisation).
    has_params: bool,
    out: Outbox,
    /// Exploration noise, reseeded whenever the actor joins (`noise_seed`).
    noise: StdRng,
    seed: u64,
    episode: Option<Episode>,
    episodes_started: u64,
    /// The learner addresses us (we are in its expect mask).
    joined: bool,
    costs: StepCosts,
}

impl Actor {
    fn new(cfg: &Config, run_id: &str, id: usize, plan: ActorPlan, transport: Transport) -> Result<Actor> {
        let env =
            MultiViewEnv::new(cfg, &[plan.camera]).with_context(|| format!("actor {id}: building the environment"))?;
        let dim = env.action_dim();
        let net = plan.network.map(|_| WorkerNet::new(&NetSpec::new(cfg, &env.shape()), 1, Device::Cpu));
        let frame_len = env.shape().obs.bytes();
        let feature_len = net.as_ref().map_or(0, |n| n.reported_dim(plan.features) as usize);
        let link: Box<dyn ActorTransport> = match transport {
            Transport::Local => Box::new(LocalActorEnds::open(run_id, id, frame_len + 4 * feature_len)?),
            Transport::Remote(e) => e,
        };
        let incarnation = std::process::id();
        let base = StepHeader {
            version: PROTOCOL_VERSION,
            actor_id: id as u32,
            incarnation,
            action_dim: dim as u32,
            ..Default::default()
        };
        Ok(Actor {
            id,
            plan,
            env,
            dim,
            net,
            param_version: 0,
            has_params: false,
            out: Outbox { link, id, base, slow_noted: Cell::new(false) },
            noise: StdRng::seed_from_u64(noise_seed(cfg.run.seed, id, 0)),
            seed: cfg.run.seed,
            episode: None,
            episodes_started: 0,
            joined: false,
            costs: StepCosts::default(),
        })
    }

    fn marker(&self, kind: u32) -> Result<()> {
        self.out.marker(kind, self.param_version)
    }

    /// Swap in the newest worker parameters, if any arrived.
    fn load_params(&mut self) -> Result<()> {
        if let Some((v, blob)) = self.out.link.receive_params()?
            && let Some(net) = self.net.as_mut()
        {
            let id = self.id;
            self.costs
                .parameters
                .time(|| net.load_member_params(0, &blob))
                .with_context(|| format!("actor {id}: parameters version {v}"))?;
            self.param_version = v;
            self.has_params = true;
        }
        Ok(())
    }

    /// `runtime.deterministic`: wait until the parameters this tick names have arrived
    /// (they were published just before it, on another channel). Bounded: past the bound it
    /// acts with what it has, and says so.
    fn wait_for_params(&mut self, c: &Control) -> Result<()> {
        const BOUND: std::time::Duration = std::time::Duration::from_secs(2);
        let behind = |a: &Actor| a.net.is_some() && (!a.has_params || a.param_version < c.param_version);
        let t0 = std::time::Instant::now();
        while c.wait_for_params != 0 && behind(self) {
            if t0.elapsed() > BOUND {
                eprintln!(
                    "actor {}: tick {} names parameters version {} and {:.0} s passed without them: acting with version {} (this deterministic run no longer repeats exactly)",
                    self.id,
                    c.tick,
                    c.param_version,
                    BOUND.as_secs_f64(),
                    self.param_version
                );
                break;
            }
            std::thread::sleep(std::time::Duration::from_micros(100));
            self.load_params()?;
        }
        Ok(())
    }

    /// Carry out one control: the exit, when it ends the actor.
    fn on_control(&mut self, c: &Control) -> Result<Option<ActorExit>> {
        let control_latency_ns = protocol::now_ns().saturating_sub(c.sent_at_ns);
        let id = self.id;
        let order = control::order(c, id, self.episode.is_some(), self.episodes_started);
        match order {
            Order::WrongVersion(v) => {
                eprintln!("actor {id}: control message of protocol version {v} ignored (mine: {PROTOCOL_VERSION})");
                return Ok(None);
            }
            Order::Shutdown => {
                self.marker(flags::BYE)?;
                return Ok(Some(ActorExit::Shutdown));
            }
            // Heard, which is all a keep-alive is for (the caller resets the silence).
            Order::Wait => return Ok(None),
            Order::NotAddressed => {
                if self.joined {
                    self.joined = false;
                    self.episode = None;
                }
                return Ok(None);
            }
            Order::Reset(_) | Order::Step | Order::NoEpisode => {
                if !self.joined {
                    // A stream that depends on the run and when the actor joined, not on
                    // the process: a run repeats, and a restarted actor draws anew.
                    self.noise = StdRng::seed_from_u64(noise_seed(self.seed, id, c.tick));
                }
                self.joined = true
            }
        }
        // Pick up parameters published just before this tick.
        self.load_params()?;
        self.wait_for_params(c)?;
        let mut h = self.out.base;
        h.tick = c.tick;
        h.stage = c.stage;
        h.control_latency_ns = control_latency_ns;
        h.param_version = self.param_version;
        let env_step = Stopwatch::start();
        match order {
            Order::Reset(seed) => self.reset(seed, &mut h)?,
            Order::Step => self.step(c, &mut h)?,
            _ => {
                eprintln!("actor {id}: lockstep step {} without an episode; waiting for the next reset", c.tick);
                return Ok(None);
            }
        }
        self.costs.env.add_since(&env_step);
        self.publish(c, h)?;
        Ok(None)
    }

    fn reset(&mut self, seed: u64, h: &mut StepHeader) -> Result<()> {
        self.env.reset(seed)?;
        self.episodes_started += 1;
        h.flags = flags::FIRST;
        self.episode = Some(Episode { index: self.episodes_started, step: 0, worker_action: Vec::new() });
        Ok(())
    }

    fn step(&mut self, c: &Control, h: &mut StepHeader) -> Result<()> {
        let ep = self.episode.as_mut().expect("an order to step comes with an episode");
        let action = control::action(c, self.id, self.dim, &ep.worker_action, &mut self.noise);
        let out = self.env.step(&action)?;
        ep.step += 1;
        h.reward = out.reward;
        h.time = out.time;
        h.distance = out.distance;
        h.flags = if out.terminated { flags::TERMINATED } else { 0 } | if out.truncated { flags::TRUNCATED } else { 0 };
        h.applied_action[..self.dim].copy_from_slice(&action);
        Ok(())
    }

    /// The worker's x^(w), a^(w) and f_w on the new observation, and the step message.
    fn publish(&mut self, c: &Control, mut h: StepHeader) -> Result<()> {
        let dim = self.dim;
        // Under central inference the learner runs the policy on the frames it receives.
        let (x, a, f) = match self.net.as_ref() {
            Some(net) if c.stage != Stage::Directed => {
                self.costs.forward.time(|| net.evaluate(&self.env.observation(0), self.plan.features))
            }
            _ => (Vec::new(), vec![0.0; dim], 0.0),
        };
        let ep = self.episode.as_mut().expect("an episode after a reset or a step");
        h.episode = ep.index;
        h.step = ep.step;
        h.state_hash = self.env.state_hash();
        h.worker_action[..dim.min(MAX_ACTION)].copy_from_slice(&a[..dim]);
        h.q_value = f;
        ep.worker_action = a;
        let done = h.flags & (flags::TERMINATED | flags::TRUNCATED) != 0;
        self.costs.sending.time(|| self.out.send(h, self.env.frame(0), &x))?;
        self.costs.steps += 1;
        if done {
            self.episode = None;
        }
        Ok(())
    }
}

/// Run actor `id` (rendering `plan.camera`) until the learner or Ctrl-C stops it, or the
/// learner stays silent past its deadline.
pub fn run(
    cfg: &Config,
    run_id: &str,
    id: usize,
    plan: ActorPlan,
    transport: Transport,
    stop: Arc<AtomicBool>,
) -> Result<ActorEnd> {
    tch::set_num_threads(1);
    let mut actor = Actor::new(cfg, run_id, id, plan, transport)?;
    let mut learner_silence = LearnerSilence::new(cfg, actor.out.link.via() == Via::Remote);
    let (mut last_control, mut last_hello) = (Instant::now(), Instant::now());
    actor.marker(flags::HELLO)?;
    // An irrelevant view renders a camera turned away (Car-Track: a roadside one).
    let irrelevant = adrl_common::envs::irrelevant_mask(cfg)[plan.camera];
    let camera_name = format!(
        "{}{}",
        adrl_common::envs::camera_names(cfg.env.task)[plan.camera],
        if irrelevant { " (irrelevant)" } else { "" }
    );
    eprintln!(
        "actor {id}: up (pid {}, camera {camera_name}, {})",
        actor.out.base.incarnation,
        actor.net.as_ref().map_or("actions from the learner".to_string(), |n| format!("{} params", n.num_params()))
    );
    // The profile covers the loop, not the start-up (the GL context, the network).
    let whole = Stopwatch::start();
    let preempted_before = thread_preemptions();
    let exit = 'ticks: loop {
        if stop.load(Ordering::SeqCst) {
            actor.marker(flags::BYE)?;
            break 'ticks ActorExit::Shutdown;
        }
        actor.load_params()?;
        if hello_due(actor.joined, last_control.elapsed(), last_hello.elapsed()) {
            actor.marker(flags::HELLO)?;
            last_hello = Instant::now();
        }
        let controls = actor.costs.waiting.time(|| actor.out.link.receive_controls(Duration::from_millis(100)))?;
        let got_any = !controls.is_empty();
        for c in &controls {
            if let Some(exit) = actor.on_control(c)? {
                break 'ticks exit;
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
    let incarnation = actor.out.base.incarnation;
    let profile = actor.costs.profile(id, &camera_name, incarnation, whole_cost, actor.env.render_cost(), preemptions);
    eprintln!("{}", profile.line());
    Ok(ActorEnd { exit, profile })
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: fn(u64) -> Duration = Duration::from_millis;

    #[test]
    fn hellos_every_300_ms_until_joined_then_only_while_the_learner_is_silent() {
        assert!(!hello_due(false, MS(0), MS(300)));
        assert!(hello_due(false, MS(0), MS(301)));
        // Joined and hearing from the learner: no hellos.
        assert!(!hello_due(true, MS(900), MS(60_000)));
        // Silent for 2 s: every 0.5 s (a quarter of the silence, at least 0.3 s).
        assert!(!hello_due(true, MS(2000), MS(450)));
        assert!(hello_due(true, MS(2000), MS(501)));
        // Silent for a minute: at most every 5 s.
        assert!(!hello_due(true, MS(60_000), MS(4_900)));
        assert!(hello_due(true, MS(60_000), MS(5_001)));
    }
}
