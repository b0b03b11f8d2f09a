//! Car-Track: the paper's TORCS experiment as a MuJoCo driving task.
//!
//! TORCS as the paper used it (its `scr_server` robot and images handed to another
//! process) is not installable here, so this builds what the paper describes in MuJoCo,
//! rendered and stepped like the other tasks:
//! - a car: a chassis on a free joint, two steerable front wheels (position servos) and two
//!   driven rear wheels, with mass, tyre friction and torque limits that let it slide off
//!   the road when it corners too fast; the three actions are the paper's: acceleration,
//!   braking and steering (each in [-1, 1]; pedals from actions by `env.car_pedals`, `pedals_of`);
//! - six closed tracks generated from fixed seeds, with different lengths, curvature
//!   profiles and widths, drawn as textures (grey road, white edge lines, a dashed centre
//!   line) on the same flat ground: tracks 0-4 for training (one per episode, chosen from
//!   the reset seed) and track 5 held out for testing (the paper: five training tracks and
//!   Wheel 2);
//! - the reward of Lillicrap et al.'s TORCS runs, per frame-skip block:
//!   r = 0.1 (v_l - |v_t| - |v_l| |d| / (w / 2)), with v_l and v_t the car's speed along and
//!   across the track's axis (m/s), d its distance from the road's centre line and w the
//!   road's width. As in gym_torcs (the TORCS wrapper of those runs), the episode ends when
//!   the car leaves the road (|d| > w / 2; that block earns `env.car_off_track_reward`),
//!   faces backwards (its heading more than 90 degrees from the track's direction), or,
//!   after `env.car_stall_after_s`, moves along the track slower than
//!   `env.car_min_progress_kmh`; "time" and "distance" are how long and how far along the
//!   track it drove until then;
//! - four cameras like the paper's TORCS views (TORCS 1.3.4's predefined ones), on the car:
//!   `inside` (from the car's nose, forward: it does not show the car, like TORCS's
//!   inside-car view), `behind-far`, `behind-near`, and `behind-30` (30 m behind and above);
//!   an irrelevant view is, as in the paper, a fixed camera beside the road that sees the
//!   car only while it passes (`roadside_camera`);
//!
//! Plugging in a real SCR-enabled TORCS would take another `MultiViewEnv` backend that
//! speaks the scr_server UDP protocol for the state and actions and grabs each camera's
//! image from a patched TORCS build (as the paper's group did); everything above the
//! environment stays as it is.

use std::fmt::Write;

use adrl_config::CarPedals;
use rand::{RngExt, SeedableRng, rngs::StdRng};

/// Tracks in the world: 0-4 train, 5 tests.
pub use adrl_config::car_tracks::{TEST_TRACK, TRACKS, TRAINING_TRACKS};
/// Distance between the tracks' centres along x: they never overlap.
const TRACK_SPACING: f64 = 400.0;
/// Texture resolution: metres per pixel of the track images.
const METRES_PER_PIXEL: f64 = 0.2;
/// Steering range of the front wheels (rad) for an action of +-1.
pub const MAX_STEER: f64 = 0.5;

/// The camera names of the car, in view order: the paper's TORCS views (its Figure 2).
pub const CAR_CAMERAS: [&str; 4] = ["inside", "behind-far", "behind-near", "behind-30"];

/// One closed track: its centre line sampled every ~0.5 m, in world coordinates.
#[derive(Debug, Clone)]
pub struct Track {
    pub index: usize,
    pub center: Vec<[f64; 2]>,
    /// Unit tangent (driving direction) at each sample.
    pub tangent: Vec<[f64; 2]>,
    /// Arc length from sample 0 to each sample.
    pub arc: Vec<f64>,
    pub length: f64,
    pub width: f64,
    /// The world point the track is drawn around.
    pub origin: [f64; 2],
}

/// Where the car is relative to a track.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackPosition {
    /// Nearest centre-line sample.
    pub index: usize,
    /// Signed distance from the centre line (positive: left of the driving direction).
    pub lateral: f64,
    /// Arc length of the nearest sample.
    pub arc: f64,
}

/// Draws of the generator per track before it gives up (a bug in its ranges).
const MAX_CANDIDATES: usize = 10_000;
/// A bend tighter than this radius (m) is "tight", a part straighter than the other one is
/// "straight".
const TIGHT_RADIUS: f64 = 25.0;
const STRAIGHT_RADIUS: f64 = 150.0;

/// What makes a track hard to drive, measured on its centre line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackStats {
    pub length: f64,
    /// Mean |curvature| (1/m): how much the road turns per metre.
    pub mean_abs_curvature: f64,
    /// The tightest bend's curvature (1/m; its radius is the inverse).
    pub max_abs_curvature: f64,
    /// Share of the length in bends tighter than `TIGHT_RADIUS`.
    pub tight_share: f64,
    /// Share of the length straighter than `STRAIGHT_RADIUS`.
    pub straight_share: f64,
    /// Share of the turning (sum of |curvature|) that turns left.
    pub left_turning: f64,
    /// Bends against the loop's direction (the second half of a chicane or an S-bend).
    pub counter_bends: usize,
    /// Least distance between parts of the road more than three widths apart along it (m).
    pub min_gap: f64,
}

