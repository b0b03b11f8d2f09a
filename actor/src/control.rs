//! What a control message asks of an actor: pure decisions, tested without processes.

use adrl_common::exploration;
use adrl_common::protocol::{Control, ControlKind, PROTOCOL_VERSION, Stage};
use rand::Rng;

/// Independent-stage reset seed of actor `id`'s `episode`-th episode.
pub fn independent_seed(base: u64, id: usize, episode: u64) -> u64 {
    base.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ ((id as u64) << 48) ^ episode.wrapping_mul(0xbf58_476d_1ce4_e5b9)
}

/// What one control asks of actor `id`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Order {
    /// A message of another protocol version: ignored, said once per message.
    WrongVersion(u32),
    /// Say goodbye and exit.
    Shutdown,
    /// The learner is busy but alive: do nothing, keep the episode and the place in it.
    Wait,
    /// Not addressed this tick: the learner counts this actor out (not joined yet, or
    /// masked); an episode it knew is forgotten.
    NotAddressed,
    /// Start an episode with this seed.
    Reset(u64),
    /// Step the current episode.
    Step,
    /// A lockstep step for an actor without an episode: wait for the next lockstep reset.
    NoEpisode,
}

/// The order in `c` for actor `id`, which has an episode or not and has started
/// `episodes_started` so far.
pub fn order(c: &Control, id: usize, has_episode: bool, episodes_started: u64) -> Order {
    if c.version != PROTOCOL_VERSION {
        return Order::WrongVersion(c.version);
    }
    if c.kind == ControlKind::Shutdown {
        return Order::Shutdown;
    }
    // Before the mask: a keep-alive addresses nobody, and must not count anyone out.
    if c.kind == ControlKind::KeepAlive {
        return Order::Wait;
    }
    if c.expect_mask & (1 << id) == 0 {
        return Order::NotAddressed;
    }
    let own_seed = || Order::Reset(independent_seed(c.seed, id, episodes_started));
    match (c.kind, c.stage) {
        (ControlKind::Reset, Stage::Lockstep) => Order::Reset(c.seed),
        (ControlKind::Reset, Stage::Independent | Stage::Directed) => own_seed(),
        // The learner lost a step of this episode (or never saw it begin).
        (ControlKind::Step, Stage::Independent | Stage::Directed) if c.reset_mask & (1 << id) != 0 => own_seed(),
        (ControlKind::Step, Stage::Independent | Stage::Directed) if !has_episode => own_seed(),
        (ControlKind::Step, Stage::Lockstep) if !has_episode => Order::NoEpisode,
        _ => Order::Step,
    }
}

