//! How every off-policy method explores, one function per phase, called where the action
//! is chosen: in the actor process (its worker's action, the workers' stage) and in the
//! learner (the actions it chooses centrally: lockstep and directed stages). The first
//! `exploration.random_steps` act uniformly at random; then a = mu(s) + eps N(0, 1),
//! clamped to the action range, eps = `exploration.noise_std` (ADRL: its eps^(w)).

use rand::{Rng, RngExt};
use rand_distr::StandardNormal;

/// Every component of `a` uniform in the action range [-1, 1] (the warm-up).
pub fn uniform_fill(a: &mut [f32], rng: &mut impl Rng) {
    a.iter_mut().for_each(|x| *x = rng.random_range(-1.0f32..=1.0));
}

/// a + eps N(0, 1) per component, clamped to the action range [-1, 1].
pub fn add_gaussian_noise(a: &mut [f32], eps: f32, rng: &mut impl Rng) {
    for x in a.iter_mut() {
        *x = (*x + eps * rng.sample::<f32, _>(StandardNormal)).clamp(-1.0, 1.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::StdRng;

    #[test]
    fn noise_is_clamped_to_the_range_and_zero_noise_keeps_the_action() {
        let mut rng = StdRng::seed_from_u64(3);
        let mut a = vec![0.99f32, -0.99, 0.0];
        add_gaussian_noise(&mut a, 0.0, &mut rng);
        assert_eq!(a, vec![0.99, -0.99, 0.0]);
        let mut big = vec![0.0f32; 1000];
        add_gaussian_noise(&mut big, 10.0, &mut rng);
        assert!(big.iter().all(|x| (-1.0..=1.0).contains(x)) && big.iter().any(|x| x.abs() == 1.0));
        let mut u = vec![5.0f32; 1000];
        uniform_fill(&mut u, &mut rng);
        let mean = u.iter().sum::<f32>() / 1000.0;
        assert!(u.iter().all(|x| (-1.0..=1.0).contains(x)) && mean.abs() < 0.1, "mean {mean}");
    }
}