impl TrackStats {
    /// The road never folds over itself: its tightest bend's inner edge keeps a radius of
    /// 3 m, and distinct parts of it stay a width plus 4 m apart (centre to centre).
    pub fn drivable(&self, width: f64) -> bool {
        1.0 / self.max_abs_curvature.max(1e-9) >= width / 2.0 + 3.0 && self.min_gap >= width + 4.0
    }

    /// The hardest of `tracks` in each of the three measures `at_least_as_hard` compares:
    /// the most turning, the most tight bends, the fewest straights (its other fields are
    /// the first track's).
    pub fn hardest(tracks: &[TrackStats]) -> TrackStats {
        let mut h = tracks[0];
        for t in &tracks[1..] {
            h.mean_abs_curvature = h.mean_abs_curvature.max(t.mean_abs_curvature);
            h.tight_share = h.tight_share.max(t.tight_share);
            h.straight_share = h.straight_share.min(t.straight_share);
        }
        h
    }

    /// At least as much turning and as many tight bends as `other`, no more straights.
    pub fn at_least_as_hard(&self, other: &TrackStats) -> bool {
        self.mean_abs_curvature >= other.mean_abs_curvature
            && self.tight_share >= other.tight_share
            && self.straight_share <= other.straight_share
    }
}

impl Track {
    /// Track `index` (0..TRACKS), generated from a fixed seed: a closed polar curve
    /// r(theta) = R0 (1 + sum_k a_k cos(k theta + phi_k)), k = 2..6, which never crosses itself
    /// (r stays positive), resampled to even spacing; odd tracks run clockwise (mirrored),
    /// so both turn directions are trained. Candidates are drawn from the track's seed until
    /// one is drivable (`TrackStats::drivable`); the test track, until it is also at least
    /// as curved as the hardest training track (`TrackStats::at_least_as_hard`).
    pub fn new(index: usize) -> Track {
        let mut rng = StdRng::seed_from_u64(0x7ac0_0000 + index as u64 * 7919);
        let hardest = (index == TEST_TRACK).then(|| {
            let training: Vec<TrackStats> = (0..TRAINING_TRACKS).map(|i| Track::new(i).stats()).collect();
            TrackStats::hardest(&training)
        });
        for _ in 0..MAX_CANDIDATES {
            let t = Track::candidate(index, &mut rng, index == TEST_TRACK);
            let stats = t.stats();
            if stats.drivable(t.width) && hardest.as_ref().is_none_or(|h| stats.at_least_as_hard(h)) {
                return t;
            }
        }
        panic!("no drivable candidate for track {index} in {MAX_CANDIDATES} draws: the generator's ranges are off");
    }

    /// One draw of the generator (`hard`: its amplitudes from the upper half of the range).
    fn candidate(index: usize, rng: &mut StdRng, hard: bool) -> Track {
        let r0: f64 = rng.random_range(35.0..60.0);
        let width: f64 = rng.random_range(8.0..12.0);
        // Harmonics 2-6: ovals, straights, hairpins, S-bends and chicanes (a bend against
        // the loop's direction where r curves inwards).
        let low = if hard { 0.5 } else { 0.0 };
        let terms: Vec<(f64, f64, f64)> = (2..=6)
            .map(|k| {
                let top = 0.36 / (k as f64 - 1.0).powf(0.8);
                (k as f64, rng.random_range(low * top..top), rng.random_range(0.0..std::f64::consts::TAU))
            })
            .collect();
        let origin = [index as f64 * TRACK_SPACING, 0.0];
        let mirror = if index % 2 == 1 { -1.0 } else { 1.0 };
        // Dense polar samples, then even arc-length resampling.
        let dense: Vec<[f64; 2]> = (0..8000)
            .map(|i| {
                let th = i as f64 / 8000.0 * std::f64::consts::TAU;
                let r = r0 * (1.0 + terms.iter().map(|&(k, a, ph)| a * (k * th + ph).cos()).sum::<f64>());
                [origin[0] + r * th.cos(), origin[1] + mirror * r * th.sin()]
            })
            .collect();
        Track::through(index, &dense, width, origin)
    }