/// The action actor `id` applies on a step of `c`: the global action a^c in lockstep, the
/// learner's choice for it when directed, and in the workers' stage uniform noise during
/// the warm-up or its worker's a^(w) plus eps^(w) N(0, 1), clamped to [-1, 1].
pub fn action(c: &Control, id: usize, dim: usize, worker_action: &[f32], noise: &mut impl Rng) -> Vec<f32> {
    match c.stage {
        Stage::Lockstep => c.action[..dim].to_vec(),
        Stage::Directed => c.actions[id][..dim].to_vec(),
        Stage::Independent if c.random_mask & (1 << id) != 0 => {
            let mut a = vec![0.0; dim];
            exploration::uniform_fill(&mut a, noise);
            a
        }
        Stage::Independent => {
            let mut a = worker_action.to_vec();
            exploration::add_gaussian_noise(&mut a, c.eps[id], noise);
            a
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    fn control(kind: ControlKind, stage: Stage, expect_mask: u32) -> Control {
        Control { version: PROTOCOL_VERSION, kind, stage, expect_mask, seed: 77, ..Default::default() }
    }

    #[test]
    fn messages_of_another_version_and_shutdowns_come_before_the_mask() {
        let mut c = control(ControlKind::Step, Stage::Lockstep, 0);
        c.version = PROTOCOL_VERSION + 1;
        assert_eq!(order(&c, 0, true, 0), Order::WrongVersion(PROTOCOL_VERSION + 1));
        // A shutdown reaches every actor, addressed or not.
        assert_eq!(order(&control(ControlKind::Shutdown, Stage::Lockstep, 0), 2, false, 0), Order::Shutdown);
    }

    #[test]
    fn a_keep_alive_counts_nobody_out_and_starts_nothing() {
        // It addresses no actor (mask 0), yet one with an episode keeps it and one without
        // is not sent to a reset, in every stage.
        for stage in [Stage::Independent, Stage::Lockstep, Stage::Directed] {
            let c = control(ControlKind::KeepAlive, stage, 0);
            assert_eq!(order(&c, 1, true, 3), Order::Wait);
            assert_eq!(order(&c, 0, false, 0), Order::Wait);
        }
    }

    #[test]
    fn an_actor_outside_the_mask_is_counted_out() {
        let c = control(ControlKind::Step, Stage::Independent, 0b0101);
        assert_eq!(order(&c, 1, true, 3), Order::NotAddressed);
        assert_eq!(order(&c, 2, true, 3), Order::Step);
    }

    #[test]
    fn lockstep_resets_share_the_learners_seed_and_independent_ones_do_not() {
        let lock = control(ControlKind::Reset, Stage::Lockstep, 0b11);
        assert_eq!(order(&lock, 0, true, 5), Order::Reset(77));
        assert_eq!(order(&lock, 1, false, 9), Order::Reset(77));
        let own = control(ControlKind::Reset, Stage::Independent, 0b11);
        let (a, b) = (order(&own, 0, true, 5), order(&own, 1, true, 5));
        assert_eq!(a, Order::Reset(independent_seed(77, 0, 5)));
        assert_ne!(a, b, "two actors' independent episodes start from the same seed");
        assert_ne!(a, order(&own, 0, true, 6), "an actor's next episode repeats its seed");
    }

    #[test]
    fn a_step_without_an_episode_starts_one_except_in_lockstep() {
        let ind = control(ControlKind::Step, Stage::Independent, 1);
        assert_eq!(order(&ind, 0, false, 2), Order::Reset(independent_seed(77, 0, 2)));
        let dir = control(ControlKind::Step, Stage::Directed, 1);
        assert_eq!(order(&dir, 0, false, 2), Order::Reset(independent_seed(77, 0, 2)));
        let lock = control(ControlKind::Step, Stage::Lockstep, 1);
        assert_eq!(order(&lock, 0, false, 2), Order::NoEpisode);
        assert_eq!(order(&lock, 0, true, 2), Order::Step);
    }

    #[test]
    fn the_reset_mask_restarts_an_independent_episode_the_learner_lost() {
        let mut c = control(ControlKind::Step, Stage::Independent, 0b11);
        c.reset_mask = 0b10;
        assert_eq!(order(&c, 0, true, 4), Order::Step);
        assert_eq!(order(&c, 1, true, 4), Order::Reset(independent_seed(77, 1, 4)));
        // Lockstep episodes are restarted by a lockstep reset only.
        let mut l = control(ControlKind::Step, Stage::Lockstep, 0b11);
        l.reset_mask = 0b11;
        assert_eq!(order(&l, 1, true, 4), Order::Step);
    }

    #[test]
    fn actions_come_from_the_stage() {
        let mut rng = StdRng::seed_from_u64(1);
        let mut c = control(ControlKind::Step, Stage::Lockstep, 0b11);
        c.action[..3].copy_from_slice(&[0.1, -0.2, 0.3]);
        c.actions[1][..3].copy_from_slice(&[0.5, 0.6, 0.7]);
        assert_eq!(action(&c, 1, 3, &[0.9; 3], &mut rng), [0.1, -0.2, 0.3]);
        c.stage = Stage::Directed;
        assert_eq!(action(&c, 1, 3, &[0.9; 3], &mut rng), [0.5, 0.6, 0.7]);
        // Independent, eps 0: the worker's own action exactly.
        c.stage = Stage::Independent;
        assert_eq!(action(&c, 1, 3, &[0.9, -0.4, 0.0], &mut rng), [0.9, -0.4, 0.0]);
    }

    #[test]
    fn exploration_noise_is_clamped_and_the_warm_up_is_uniform() {
        let mut rng = StdRng::seed_from_u64(2);
        let mut c = control(ControlKind::Step, Stage::Independent, 1);
        c.eps[0] = 5.0;
        let noisy: Vec<f32> = (0..200).flat_map(|_| action(&c, 0, 3, &[0.95; 3], &mut rng)).collect();
        assert!(noisy.iter().all(|a| (-1.0..=1.0).contains(a)));
        assert!(noisy.contains(&1.0) && noisy.contains(&-1.0), "eps 5 never reached a bound");
        c.random_mask = 1;
        let uniform: Vec<f32> = (0..2000).flat_map(|_| action(&c, 0, 3, &[0.95; 3], &mut rng)).collect();
        let mean = uniform.iter().sum::<f32>() / uniform.len() as f32;
        // Uniform on [-1, 1] ignores the worker's 0.95: mean ~0 (std of the mean ~0.01).
        assert!(mean.abs() < 0.05, "warm-up actions' mean {mean}");
    }
}
