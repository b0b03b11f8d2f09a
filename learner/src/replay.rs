//! Replay memory that stores each step's frames once, as u8, and rebuilds frame stacks by
//! index. One arrival = the frames of the new state (one per view) plus what led to it
//! (action, reward(s), flags). A transition is (stack ending at i-1, a_i, r_i, stack ending
//! at i); stacks never reach past an episode's first arrival.

use std::borrow::Cow;

use adrl_common::envs::ObsShape;
use adrl_common::nets::{filled_cpu_tensor, run_parts};
use adrl_common::protocol::flags;
use rand::RngExt;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

/// In checkpoints (`runtime.checkpoint_replay`) a replay is written as the rows it holds,
/// not its capacity: 100k steps in a replay of 1e6 write 100k rows (see `Stored`).
#[derive(Deserialize)]
#[serde(try_from = "Stored<'static>")]
pub struct Replay {
    pub views: usize,
    /// Bytes of one view's observation at one step.
    pub frame_len: usize,
    pub obs: ObsShape,
    pub stack: usize,
    pub action_dim: usize,
    pub capacity: usize,
    frames: Vec<u8>,
    action: Vec<f32>,
    reward: Vec<f32>,
    /// The modified reward r^c (eq:r_c) in the global replay; equals `reward` elsewhere.
    reward_c: Vec<f32>,
    flag: Vec<u8>,
    live: Vec<u8>,
    /// Discounted return-to-go of r^c from each arrival to its episode's end, filled in
    /// when the episode ends (diagnostics: the critic's Q against what really came).
    #[serde(default)]
    mc_return: Vec<f32>,
    /// ... and whether it is filled (the episode ended while the arrival was stored).
    #[serde(default)]
    mc_known: Vec<bool>,
    /// gamma of those returns.
    #[serde(default)]
    discount: f32,
    next: usize,
    len: usize,
    /// Arrivals ever pushed (also counts those overwritten).
    pub pushed: u64,
}

/// A replay as checkpoints hold it: the first `len` rows of every column (all of them once
/// the ring has wrapped; the rest are zeros), padded back to the capacity on load. Written
/// borrowed from the live replay, read back owned.
#[derive(Serialize, Deserialize)]
struct Stored<'a> {
    views: usize,
    frame_len: usize,
    obs: ObsShape,
    stack: usize,
    action_dim: usize,
    capacity: usize,
    frames: Cow<'a, [u8]>,
    action: Cow<'a, [f32]>,
    reward: Cow<'a, [f32]>,
    reward_c: Cow<'a, [f32]>,
    flag: Cow<'a, [u8]>,
    live: Cow<'a, [u8]>,
    mc_return: Cow<'a, [f32]>,
    mc_known: Cow<'a, [bool]>,
    discount: f32,
    next: usize,
    len: usize,
    pushed: u64,
}

impl Serialize for Replay {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        // Rows [0, len) are the stored ones until the ring wraps, and then all are.
        let rows = self.len;
        let row = self.views * self.frame_len;
        Stored {
            views: self.views,
            frame_len: self.frame_len,
            obs: self.obs,
            stack: self.stack,
            action_dim: self.action_dim,
            capacity: self.capacity,
            frames: Cow::Borrowed(&self.frames[..rows * row]),
            action: Cow::Borrowed(&self.action[..rows * self.action_dim]),
            reward: Cow::Borrowed(&self.reward[..rows]),
            reward_c: Cow::Borrowed(&self.reward_c[..rows]),
            flag: Cow::Borrowed(&self.flag[..rows]),
            live: Cow::Borrowed(&self.live[..rows]),
            mc_return: Cow::Borrowed(&self.mc_return[..rows]),
            mc_known: Cow::Borrowed(&self.mc_known[..rows]),
            discount: self.discount,
            next: self.next,
            len: self.len,
            pushed: self.pushed,
        }
        .serialize(serializer)
    }
}