    /// The track along the closed polyline `dense`, resampled every ~0.5 m.
    fn through(index: usize, dense: &[[f64; 2]], width: f64, origin: [f64; 2]) -> Track {
        let mut cum = vec![0.0];
        for i in 1..=dense.len() {
            let (a, b) = (dense[i - 1], dense[i % dense.len()]);
            cum.push(cum[i - 1] + ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt());
        }
        let length = *cum.last().expect("samples");
        let n = (length / 0.5).round() as usize;
        let mut center = Vec::with_capacity(n);
        let mut j = 0;
        for i in 0..n {
            let s = i as f64 * length / n as f64;
            while cum[j + 1] < s {
                j += 1;
            }
            let t = (s - cum[j]) / (cum[j + 1] - cum[j]).max(1e-12);
            let (a, b) = (dense[j], dense[(j + 1) % dense.len()]);
            center.push([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]);
        }
        let tangent = (0..n)
            .map(|i| {
                let (a, b) = (center[(i + n - 1) % n], center[(i + 1) % n]);
                let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
                let l = (dx * dx + dy * dy).sqrt().max(1e-12);
                [dx / l, dy / l]
            })
            .collect();
        let arc = (0..n).map(|i| i as f64 * length / n as f64).collect();
        Track { index, center, tangent, arc, length, width, origin }
    }

    /// Signed curvature (1/m, positive turning left) at sample `i`, from the tangent's turn
    /// over +-2 m.
    pub fn curvature(&self, i: usize) -> f64 {
        let n = self.center.len();
        let ds = self.length / n as f64;
        let k = ((2.0 / ds).round() as usize).max(1);
        let (a, b) = (self.tangent[(i + n - k) % n], self.tangent[(i + k) % n]);
        (a[0] * b[1] - a[1] * b[0]).atan2(a[0] * b[0] + a[1] * b[1]) / (2.0 * k as f64 * ds)
    }

    /// The curvature statistics (see `TrackStats`).
    pub fn stats(&self) -> TrackStats {
        let n = self.center.len();
        let kappa: Vec<f64> = (0..n).map(|i| self.curvature(i)).collect();
        let share = |f: &dyn Fn(f64) -> bool| kappa.iter().filter(|&&k| f(k)).count() as f64 / n as f64;
        let left = kappa.iter().filter(|&&k| k > 0.0).map(|k| k.abs()).sum::<f64>();
        let total = kappa.iter().map(|k| k.abs()).sum::<f64>().max(1e-12);
        // Bends against the loop's overall direction, counted where they start (a run of
        // at least 5 m past 1/60 m^-1).
        let loop_sign = kappa.iter().sum::<f64>().signum();
        let against: Vec<bool> = kappa.iter().map(|&k| k * loop_sign < -1.0 / 60.0).collect();
        let run = (5.0 / (self.length / n as f64)).round() as usize;
        let counter_bends =
            (0..n).filter(|&i| !against[(i + n - 1) % n] && (0..run).all(|k| against[(i + k) % n])).count();
        TrackStats {
            length: self.length,
            mean_abs_curvature: total / n as f64,
            max_abs_curvature: kappa.iter().fold(0.0, |m, k| m.max(k.abs())),
            tight_share: share(&|k| k.abs() > 1.0 / TIGHT_RADIUS),
            straight_share: share(&|k| k.abs() < 1.0 / STRAIGHT_RADIUS),
            left_turning: left / total,
            counter_bends,
            min_gap: self.min_gap(),
        }
    }

