//! What an actor's steps cost, by phase, for its log line and `actors.jsonl`.

use adrl_common::profile::PhaseCost;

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
pub(crate) struct StepCosts {
    /// `env.reset` or `env.step`, rendering included.
    pub env: PhaseCost,
    pub forward: PhaseCost,
    pub sending: PhaseCost,
    pub parameters: PhaseCost,
    pub waiting: PhaseCost,
    pub steps: u64,
}

impl StepCosts {
    pub fn profile(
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