impl TryFrom<Stored<'static>> for Replay {
    type Error = String;

    fn try_from(s: Stored<'static>) -> Result<Replay, String> {
        let n = s.capacity;
        let rows = s.reward.len();
        let columns_agree = s.frames.len() == rows * s.views * s.frame_len
            && s.action.len() == rows * s.action_dim
            && [s.reward_c.len(), s.mc_return.len(), s.flag.len(), s.live.len(), s.mc_known.len()]
                .iter()
                .all(|&l| l == rows);
        if !columns_agree || rows > n || s.len > rows || (n > 0 && s.next >= n) {
            return Err(format!("a replay of {rows} rows that does not add up (capacity {n}, {} stored)", s.len));
        }
        fn padded<T: Clone>(column: Cow<'static, [T]>, len: usize, zero: T) -> Vec<T> {
            let mut v = column.into_owned();
            v.resize(len, zero);
            v
        }
        Ok(Replay {
            views: s.views,
            frame_len: s.frame_len,
            obs: s.obs,
            stack: s.stack,
            action_dim: s.action_dim,
            capacity: n,
            frames: padded(s.frames, n * s.views * s.frame_len, 0),
            action: padded(s.action, n * s.action_dim, 0.0),
            reward: padded(s.reward, n, 0.0),
            reward_c: padded(s.reward_c, n, 0.0),
            flag: padded(s.flag, n, 0),
            live: padded(s.live, n, 0),
            mc_return: padded(s.mc_return, n, 0.0),
            mc_known: padded(s.mc_known, n, false),
            discount: s.discount,
            next: s.next,
            len: s.len,
            pushed: s.pushed,
        })
    }
}

/// A sampled mini-batch, as tensors on the training device.
pub struct Batch {
    /// [B, V, 3*stack, H, W] in [0,1] (pixels) or [B, V, stack*dim] (vectors)
    pub obs: Tensor,
    pub next_obs: Tensor,
    pub action: Tensor,
    pub reward: Tensor,
    pub reward_c: Tensor,
    /// 1 where the episode terminated (no bootstrap); truncation bootstraps.
    pub terminated: Tensor,
    /// [B, V] bool: view alive in s and s'.
    pub live: Tensor,
    pub next_live: Tensor,
}

impl Batch {
    /// Another handle on the same tensors.
    pub fn shallow_clone(&self) -> Batch {
        Batch {
            obs: self.obs.shallow_clone(),
            next_obs: self.next_obs.shallow_clone(),
            action: self.action.shallow_clone(),
            reward: self.reward.shallow_clone(),
            reward_c: self.reward_c.shallow_clone(),
            terminated: self.terminated.shallow_clone(),
            live: self.live.shallow_clone(),
            next_live: self.next_live.shallow_clone(),
        }
    }
}

/// What arrives with one step, for `Replay::push`.
pub struct Arrival<'a> {
    /// Concatenated frames of all views (dead views: zeros).
    pub frames: &'a [u8],
    pub live_mask: u8,
    pub flags: u32,
    pub action: &'a [f32],
    pub reward: f32,
    pub reward_c: f32,
}

impl Replay {
    pub fn new(views: usize, obs: ObsShape, stack: usize, action_dim: usize, capacity: usize) -> Replay {
        let frame_len = obs.bytes();
        Replay {
            views,
            frame_len,
            obs,
            stack,
            action_dim,
            capacity,
            frames: vec![0; capacity * views * frame_len],
            action: vec![0.0; capacity * action_dim],
            reward: vec![0.0; capacity],
            reward_c: vec![0.0; capacity],
            flag: vec![0; capacity],
            live: vec![0; capacity],
            mc_return: vec![0.0; capacity],
            mc_known: vec![false; capacity],
            discount: 0.99,
            next: 0,
            len: 0,
            pushed: 0,
        }
    }

    /// The discount of the Monte-Carlo returns kept for diagnostics (the critic's gamma).
    pub fn with_discount(mut self, gamma: f64) -> Replay {
        self.discount = gamma as f32;
        self
    }