    /// The least distance between two parts of the centre line more than three road
    /// widths apart along it: the road overlaps itself where this is under its width.
    fn min_gap(&self) -> f64 {
        let n = self.center.len();
        let ds = self.length / n as f64;
        let apart = (3.0 * self.width / ds).ceil() as usize;
        let mut gap = f64::INFINITY;
        for i in (0..n).step_by(2) {
            for j in (i + apart..n).step_by(2) {
                if n - j + i < apart {
                    break;
                }
                let (a, b) = (self.center[i], self.center[j]);
                gap = gap.min(((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt());
            }
        }
        gap
    }

    /// The nearest centre-line sample to `p`, searched around `hint` (the previous step's)
    /// and everywhere when `hint` is None.
    pub fn locate(&self, p: [f64; 2], hint: Option<usize>) -> TrackPosition {
        let n = self.center.len();
        let d2 = |i: usize| (self.center[i][0] - p[0]).powi(2) + (self.center[i][1] - p[1]).powi(2);
        let index = match hint {
            Some(h) => {
                (0..121).map(|k| (h + n + k - 60) % n).min_by(|&a, &b| d2(a).total_cmp(&d2(b))).expect("samples")
            }
            None => (0..n).min_by(|&a, &b| d2(a).total_cmp(&d2(b))).expect("samples"),
        };
        let t = self.tangent[index];
        let (dx, dy) = (p[0] - self.center[index][0], p[1] - self.center[index][1]);
        // Left of the driving direction is positive: the cross product t x (p - c).
        TrackPosition { index, lateral: t[0] * dy - t[1] * dx, arc: self.arc[index] }
    }

    /// The road's rule: the car's centre, `lateral` metres from the centre line, is within
    /// the edges.
    pub fn on_road(&self, lateral: f64) -> bool {
        lateral.abs() <= self.width / 2.0
    }

    /// The other rule: `heading` is within 90 degrees of the driving direction at `index`.
    pub fn faces_forwards(&self, index: usize, heading: [f64; 2]) -> bool {
        let t = self.tangent[index];
        heading[0] * t[0] + heading[1] * t[1] >= 0.0
    }

    /// The point `ahead` metres further along the centre line from sample `index`, moved
    /// `side` half-widths to the left (+1: left edge, -1: right edge).
    pub fn point_ahead(&self, index: usize, ahead: f64, side: f64) -> [f64; 2] {
        let n = self.center.len();
        let k = (index + (ahead / (self.length / n as f64)).round() as usize) % n;
        let (c, t) = (self.center[k], self.tangent[k]);
        let off = side * self.width / 2.0;
        [c[0] - t[1] * off, c[1] + t[0] * off]
    }

    /// The track's image seen from above (grass, grey road, white edge lines, a dashed
    /// centre line) as PNG bytes, and the world rectangle it covers: [x0, y0, x1, y1]. Row 0
    /// is the rectangle's top edge (largest y), column 0 its left edge (smallest x).
    pub fn texture_png(&self) -> (Vec<u8>, [f64; 4]) {
        let margin = self.width + 4.0;
        let (mut x0, mut y0, mut x1, mut y1) = (f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY);
        for c in &self.center {
            x0 = x0.min(c[0] - margin);
            y0 = y0.min(c[1] - margin);
            x1 = x1.max(c[0] + margin);
            y1 = y1.max(c[1] + margin);
        }
        let (w, h) = (((x1 - x0) / METRES_PER_PIXEL).ceil() as usize, ((y1 - y0) / METRES_PER_PIXEL).ceil() as usize);
        let (x1, y1) = (x0 + w as f64 * METRES_PER_PIXEL, y0 + h as f64 * METRES_PER_PIXEL);
        let mut img = vec![0u8; w * h * 3];
        for px in img.chunks_exact_mut(3) {
            px.copy_from_slice(&[70, 110, 60]);
        }
        let stamp = |img: &mut Vec<u8>, p: [f64; 2], radius: f64, colour: [u8; 3]| {
            let (cx, cy) = ((p[0] - x0) / METRES_PER_PIXEL, (y1 - p[1]) / METRES_PER_PIXEL);
            let r = radius / METRES_PER_PIXEL;
            for y in (cy - r).floor().max(0.0) as usize..((cy + r).ceil() as usize).min(h) {
                for x in (cx - r).floor().max(0.0) as usize..((cx + r).ceil() as usize).min(w) {
                    if (x as f64 + 0.5 - cx).powi(2) + (y as f64 + 0.5 - cy).powi(2) <= r * r {
                        img[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&colour);
                    }
                }
            }
        };
        let half = self.width / 2.0;
        for c in &self.center {
            stamp(&mut img, *c, half, [85, 85, 90]);
        }
        for (i, (c, t)) in self.center.iter().zip(&self.tangent).enumerate() {
            for side in [-1.0, 1.0] {
                let off = side * (half - 0.35);
                stamp(&mut img, [c[0] - t[1] * off, c[1] + t[0] * off], 0.18, [235, 235, 235]);
            }
            // Dashes of 3 m every 6 m.
            if (self.arc[i] % 6.0) < 3.0 {
                stamp(&mut img, *c, 0.12, [230, 200, 60]);
            }
        }
        let mut png = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut png, w as u32, h as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.write_header().expect("png header").write_image_data(&img).expect("png data");
        }
        (png, [x0, y0, x1, y1])
    }
}

/// The directions of the range finders (degrees from the car's heading, positive to the
/// right, in TORCS's order: sensor 0 looks 45 degrees to the left): gym_torcs's 19 track
/// sensors, dense ahead, sparse to the sides.
pub const RANGE_FINDER_DEGREES: [f64; 19] =
    [-45.0, -19.0, -12.0, -7.0, -4.0, -2.5, -1.7, -1.0, -0.5, 0.0, 0.5, 1.0, 1.7, 2.5, 4.0, 7.0, 12.0, 19.0, 45.0];
/// The range finders' reach (m): TORCS's 200 m scaled to these tracks, a fifth of the size.
pub const RANGE_FINDER_REACH: f64 = 60.0;

impl Track {
    /// TORCS's track sensors: for each of `RANGE_FINDER_DEGREES`, the distance (m, at most
    /// `RANGE_FINDER_REACH`) from `p` along that direction from `heading` to the first point
    /// off the road; `hint` is the car's nearest centre-line sample. All 0 off the road
    /// (TORCS: -1, and the episode ends there anyway).
    pub fn range_finders(&self, p: [f64; 2], heading: [f64; 2], hint: usize) -> [f64; 19] {
        let on_road = |q: [f64; 2], hint: usize| {
            let pos = self.locate(q, Some(hint));
            (self.on_road(pos.lateral), pos.index)
        };
        let mut out = [0.0; 19];
        if !on_road(p, hint).0 {
            return out;
        }
        for (r, deg) in out.iter_mut().zip(RANGE_FINDER_DEGREES) {
            // TORCS's angles turn clockwise (to the right) from the heading.
            let (sn, cs) = (-deg).to_radians().sin_cos();
            let d = [heading[0] * cs - heading[1] * sn, heading[0] * sn + heading[1] * cs];
            let at = |t: f64| [p[0] + d[0] * t, p[1] + d[1] * t];
            // March 1 m at a time (the nearest sample moves ~2 per metre: the local search
            // keeps up), then halve the last metre four times.
            let (mut inside, mut index) = (0.0, hint);
            let mut outside = None;
            let mut t = 1.0;
            while t <= RANGE_FINDER_REACH {
                match on_road(at(t), index) {
                    (true, i) => (inside, index) = (t, i),
                    (false, _) => {
                        outside = Some(t);
                        break;
                    }
                }
                t += 1.0;
            }
            *r = match outside {
                None => RANGE_FINDER_REACH,
                Some(mut out_t) => {
                    for _ in 0..4 {
                        let mid = (inside + out_t) / 2.0;
                        match on_road(at(mid), index) {
                            (true, _) => inside = mid,
                            (false, _) => out_t = mid,
                        }
                    }
                    (inside + out_t) / 2.0
                }
            };
        }
        out
    }
}

/// The six tracks, generated once per process.
pub fn all_tracks() -> &'static [Track] {
    static TRACKS_ONCE: std::sync::OnceLock<Vec<Track>> = std::sync::OnceLock::new();
    TRACKS_ONCE.get_or_init(|| (0..TRACKS).map(Track::new).collect())
}

