//! Frame processing shared by the actors (acting) and the learner (replay): down-sampling,
//! per-view Gaussian noise on [0,1] pixels, and frame stacks.

use rand::RngExt;
use rand_distr::StandardNormal;

/// Average `scale x scale` blocks of an RGB image of side `side * scale` to side `side`.
pub fn downsample_rgb(src: &[u8], side: usize, scale: usize) -> Vec<u8> {
    if scale == 1 {
        return src.to_vec();
    }
    let big = side * scale;
    debug_assert_eq!(src.len(), big * big * 3);
    let mut out = vec![0u8; side * side * 3];
    let norm = (scale * scale) as u32;
    for y in 0..side {
        for x in 0..side {
            for c in 0..3 {
                let mut acc = 0u32;
                for dy in 0..scale {
                    let row = (y * scale + dy) * big;
                    for dx in 0..scale {
                        acc += src[(row + x * scale + dx) * 3 + c] as u32;
                    }
                }
                out[(y * side + x) * 3 + c] = ((acc + norm / 2) / norm) as u8;
            }
        }
    }
    out
}

/// Add N(0, var) to every pixel read as a value in [0,1], clip to [0,1], and quantise back.
/// Noise goes in before the frame leaves the actor, so replay holds exactly what it saw.
pub fn add_pixel_noise(frame: &mut [u8], var: f64, rng: &mut impl rand::Rng) {
    if var <= 0.0 {
        return;
    }
    let sd = var.sqrt() * 255.0;
    for p in frame.iter_mut() {
        let n: f64 = rng.sample(StandardNormal);
        *p = (*p as f64 + sd * n).round().clamp(0.0, 255.0) as u8;
    }
}

/// The last `depth` frames of one view, oldest first; a new episode fills it with its first frame.
#[derive(Debug, Clone)]
pub struct FrameStack {
    depth: usize,
    frames: std::collections::VecDeque<Vec<u8>>,
}

impl FrameStack {
    pub fn new(depth: usize) -> FrameStack {
        FrameStack { depth, frames: std::collections::VecDeque::with_capacity(depth) }
    }

    pub fn reset(&mut self, first: &[u8]) {
        self.frames.clear();
        for _ in 0..self.depth {
            self.frames.push_back(first.to_vec());
        }
    }

    pub fn push(&mut self, frame: &[u8]) {
        if self.frames.len() == self.depth {
            self.frames.pop_front();
        }
        self.frames.push_back(frame.to_vec());
    }

    /// The frames, oldest first, concatenated (HWC u8 each): the replay's storage layout.
    pub fn bytes(&self) -> Vec<u8> {
        self.frames.iter().flat_map(|f| f.iter().copied()).collect()
    }

    /// Channels-first float planes [depth*3, side, side] in [0,1], the network's input layout.
    pub fn to_chw(&self, side: usize) -> Vec<f32> {
        let refs: Vec<&[u8]> = self.frames.iter().map(|f| f.as_slice()).collect();
        stack_to_chw(&refs, side)
    }
}

/// HWC u8 frames (oldest first) to CHW f32 planes in [0,1].
pub fn stack_to_chw(frames: &[&[u8]], side: usize) -> Vec<f32> {
    let plane = side * side;
    let mut out = vec![0f32; frames.len() * 3 * plane];
    for (k, f) in frames.iter().enumerate() {
        for i in 0..plane {
            for c in 0..3 {
                out[(k * 3 + c) * plane + i] = f[i * 3 + c] as f32 / 255.0;
            }
        }
    }
    out
}

/// Write an RGB frame as PNG.
pub fn write_png(path: &std::path::Path, rgb: &[u8], width: usize, height: usize) -> anyhow::Result<()> {
    let file = std::fs::File::create(path).map_err(|e| anyhow::anyhow!("cannot create {}: {e}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width as u32, height as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.write_header()?.write_image_data(rgb)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn noise_has_the_configured_variance() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        for var in [0.01, 0.05] {
            let mut f = vec![128u8; 200_000];
            add_pixel_noise(&mut f, var, &mut rng);
            let vals: Vec<f64> = f.iter().map(|&p| (p as f64 - 128.0) / 255.0).collect();
            let mean = vals.iter().sum::<f64>() / vals.len() as f64;
            let v = vals.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / vals.len() as f64;
            // Clipping at 0/1 trims a little of the tail at var 0.05 (sd 0.22 around 0.5).
            assert!((v - var).abs() / var < 0.08, "var {var}: measured {v}");
            assert!(mean.abs() < 0.005);
        }
    }

    #[test]
    fn downsample_averages_blocks_and_stack_is_chw() {
        let big: Vec<u8> = (0..4 * 4 * 3).map(|i| if (i / 3) % 2 == 0 { 0 } else { 200 }).collect();
        let small = downsample_rgb(&big, 2, 2);
        assert_eq!(small, vec![100; 12]);
        let mut s = FrameStack::new(2);
        s.reset(&[255, 0, 0]);
        s.push(&[0, 255, 0]);
        assert_eq!(s.to_chw(1), vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
    }
}