    /// Bytes held per arrival (frames of all views + metadata).
    pub fn bytes_per_arrival(&self) -> usize {
        self.views * self.frame_len + 4 * (self.action_dim + 2) + 2
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn push(&mut self, a: Arrival) {
        assert_eq!(a.frames.len(), self.views * self.frame_len, "arrival frames");
        let i = self.next;
        let fl = self.views * self.frame_len;
        self.frames[i * fl..(i + 1) * fl].copy_from_slice(a.frames);
        let ad = self.action_dim;
        self.action[i * ad..(i + 1) * ad].fill(0.0);
        self.action[i * ad..i * ad + a.action.len().min(ad)].copy_from_slice(&a.action[..a.action.len().min(ad)]);
        self.reward[i] = a.reward;
        self.reward_c[i] = a.reward_c;
        self.flag[i] = a.flags as u8;
        self.live[i] = a.live_mask;
        self.mc_known[i] = false;
        self.next = (i + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.pushed += 1;
        if a.flags & (flags::TERMINATED | flags::TRUNCATED) != 0 {
            self.fill_returns();
        }
    }

    /// The newest arrival ended an episode: walk back to its first arrival, filling in the
    /// discounted return of r^c from each. A truncated episode's returns stop at the time
    /// limit (they leave out what the critic bootstraps past it).
    fn fill_returns(&mut self) {
        let mut g = 0.0f32;
        for k in (0..self.len).rev() {
            let s = self.slot(k);
            if self.flag[s] as u32 & flags::FIRST != 0 {
                break;
            }
            g = self.reward_c[s] + self.discount * g;
            self.mc_return[s] = g;
            self.mc_known[s] = true;
        }
    }

    /// Ring position of the k-th oldest arrival.
    fn slot(&self, k: usize) -> usize {
        (self.next + self.capacity - self.len + k) % self.capacity
    }

    /// Transitions available: arrivals that are not the oldest and not an episode's first.
    pub fn transitions(&self) -> usize {
        (1..self.len).filter(|&k| self.flag[self.slot(k)] as u32 & flags::FIRST == 0).count()
    }

    /// Indices (age order) of the frames of the stack ending at age `k`, oldest first.
    fn stack_ages(&self, k: usize) -> Vec<usize> {
        let mut ages = vec![k; self.stack];
        let mut cur = k;
        for j in (0..self.stack - 1).rev() {
            if self.flag[self.slot(cur)] as u32 & flags::FIRST == 0 && cur > 0 {
                cur -= 1;
            }
            ages[j] = cur;
        }
        ages
    }

    /// Sample `n` transitions uniformly; with `view`, only those where that view was live in
    /// both states, and only that view's frames. None if too few are available.
    pub fn sample(&self, n: usize, view: Option<usize>, rng: &mut impl rand::Rng, device: Device) -> Option<Batch> {
        let picked = self.pick(n, view, false, rng)?;
        Some(self.batch(&picked, view, device))
    }

    /// Sample `n` transitions whose episode has ended, with their discounted returns [B, 1]
    /// (see `fill_returns`): what the critic's Q(s, a) of the stored action should match.
    pub fn sample_with_returns(
        &self,
        n: usize,
        view: Option<usize>,
        rng: &mut impl rand::Rng,
        device: Device,
    ) -> Option<(Batch, Tensor)> {
        let picked = self.pick(n, view, true, rng)?;
        let g: Vec<f32> = picked.iter().map(|&k| self.mc_return[self.slot(k)]).collect();
        Some((self.batch(&picked, view, device), Tensor::from_slice(&g).view([-1, 1]).to_device(device)))
    }

    /// Ages of `n` random transitions (with `view` live at both ends; with `known_return`
    /// only of finished episodes); None if too few are there.
    fn pick(&self, n: usize, view: Option<usize>, known_return: bool, rng: &mut impl rand::Rng) -> Option<Vec<usize>> {
        if self.len < 2 {
            return None;
        }
        let mut picked = Vec::with_capacity(n);
        let mut tries = 0;
        while picked.len() < n {
            tries += 1;
            if tries > 50 * n + 1000 {
                return None;
            }
            let k = rng.random_range(1..self.len);
            let (s, p) = (self.slot(k), self.slot(k - 1));
            if self.flag[s] as u32 & flags::FIRST != 0 || (known_return && !self.mc_known[s]) {
                continue;
            }
            if let Some(v) = view
                && (self.live[s] & (1 << v) == 0 || self.live[p] & (1 << v) == 0)
            {
                continue;
            }
            picked.push(k);
        }
        Some(picked)
    }

    fn batch(&self, picked: &[usize], view: Option<usize>, device: Device) -> Batch {
        let n = picked.len();
        let views: Vec<usize> = match view {
            Some(v) => vec![v],
            None => (0..self.views).collect(),
        };
        let obs = self.gather(&picked.iter().map(|k| k - 1).collect::<Vec<_>>(), &views, device);
        let next_obs = self.gather(picked, &views, device);
        let slots: Vec<usize> = picked.iter().map(|&k| self.slot(k)).collect();
        let prev: Vec<usize> = picked.iter().map(|&k| self.slot(k - 1)).collect();
        let ad = self.action_dim;
        let action: Vec<f32> = slots.iter().flat_map(|&s| self.action[s * ad..(s + 1) * ad].iter().copied()).collect();
        let col = |v: &Vec<f32>| Tensor::from_slice(&slots.iter().map(|&s| v[s]).collect::<Vec<_>>()).view([-1, 1]);
        let term: Vec<f32> =
            slots.iter().map(|&s| if self.flag[s] as u32 & flags::TERMINATED != 0 { 1.0 } else { 0.0 }).collect();
        let live_of = |ss: &[usize]| {
            let bits: Vec<u8> = ss.iter().flat_map(|&s| views.iter().map(move |&v| (self.live[s] >> v) & 1)).collect();
            Tensor::from_slice(&bits).view([ss.len() as i64, views.len() as i64]).to_kind(Kind::Bool).to_device(device)
        };
        Batch {
            obs,
            next_obs,
            action: Tensor::from_slice(&action).view([n as i64, ad as i64]).to_device(device),
            reward: col(&self.reward).to_device(device),
            reward_c: col(&self.reward_c).to_device(device),
            terminated: Tensor::from_slice(&term).view([-1, 1]).to_device(device),
            live: live_of(&prev),
            next_live: live_of(&slots),
        }
    }

    /// Observation stacks ending at the given ages, as network input (see `Batch::obs`).
    fn gather(&self, ages: &[usize], views: &[usize], device: Device) -> Tensor {
        let fl = self.frame_len;
        let frame = |a: usize, v: usize| {
            let off = (self.slot(a) * self.views + v) * fl;
            &self.frames[off..off + fl]
        };
        match self.obs {
            ObsShape::Pixels { side } => {
                let (b, nv) = (ages.len() as i64, views.len() as i64);
                let lut = unit_floats();
                let per_stack = side * side * 3 * self.stack;
                let write = |ages: &[usize], out: &mut [f32]| {
                    let mut obs = out.chunks_exact_mut(per_stack);
                    for &k in ages {
                        let stack = self.stack_ages(k);
                        for &v in views {
                            let frames: Vec<&[u8]> = stack.iter().map(|&a| frame(a, v)).collect();
                            write_stack(obs.next().expect("one slot per sample and view"), &frames, &lut);
                        }
                    }
                };
                let input = filled_cpu_tensor(&[b, nv, side as i64, side as i64, (self.stack * 3) as i64], |out| {
                    // The samples split over the caller's libtorch threads, as a libtorch
                    // kernel would split them (one thread on an actor or a member group's
                    // thread); small batches stay on this thread (a thread costs ~20-50 us).
                    const MIN_FLOATS: usize = 1 << 18;
                    let threads = (tch::get_num_threads().max(1) as usize).min(out.len() / MIN_FLOATS).max(1);
                    let per = ages.len().div_ceil(threads).max(1);
                    let parts = ages.chunks(per).zip(out.chunks_mut(per * per_stack * views.len()));
                    run_parts(parts.collect(), |(a, o)| write(a, o));
                });
                input.to_device(device).permute([0, 1, 4, 2, 3])
            }
            ObsShape::Vector { .. } => {
                let mut bytes = Vec::with_capacity(ages.len() * views.len() * self.stack * fl);
                for &k in ages {
                    let stack = self.stack_ages(k);
                    for &v in views {
                        for &a in &stack {
                            bytes.extend_from_slice(frame(a, v));
                        }
                    }
                }
                obs_to_tensor(&bytes, ages.len(), views.len(), self.stack, self.obs, device)
            }
        }
    }
}

/// Stored stacks (per sample, per view, `stack` observations oldest first) to the network
/// input: frames as `stacks_to_tensor` lays them out, vectors as [B, V, stack * dim].
pub fn obs_to_tensor(bytes: &[u8], batch: usize, views: usize, stack: usize, obs: ObsShape, device: Device) -> Tensor {
    match obs {
        ObsShape::Pixels { side } => stacks_to_tensor(bytes, batch, views, stack, side, device),
        ObsShape::Vector { dim } => Tensor::from_slice(&adrl_common::envs::bytes_f32(bytes))
            .view([batch as i64, views as i64, (stack * dim) as i64])
            .to_device(device),
    }
}

/// Frame stacks as stored (per sample, per view, `stack` HWC u8 frames oldest first) to the
/// network input [B, V, 3*S, H, W] in [0,1], channel index = frame * 3 + colour as in the
/// actor's FrameStack. The tensor is channels-last in memory ([B, V, H, W, 3*S]): libtorch's
/// CPU convolutions run ~25% faster on that layout than on contiguous NCHW.
pub fn stacks_to_tensor(bytes: &[u8], batch: usize, views: usize, stack: usize, side: usize, device: Device) -> Tensor {
    let frame_len = side * side * 3;
    assert_eq!(bytes.len(), batch * views * stack * frame_len, "stacks of {batch} x {views} x {stack} frames");
    let lut = unit_floats();
    let (b, nv, c) = (batch as i64, views as i64, (stack * 3) as i64);
    let input = filled_cpu_tensor(&[b, nv, side as i64, side as i64, c], |out| {
        let per_obs = frame_len * stack;
        for (dst, src) in out.chunks_exact_mut(per_obs).zip(bytes.chunks_exact(per_obs)) {
            write_stack(dst, &src.chunks_exact(frame_len).collect::<Vec<_>>(), &lut);
        }
    });
    input.to_device(device).permute([0, 1, 4, 2, 3])
}

/// byte -> byte / 255 as a float, looked up.
fn unit_floats() -> [f32; 256] {
    std::array::from_fn(|x| x as f32 / 255.0)
}

/// One observation's stack of HWC u8 frames (oldest first) into the network's channels-last
/// input: per pixel, the frames' RGB side by side (channel = frame * 3 + colour), each byte
/// / 255. One pass: converting with libtorch took three (copy, to float, divide).
fn write_stack(out: &mut [f32], frames: &[&[u8]], lut: &[f32; 256]) {
    let c = 3 * frames.len();
    for (j, frame) in frames.iter().enumerate() {
        for (dst, src) in out.chunks_exact_mut(c).zip(frame.chunks_exact(3)) {
            for (d, &x) in dst[3 * j..3 * j + 3].iter_mut().zip(src) {
                *d = lut[x as usize];
            }
        }
    }
}

impl Replay {
    /// Sample from several replays as one: each of the `n` transitions comes from a memory
    /// chosen in proportion to its size (D3PG's shared replay, kept as one ring per actor
    /// so that frame stacks never mix two actors' episodes).
    pub fn sample_union(replays: &[Replay], n: usize, rng: &mut impl rand::Rng, device: Device) -> Option<Batch> {
        let total: usize = replays.iter().map(|r| r.len()).sum();
        if total < 2 {
            return None;
        }
        let mut counts = vec![0usize; replays.len()];
        for _ in 0..n {
            let mut k = rng.random_range(0..total);
            for (i, r) in replays.iter().enumerate() {
                if k < r.len() {
                    counts[i] += 1;
                    break;
                }
                k -= r.len();
            }
        }
        let parts: Vec<Batch> = replays
            .iter()
            .zip(&counts)
            .filter(|(_, c)| **c > 0)
            .map(|(r, &c)| r.sample(c, None, rng, device))
            .collect::<Option<Vec<_>>>()?;
        let cat = |f: fn(&Batch) -> &Tensor| Tensor::cat(&parts.iter().map(f).collect::<Vec<_>>(), 0);
        Some(Batch {
            obs: cat(|b| &b.obs),
            next_obs: cat(|b| &b.next_obs),
            action: cat(|b| &b.action),
            reward: cat(|b| &b.reward),
            reward_c: cat(|b| &b.reward_c),
            terminated: cat(|b| &b.terminated),
            live: cat(|b| &b.live),
            next_live: cat(|b| &b.next_live),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn frame(v: u8) -> Vec<u8> {
        vec![v; 3]
    }

    #[test]
    fn frame_stacks_become_the_layout_libtorch_makes_of_them() {
        // The one-pass conversion against libtorch's own permute, to-float and divide of
        // the same bytes: [B, V, 3*S, H, W], channel = frame * 3 + colour.
        let (b, v, st, side) = (2, 3, 3, 5);
        let bytes: Vec<u8> = (0..b * v * st * side * side * 3).map(|i| (i * 37 % 256) as u8).collect();
        let ours = stacks_to_tensor(&bytes, b, v, st, side, Device::Cpu);
        let (bi, vi, si, sd) = (b as i64, v as i64, st as i64, side as i64);
        let theirs = Tensor::from_slice(&bytes)
            .view([bi, vi, si, sd, sd, 3])
            .permute([0, 1, 2, 5, 3, 4])
            .reshape([bi, vi, si * 3, sd, sd])
            .to_kind(Kind::Float)
            / 255.0;
        assert_eq!(ours.size(), theirs.size());
        assert_eq!((ours - theirs).abs().max().double_value(&[]), 0.0);
    }

    #[test]
    fn a_gather_split_over_threads_writes_what_one_thread_writes() {
        // 2 views of 48x48, stacks of 4, episodes of 7: 64 samples are 2.8M floats per
        // gather, enough to split; the episode starts exercise the shortened stacks.
        let (side, views) = (48, 2);
        let mut r = Replay::new(views, ObsShape::Pixels { side }, 4, 1, 300);
        for i in 0..200usize {
            let frames: Vec<u8> = (0..views * side * side * 3).map(|j| ((i * 131 + j * 7) % 256) as u8).collect();
            let f = if i % 7 == 0 { flags::FIRST } else { 0 };
            r.push(Arrival { frames: &frames, live_mask: 3, flags: f, action: &[0.0], reward: 0.0, reward_c: 0.0 });
        }
        let ages: Vec<usize> = (0..64).map(|k| 1 + (k * 37) % 198).collect();
        // Its own thread: the libtorch thread count is a per-thread setting.
        let (one, two) = std::thread::spawn(move || {
            tch::set_num_threads(1);
            let one = r.gather(&ages, &[0, 1], Device::Cpu);
            tch::set_num_threads(2);
            (one, r.gather(&ages, &[0, 1], Device::Cpu))
        })
        .join()
        .unwrap();
        assert_eq!(one.size(), vec![64, 2, 12, 48, 48]);
        assert!(one.equal(&two), "the split gather differs");
    }

    #[test]
    fn stacks_stop_at_episode_start_and_transitions_never_cross_episodes() {
        let mut r = Replay::new(1, ObsShape::Pixels { side: 1 }, 3, 1, 16);
        // Episode 1: frames 10, 11, 12; episode 2: frames 20, 21.
        let push = |r: &mut Replay, v: u8, f: u32, a: f32| {
            r.push(Arrival { frames: &frame(v), live_mask: 1, flags: f, action: &[a], reward: v as f32, reward_c: 0.0 })
        };
        push(&mut r, 10, flags::FIRST, 0.0);
        push(&mut r, 11, 0, 0.1);
        push(&mut r, 12, flags::TERMINATED, 0.2);
        push(&mut r, 20, flags::FIRST, 0.0);
        push(&mut r, 21, flags::TRUNCATED, 0.3);
        assert_eq!(r.transitions(), 3);
        assert_eq!(r.stack_ages(0), vec![0, 0, 0]);
        assert_eq!(r.stack_ages(2), vec![0, 1, 2]);
        assert_eq!(r.stack_ages(4), vec![3, 3, 4]);
        let mut rng = rand::rngs::StdRng::seed_from_u64(1);
        let b = r.sample(64, None, &mut rng, Device::Cpu).unwrap();
        let rewards: Vec<f32> = Vec::try_from(b.reward.view(-1)).unwrap();
        let term: Vec<f32> = Vec::try_from(b.terminated.view(-1)).unwrap();
        let obs: Vec<f32> = Vec::try_from(b.obs.reshape(-1)).unwrap();
        let next: Vec<f32> = Vec::try_from(b.next_obs.reshape(-1)).unwrap();
        for i in 0..64 {
            // Never the first arrival of an episode as the target.
            assert!([11.0, 12.0, 21.0].contains(&rewards[i]));
            assert_eq!(term[i] == 1.0, rewards[i] == 12.0, "only frame 12 terminated");
            // Newest frame of s' is the reward's frame; s is the frame before it.
            let newest_next = (next[i * 9 + 8] * 255.0).round();
            let newest = (obs[i * 9 + 8] * 255.0).round();
            assert_eq!(newest_next, rewards[i]);
            assert_eq!(newest, rewards[i] - 1.0);
        }
    }

    #[test]
    fn ring_overwrites_oldest_and_view_sampling_respects_liveness() {
        let mut r = Replay::new(2, ObsShape::Pixels { side: 1 }, 1, 1, 4);
        for k in 0..10u8 {
            let f = [frame(k), frame(100 + k)].concat();
            let live = if k % 2 == 0 { 0b11 } else { 0b01 };
            r.push(Arrival { frames: &f, live_mask: live, flags: 0, action: &[0.0], reward: k as f32, reward_c: 0.0 });
        }
        assert_eq!((r.len(), r.pushed), (4, 10));
        let mut rng = rand::rngs::StdRng::seed_from_u64(2);
        // View 1 is never live in two consecutive arrivals: nothing to sample.
        assert!(r.sample(4, Some(1), &mut rng, Device::Cpu).is_none());
        let b = r.sample(8, Some(0), &mut rng, Device::Cpu).unwrap();
        assert_eq!(b.obs.size(), vec![8, 1, 3, 1, 1]);
        let rewards: Vec<f32> = Vec::try_from(b.reward.view(-1)).unwrap();
        assert!(rewards.iter().all(|&x| (7.0..=9.0).contains(&x)), "{rewards:?}");
    }
    #[test]
    fn a_checkpointed_replay_holds_its_rows_not_its_capacity_and_comes_back_whole() {
        let encode = |r: &Replay| bincode::serde::encode_to_vec(r, bincode::config::standard()).unwrap();
        let decode =
            |b: &[u8]| -> Replay { bincode::serde::decode_from_slice(b, bincode::config::standard()).unwrap().0 };
        for (capacity, pushes) in [(10_000, 30u8), (8, 30)] {
            let mut r = Replay::new(2, ObsShape::Pixels { side: 1 }, 2, 1, capacity);
            for k in 0..pushes {
                let f = [frame(k), frame(100 + k)].concat();
                let flags = if k % 7 == 0 {
                    flags::FIRST
                } else if k % 7 == 6 {
                    flags::TERMINATED
                } else {
                    0
                };
                r.push(Arrival {
                    frames: &f,
                    live_mask: 0b11,
                    flags,
                    action: &[k as f32],
                    reward: k as f32,
                    reward_c: 1.0,
                });
            }
            let bytes = encode(&r);
            // 30 rows of 6 frame bytes and a few numbers, whatever the capacity.
            assert!(bytes.len() < 30 * 64, "capacity {capacity}: {} bytes", bytes.len());
            let back = decode(&bytes);
            assert_eq!((back.len(), back.pushed, back.capacity), (r.len(), r.pushed, r.capacity));
            assert_eq!(encode(&back), bytes, "capacity {capacity}: not the same replay");
            // The same samples from the same stream.
            let sample = |r: &Replay| {
                let b = r.sample(16, None, &mut rand::rngs::StdRng::seed_from_u64(3), Device::Cpu).unwrap();
                (Vec::<f32>::try_from(b.reward.view(-1)).unwrap(), Vec::<f32>::try_from(b.obs.view(-1)).unwrap())
            };
            assert_eq!(sample(&back), sample(&r));
        }
        // A replay.bin whose columns do not add up is refused, not sampled from.
        let mut r = Replay::new(1, ObsShape::Pixels { side: 1 }, 1, 1, 4);
        r.push(Arrival {
            frames: &frame(1),
            live_mask: 1,
            flags: flags::FIRST,
            action: &[0.0],
            reward: 0.0,
            reward_c: 0.0,
        });
        r.next = 9;
        let bad: Result<(Replay, usize), _> =
            bincode::serde::decode_from_slice(&encode(&r), bincode::config::standard());
        assert!(bad.is_err());
    }
}