/// The tracks' textures (PNG bytes) and the world rectangles they cover, rendered once
/// per process.
pub fn all_textures() -> &'static [(Vec<u8>, [f64; 4])] {
    static TEXTURES: std::sync::OnceLock<Vec<(Vec<u8>, [f64; 4])>> = std::sync::OnceLock::new();
    TEXTURES.get_or_init(|| all_tracks().iter().map(|t| t.texture_png()).collect())
}

/// The track of an episode: the configured one, or one of the training tracks chosen by
/// the reset seed.
pub fn track_of_episode(configured: Option<usize>, reset_seed: u64) -> usize {
    configured.unwrap_or((reset_seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) >> 33) as usize % TRAINING_TRACKS)
}

/// The MJCF of the car on the six tracks (textures named `track<i>.png`, to be supplied
/// through MuJoCo's virtual file system), with a roadside camera on every track for each
/// view that is `irrelevant`.
pub fn mjcf(irrelevant: &[bool; 4], offscreen_size: usize) -> String {
    let tracks = all_tracks();
    let mut x = String::new();
    let off = offscreen_size.max(64);
    writeln!(
        x,
        r#"<mujoco model="car-track">
  <compiler angle="radian"/>
  <option timestep="0.004" integrator="implicitfast"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="{off}" offheight="{off}"/>
    <headlight ambient="0.5 0.5 0.5" diffuse="0.5 0.5 0.5" specular="0 0 0"/>
    <map znear="0.01" zfar="20"/>
  </visual>
  <!-- The clipping planes are relative to the extent: 0.1 m to 200 m, whatever the world's size. -->
  <statistic extent="10" center="0 0 0"/>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.9" rgb2="0.1 0.15 0.25" width="32" height="32"/>"#
    )
    .unwrap();
    for t in tracks {
        writeln!(
            x,
            r#"    <texture name="track{0}" type="2d" file="track{0}.png"/>
    <material name="track{0}" texture="track{0}" texrepeat="1 1" texuniform="false" reflectance="0"/>"#,
            t.index
        )
        .unwrap();
    }
    writeln!(
        x,
        r#"  </asset>
  <worldbody>
    <light directional="true" castshadow="false" pos="0 0 50" dir="0.2 0.3 -1" diffuse="0.4 0.4 0.4"/>
    <geom name="floor" type="plane" size="3000 3000 0.1" rgba="0.27 0.43 0.24 1" condim="3" friction="1 0.005 0.0001"/>"#
    )
    .unwrap();
    for (t, (_, r)) in tracks.iter().zip(all_textures()) {
        // Visual only, its top face a hair above the ground; the wheels touch the plane.
        writeln!(
            x,
            r#"    <geom name="road{}" type="box" pos="{:.3} {:.3} -0.004" size="{:.3} {:.3} 0.005" material="track{}" contype="0" conaffinity="0"/>"#,
            t.index,
            (r[0] + r[2]) / 2.0,
            (r[1] + r[3]) / 2.0,
            (r[2] - r[0]) / 2.0,
            (r[3] - r[1]) / 2.0,
            t.index
        )
        .unwrap();
    }
    // An irrelevant view's camera stands beside the road of every track; the world picks
    // the one of its episode's track (`roadside_camera`).
    for t in tracks {
        for v in (0..4).filter(|&v| irrelevant[v]) {
            x.push_str(&roadside_xml(t, v));
        }
    }
    x.push_str(&car_xml());
    x
}

/// The car (chassis, cabin, its cameras, four wheels) and its actuators, closing the model.
fn car_xml() -> String {
    let cameras: String = (0..4).map(camera_xml).collect();
    let mut x = String::new();
    let wheel = |name: &str, pos: &str, steer: bool| {
        let tyre = format!(
            r#"<body name="tyre_{name}">
          <joint name="spin_{name}" type="hinge" axis="0 1 0" damping="0.3" armature="0.05"/>
          <geom name="wheel_{name}" type="cylinder" size="0.3 0.12" euler="1.5708 0 0" mass="15" friction="1.1 0.01 0.001" rgba="0.1 0.1 0.1 1" contype="4" conaffinity="1"/>
        </body>"#
        );
        if steer {
            format!(
                r#"      <body name="wheel_{name}" pos="{pos}">
        <joint name="steer_{name}" type="hinge" axis="0 0 1" range="-{MAX_STEER} {MAX_STEER}" limited="true" damping="30" armature="0.2"/>
        <inertial pos="0 0 0" mass="2" diaginertia="0.02 0.02 0.02"/>
        {tyre}
      </body>
"#
            )
        } else {
            format!("      <body name=\"wheel_{name}\" pos=\"{pos}\">\n        {tyre}\n      </body>\n")
        }
    };
    // Collision bits: the wheels (4) and the body (2) touch the ground (1), never each other.
    write!(
        x,
        r#"    <body name="torso" pos="0 0 0.46">
      <freejoint name="root"/>
      <geom name="chassis" type="box" size="1.0 0.5 0.14" mass="300" rgba="0.85 0.2 0.2 1" contype="2" conaffinity="1"/>
      <geom name="cabin" type="box" pos="-0.15 0 0.24" size="0.5 0.42 0.11" mass="20" rgba="0.2 0.25 0.35 1" contype="2" conaffinity="1"/>
{cameras}{}{}{}{}    </body>
  </worldbody>
  <actuator>
    <position name="steer_fl" joint="steer_fl" kp="600" ctrlrange="-{MAX_STEER} {MAX_STEER}"/>
    <position name="steer_fr" joint="steer_fr" kp="600" ctrlrange="-{MAX_STEER} {MAX_STEER}"/>
    <motor name="drive_rl" joint="spin_rl" gear="220" ctrlrange="-1 1"/>
    <motor name="drive_rr" joint="spin_rr" gear="220" ctrlrange="-1 1"/>
    <motor name="brake_fl" joint="spin_fl" gear="350" ctrlrange="-1 1"/>
    <motor name="brake_fr" joint="spin_fr" gear="350" ctrlrange="-1 1"/>
    <motor name="brake_rl" joint="spin_rl" gear="350" ctrlrange="-1 1"/>
    <motor name="brake_rr" joint="spin_rr" gear="350" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"#,
        wheel("fl", "0.75 0.62 -0.16", true),
        wheel("fr", "0.75 -0.62 -0.16", true),
        wheel("rl", "-0.75 0.62 -0.16", false),
        wheel("rr", "-0.75 -0.62 -0.16", false),
    )
    .unwrap();
    x
}

/// A camera fixed to the car (it turns with it): position and the point it looks at, in
/// the car's frame (x forward, y left, z up).
fn camera_xml(view: usize) -> String {
    let (pos, at): ([f64; 3], [f64; 3]) = match view {
        0 => ([1.05, 0.0, 0.42], [10.0, 0.0, 0.0]),
        1 => ([-11.0, 0.0, 5.0], [6.0, 0.0, 0.0]),
        2 => ([-6.0, 0.0, 2.4], [4.0, 0.0, 0.0]),
        _ => ([-30.0, 0.0, 9.0], [2.0, 0.0, 0.0]),
    };
    let fovy = if view == 3 { 40.0 } else { 60.0 };
    fixed_camera(CAR_CAMERAS[view], pos, at, fovy)
}

/// The name of the roadside camera that stands in for view `view` on track `track`.
pub fn roadside_camera(track: usize, view: usize) -> String {
    format!("roadside{track}-{view}")
}

/// View `view`'s roadside camera on `track`: 8 m up, 4 m beyond the left edge at
/// (0.3 + 0.18 view) of the lap (never near the start), looking down across the road: it
/// sees ~10 m of it and nothing beyond ~25 m, so the car only while it passes.
fn roadside_xml(track: &Track, view: usize) -> String {
    let n = track.center.len();
    let k = ((0.3 + 0.18 * view as f64) * n as f64) as usize % n;
    let (c, t) = (track.center[k], track.tangent[k]);
    let off = track.width / 2.0 + 4.0;
    let pos = [c[0] - t[1] * off, c[1] + t[0] * off, 8.0];
    format!("    {}", fixed_camera(&roadside_camera(track.index, view), pos, [c[0], c[1], 0.0], 45.0).trim_start())
}

/// A fixed camera at `pos` looking at `at` (in its parent's frame), upright.
fn fixed_camera(name: &str, pos: [f64; 3], at: [f64; 3], fovy: f64) -> String {
    let fwd = [at[0] - pos[0], at[1] - pos[1], at[2] - pos[2]];
    let n = (fwd[0] * fwd[0] + fwd[1] * fwd[1] + fwd[2] * fwd[2]).sqrt();
    let f = [fwd[0] / n, fwd[1] / n, fwd[2] / n];
    // right = f x z, up = right x f.
    let r = [f[1], -f[0], 0.0];
    let rn = (r[0] * r[0] + r[1] * r[1]).sqrt().max(1e-9);
    let r = [r[0] / rn, r[1] / rn, 0.0];
    let u = [r[1] * f[2] - r[2] * f[1], r[2] * f[0] - r[0] * f[2], r[0] * f[1] - r[1] * f[0]];
    format!(
        "      <camera name=\"{name}\" mode=\"fixed\" fovy=\"{fovy}\" pos=\"{:.3} {:.3} {:.3}\" xyaxes=\"{:.5} {:.5} {:.5} {:.5} {:.5} {:.5}\"/>\n",
        pos[0], pos[1], pos[2], r[0], r[1], r[2], u[0], u[1], u[2]
    )
}

/// Car-Track's action dimensions: acceleration, braking and steering, or one pedal axis and
/// steering (`CarPedals::OneAxis`).
pub fn action_dim(pedals: CarPedals) -> usize {
    if pedals == CarPedals::OneAxis { 2 } else { 3 }
}

/// A pedal's position in [0, 1] for its action component `a` (`env.car_pedals`; under
/// `OneAxis` the throttle's is `a` and the brake's `-a`).
fn pedal(pedals: CarPedals, a: f64) -> f64 {
    match pedals {
        CarPedals::Shifted => (a.clamp(-1.0, 1.0) + 1.0) / 2.0,
        CarPedals::Rectified | CarPedals::OneAxis => a.clamp(0.0, 1.0),
    }
}

/// The action component that holds a pedal at `p` in [0, 1]: the inverse of `pedal`.
fn pedal_action(pedals: CarPedals, p: f64) -> f32 {
    let p = p.clamp(0.0, 1.0);
    match pedals {
        CarPedals::Shifted => (2.0 * p - 1.0) as f32,
        CarPedals::Rectified | CarPedals::OneAxis => p as f32,
    }
}

/// The throttle and the brake, each in [0, 1], from an action as `pedals` lays it out.
pub fn pedals_of(action: &[f32], pedals: CarPedals) -> (f64, f64) {
    let a = |i: usize| action[i] as f64;
    match pedals {
        CarPedals::OneAxis => (pedal(pedals, a(0)), pedal(pedals, -a(0))),
        _ => (pedal(pedals, a(0)), pedal(pedals, a(1))),
    }
}

/// The action that presses the throttle at `accel` and the brake at `brake` (each in
/// [0, 1]) and steers at `steer` in [-1, 1]: the inverse of `pedals_of` and the steering.
/// Under `OneAxis` the pedals share an axis, so the brake wins where both are pressed.
pub fn action_of(pedals: CarPedals, accel: f64, brake: f64, steer: f32) -> Vec<f32> {
    match pedals {
        CarPedals::OneAxis if brake > 0.0 => vec![-pedal_action(pedals, brake), steer],
        CarPedals::OneAxis => vec![pedal_action(pedals, accel), steer],
        _ => vec![pedal_action(pedals, accel), pedal_action(pedals, brake), steer],
    }
}

/// The controls of one physics step from the car's action (acceleration, braking,
/// steering, each in [-1, 1], or one pedal axis and steering; the pedals as `pedals` maps
/// them) and its wheels' spin rates (fl, fr, rl, rr; rad/s):
/// [steer_fl, steer_fr, drive_rl, drive_rr, brake_fl, brake_fr, brake_rl, brake_rr].
/// Braking opposes each wheel's spin (a smooth sign, so that a stopped car stays put).
pub fn controls(action: &[f32], spin: [f64; 4], pedals: CarPedals) -> [f64; 8] {
    let (accel, brake) = pedals_of(action, pedals);
    let steer = (action[action_dim(pedals) - 1] as f64).clamp(-1.0, 1.0) * MAX_STEER;
    let b = |w: f64| -brake * (w / 2.0).tanh();
    [steer, steer, accel, accel, b(spin[0]), b(spin[1]), b(spin[2]), b(spin[3])]
}

/// Reward of one frame-skip block (see the module's documentation) from the car's
/// velocity (world xy), its position on the track, and the track.
pub fn reward(velocity: [f64; 2], pos: &TrackPosition, track: &Track) -> f64 {
    let t = track.tangent[pos.index];
    let along = velocity[0] * t[0] + velocity[1] * t[1];
    let across = -velocity[0] * t[1] + velocity[1] * t[0];
    0.1 * (along - across.abs() - along.abs() * pos.lateral.abs() / (track.width / 2.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn six_distinct_closed_tracks() {
        let tracks: Vec<Track> = (0..TRACKS).map(Track::new).collect();
        for t in &tracks {
            // Closed and evenly sampled: the last sample is one spacing from the first.
            let n = t.center.len();
            let (a, b) = (t.center[n - 1], t.center[0]);
            let gap = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
            assert!((gap - t.length / n as f64).abs() < 0.05, "track {}: gap {gap}", t.index);
            assert!((8.0..12.0).contains(&t.width));
        }
        for i in 0..TRACKS {
            for j in i + 1..TRACKS {
                let (a, b) = (&tracks[i], &tracks[j]);
                assert!(
                    (a.length - b.length).abs() > 1.0 || (a.width - b.width).abs() > 0.1,
                    "tracks {i} and {j} alike"
                );
            }
        }
    }

    #[test]
    fn the_tracks_turn_both_ways_and_the_test_track_is_the_hardest() {
        let stats: Vec<TrackStats> = all_tracks().iter().map(|t| t.stats()).collect();
        for (t, s) in all_tracks().iter().zip(&stats) {
            println!("track {}: width {:.1} m, {s:?}", t.index, t.width);
            assert!(s.drivable(t.width), "track {}: {s:?}", t.index);
        }
        let training = &stats[..TRAINING_TRACKS];
        // Both turn directions: loops each way, and bends against each loop's direction.
        assert!(training.iter().any(|s| s.left_turning > 0.6) && training.iter().any(|s| s.left_turning < 0.4));
        assert!(training.iter().all(|s| s.counter_bends >= 1), "a training track without an S-bend");
        assert!(training.iter().any(|s| s.tight_share > 0.05), "no training track with tight bends");
        assert!(stats[TEST_TRACK].at_least_as_hard(&TrackStats::hardest(training)), "{:?}", stats[TEST_TRACK]);
    }

    #[test]
    fn locating_gives_signed_lateral_distance_and_arc() {
        let t = Track::new(2);
        let k = t.center.len() / 3;
        let (c, tg) = (t.center[k], t.tangent[k]);
        // 2 m to the left of the driving direction.
        let p = [c[0] - tg[1] * 2.0, c[1] + tg[0] * 2.0];
        let pos = t.locate(p, None);
        assert!((pos.lateral - 2.0).abs() < 0.1 && (pos.arc - t.arc[k]).abs() < 1.0, "{pos:?}");
        assert_eq!(t.locate(p, Some(k + 10)).index, pos.index, "the local search finds it too");
        // Driving along the track pays, across it or beside the road costs.
        let along = reward([tg[0] * 10.0, tg[1] * 10.0], &t.locate(c, None), &t);
        let across = reward([-tg[1] * 10.0, tg[0] * 10.0], &t.locate(c, None), &t);
        let off = reward([tg[0] * 10.0, tg[1] * 10.0], &pos, &t);
        assert!(along > 0.9 && across < -0.9 && off < along, "{along} {across} {off}");
    }

    #[test]
    fn range_finders_measure_the_road_across_and_ahead() {
        let t = Track::new(2);
        let k = t.center.len() / 5;
        let (c, tg) = (t.center[k], t.tangent[k]);
        // On the centre line, facing along the track: the +-45 degree sensors reach the edges
        // at (w / 2) / sin 45 if the road is straight enough there, the one ahead further.
        let r = t.range_finders(c, tg, k);
        let side = t.width / 2.0 / 45f64.to_radians().sin();
        assert!((r[0] - side).abs() < 0.3 * side && (r[18] - side).abs() < 0.3 * side, "{r:?}");
        assert!(r[9] > 2.0 * side, "{r:?}");
        // Turned across the road to the left: the sensors ahead reach the left edge at ~w / 2.
        let left = [-tg[1], tg[0]];
        let r = t.range_finders(c, left, k);
        assert!((r[9] - t.width / 2.0).abs() < 0.2, "{r:?}");
        // Off the road: nothing.
        assert_eq!(t.range_finders([c[0] - tg[1] * t.width, c[1] + tg[0] * t.width], tg, k), [0.0; 19]);
    }

    #[test]
    fn track_assignment_uses_training_tracks_unless_one_is_configured() {
        let used: std::collections::BTreeSet<usize> = (0..200).map(|s| track_of_episode(None, s)).collect();
        assert_eq!(used, (0..TRAINING_TRACKS).collect());
        assert_eq!(track_of_episode(Some(TEST_TRACK), 7), TEST_TRACK);
    }
}
