//! The multi-view MuJoCo tasks of the paper (Ant-Maze, Hopper-Stairs, Walker-Wall), each
//! seen through four cameras, rendered headless through mujoco-rs (EGL, llvmpipe on CPU).
//!
//! One `MultiViewEnv` owns one MuJoCo instance. An actor renders only its own camera;
//! `adrl render` and the tests render all four. Same seed and same actions give
//! bit-identical states and frames in every process: the lockstep stage relies on it.

pub mod car;
pub mod driver;
pub mod frames;
pub mod keypoints;
pub mod profile;
pub mod scene;

use std::hash::Hasher;

use anyhow::{Context, Result, bail};
use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use rand::{RngExt, SeedableRng, rngs::StdRng};
use rand_distr::StandardNormal;

use crate::profile::{PhaseCost, Stopwatch};
use adrl_config::{Config, EnvConfig, MAX_VIEWS, Observation, Task};
use frames::{FrameStack, add_pixel_noise, downsample_rgb};
pub use scene::{CAMERA_NAMES, Scene, camera_names};

/// The shape of one view's observation at one step, as actors send it and replays store
/// it; stacks of `env.frame_stack` of them feed the networks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum ObsShape {
    /// An RGB frame, side x side x 3 bytes (HWC).
    Pixels { side: usize },
    /// `dim` floats, sent and stored as f32 little endian.
    Vector { dim: usize },
}

impl ObsShape {
    /// Bytes of one view's observation at one step.
    pub fn bytes(&self) -> usize {
        match *self {
            ObsShape::Pixels { side } => side * side * 3,
            ObsShape::Vector { dim } => 4 * dim,
        }
    }
}

/// What the networks of a task need to know about it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TaskShape {
    pub action_dim: usize,
    pub obs: ObsShape,
}

/// The wire and replay layout of vector observations: the protocol's.
pub use adrl_protocol::{bytes_f32, f32_bytes};

/// What one agent step reports: the figures the paper's tables are made of included.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    pub reward: f64,
    /// The robot fell (unhealthy) or reached the goal: no bootstrap past this step.
    pub terminated: bool,
    /// The time limit ended the episode: bootstrap as usual.
    pub truncated: bool,
    /// Simulated seconds since the reset.
    pub time: f64,
    /// Forward distance (metres) since the reset; for Ant-Maze the progress towards the goal.
    pub distance: f64,
}

impl StepOutcome {
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// The linked MuJoCo library's version (`adrl doctor`).
pub fn mujoco_version() -> &'static str {
    mujoco_rs::mujoco_version()
}

pub struct MultiViewEnv {
    cfg: EnvConfig,
    scene: Scene,
    data: MjData<Box<MjModel>>,
    renderer: Option<MjRenderer>,
    /// Cameras this instance renders, with the camera id and the noise variance of each.
    views: Vec<RenderedView>,
    torso: usize,
    /// The points keypoint views project (empty for other observations).
    keypoints: Vec<keypoints::PointSource>,
    /// Car-Track: where the car is on which track.
    car: Option<CarState>,
    action_dim: usize,
    steps: usize,
    start_x: f64,
    start_goal_dist: f64,
    /// Simulated time of the previous observation (keypoint velocities).
    last_obs_time: f64,
    /// What making the views' observations has cost (rendering, or projecting keypoints).
    render_cost: PhaseCost,
}

/// The car's place in its episode.
#[derive(Debug, Clone, Copy)]
struct CarState {
    track: usize,
    pos: car::TrackPosition,
    /// Metres driven along the track since the reset (through laps, backwards negative).
    progress: f64,
}

/// One camera this instance observes through: its stack of observations (frames, or
/// vectors as f32 bytes) and the newest one.
struct RenderedView {
    /// Which of the task's cameras (0 front, 1 left, 2 right, 3 top).
    view: usize,
    camera_id: usize,
    /// Car-Track, irrelevant: a fixed camera beside the episode's track, not on the car.
    roadside: bool,
    noise_var: f64,
    /// This camera's own noise stream, reseeded from the episode seed and the camera at
    /// every reset (`view_noise_seed`): the views of one lockstep world see the same scene
    /// with independent errors, and a camera's errors repeat with its seed in any process.
    noise_rng: StdRng,
    stack: FrameStack,
    last_frame: Vec<u8>,
    /// Keypoint views: the previous step's observed (u, v, visible) of every point.
    last_points: Vec<f32>,
}

/// The seed of camera `view`'s noise stream in the episode reset with `seed` (a SplitMix64
/// finaliser of both, so that nearby seeds and cameras give unrelated streams).
pub fn view_noise_seed(seed: u64, view: usize) -> u64 {
    let mut z = seed ^ 0x05ee_d0f4_015e ^ (view as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The views of the run that are turned away from the robot: the last `irrelevant_views`.
pub fn irrelevant_mask(cfg: &Config) -> [bool; MAX_VIEWS] {
    let mut mask = [false; MAX_VIEWS];
    let n = cfg.run.actors.max(1);
    mask[n.saturating_sub(cfg.env.irrelevant_views)..n].fill(true);
    mask
}

/// Noise variance of each camera: sigma_E^2 everywhere, plus sigma_P^2 on the perturbed one.
pub fn noise_variances(cfg: &Config) -> [f64; MAX_VIEWS] {
    let mut v = [cfg.env.env_noise_var; MAX_VIEWS];
    if let Some(p) = cfg.perturbed_camera() {
        v[p] += cfg.env.perturbed_view_var;
    }
    v
}

impl MultiViewEnv {
    /// Build the task of `cfg` and a renderer for `views` (empty: physics only).
    pub fn new(cfg: &Config, views: &[usize]) -> Result<MultiViewEnv> {
        Self::with_cameras(cfg, views, irrelevant_mask(cfg), noise_variances(cfg))
    }

    pub fn with_cameras(
        cfg: &Config,
        views: &[usize],
        irrelevant: [bool; MAX_VIEWS],
        noise: [f64; MAX_VIEWS],
    ) -> Result<MultiViewEnv> {
        let ecfg = cfg.env.clone();
        let scene = Scene::new(ecfg.task);
        let render_side = ecfg.frame_size * ecfg.render_scale;
        let xml = scene.mjcf(&irrelevant, render_side);
        let rejected = |e| anyhow::anyhow!("MuJoCo rejected the {} model: {e:?}", ecfg.task.name());
        let model = if ecfg.task == Task::CarTrack {
            // The track images come through MuJoCo's virtual file system, with the model.
            let mut vfs = mujoco_rs::wrappers::mj_auxiliary::MjVfs::new();
            let vfs_err = |e| anyhow::anyhow!("MuJoCo's virtual file system: {e:?}");
            vfs.add_from_buffer("car-track.xml", xml.as_bytes()).map_err(vfs_err)?;
            for (i, (png, _)) in car::all_textures().iter().enumerate() {
                vfs.add_from_buffer(format!("track{i}.png"), png).map_err(vfs_err)?;
            }
            MjModel::from_xml_vfs("car-track.xml", &vfs).map_err(rejected)?
        } else {
            MjModel::from_xml_string(&xml).map_err(rejected)?
        };
        let torso = model.body("torso").context("model has no body 'torso'")?.id;
        // The car's three (or, one pedal axis, two) actions drive eight actuators (steering,
        // drive, brakes).
        let action_dim =
            if ecfg.task == Task::CarTrack { car::action_dim(ecfg.car_pedals) } else { model.nu() as usize };
        let mut camera_ids = Vec::new();
        // Car-Track's irrelevant views look through a roadside camera of the episode's track
        // (track 0's until the first reset).
        let roadside = |v: usize| ecfg.task == Task::CarTrack && irrelevant[v];
        for &v in views {
            if v >= MAX_VIEWS {
                bail!("view {v} does not exist: a task has cameras 0..{MAX_VIEWS} (front, left, right, top)");
            }
            let name = if roadside(v) { car::roadside_camera(0, v) } else { scene.camera_names()[v].to_string() };
            camera_ids.push(model.name_to_id(MjtObjBase::mjOBJ_CAMERA, &name).context("camera missing")?);
        }
        let renderer = if views.is_empty() || ecfg.observation != Observation::Pixels {
            None
        } else {
            Some(
                MjRenderer::builder()
                    .width(render_side as u32)
                    .height(render_side as u32)
                    .camera(MjvCamera::new_fixed(camera_ids[0]))
                    .build(&model)
                    .map_err(|e| {
                        anyhow::anyhow!(
                            "cannot start the headless renderer ({e:?}); install Mesa's EGL (launch/setup.sh does: libegl1 libegl-mesa0 libgl1-mesa-dri)"
                        )
                    })?,
            )
        };
        let views = views
            .iter()
            .zip(camera_ids)
            .map(|(&view, camera_id)| RenderedView {
                view,
                camera_id,
                roadside: roadside(view),
                noise_var: noise[view],
                noise_rng: StdRng::seed_from_u64(view_noise_seed(0, view)),
                stack: FrameStack::new(ecfg.frame_stack),
                last_frame: Vec::new(),
                last_points: Vec::new(),
            })
            .collect();
        let keypoints = match ecfg.observation {
            Observation::Keypoints => keypoints::keypoint_sources(&scene, &model),
            _ => Vec::new(),
        };
        let data = MjData::new(Box::new(model));
        Ok(MultiViewEnv {
            cfg: ecfg,
            scene,
            data,
            renderer,
            views,
            torso,
            keypoints,
            car: None,
            action_dim,
            steps: 0,
            start_x: 0.0,
            start_goal_dist: 0.0,
            last_obs_time: 0.0,
            render_cost: PhaseCost::default(),
        })
    }

    pub fn task(&self) -> Task {
        self.cfg.task
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// Action size and observation shape (what the networks are built for).
    pub fn shape(&self) -> TaskShape {
        let obs = match self.cfg.observation {
            Observation::Pixels => ObsShape::Pixels { side: self.cfg.frame_size },
            Observation::Keypoints => ObsShape::Vector { dim: self.keypoint_dim() },
            Observation::State => ObsShape::Vector { dim: self.state_vector().len() },
        };
        TaskShape { action_dim: self.action_dim, obs }
    }

    /// Proprioception: qpos without the root's horizontal position, then qvel clipped to
    /// +-10 (gymnasium's Hopper observation, the same rule for every robot).
    pub fn state_vector(&self) -> Vec<f32> {
        let skip = if matches!(self.cfg.task, Task::AntMaze | Task::CarTrack) { 2 } else { 1 };
        let qpos = self.data.qpos().iter().skip(skip).map(|&q| q as f32);
        let qvel = self.data.qvel().iter().map(|&v| v.clamp(-10.0, 10.0) as f32);
        let mut v: Vec<f32> = qpos.chain(qvel).collect();
        // The car's state is nothing without the road: where it is across it, how it is
        // turned against it, and how the road bends ahead.
        if let Some(c) = &self.car {
            let t = &car::all_tracks()[c.track];
            let tg = t.tangent[c.pos.index];
            let h = self.heading();
            let ahead = t.tangent[(c.pos.index + 40) % t.tangent.len()];
            v.extend([
                (c.pos.lateral / (t.width / 2.0)) as f32,
                (tg[0] * h[1] - tg[1] * h[0]) as f32,
                (tg[0] * h[0] + tg[1] * h[1]) as f32,
                (tg[0] * ahead[1] - tg[1] * ahead[0]) as f32,
            ]);
            // TORCS's track sensors (gym_torcs feeds them to its state policies), in reaches.
            let p = self.torso_pos();
            let ranges = t.range_finders([p[0], p[1]], h, c.pos.index);
            v.extend(ranges.iter().map(|r| (r / car::RANGE_FINDER_REACH) as f32));
        } else if self.cfg.task == Task::CarTrack {
            v.extend([0.0; 4 + car::RANGE_FINDER_DEGREES.len()]);
        }
        if self.cfg.task == Task::CarTrack && self.cfg.car_observe_stall_clock {
            v.push(self.stall_clock() as f32);
        }
        v
    }

    /// Car-Track: the share of `env.car_stall_after_s` still to run, 1 at the start of an
    /// episode and 0 from when the stall rule applies (`env.car_observe_stall_clock`).
    fn stall_clock(&self) -> f64 {
        let grace = self.cfg.car_stall_after_s;
        if grace <= 0.0 { 0.0 } else { ((grace - self.data.time()) / grace).clamp(0.0, 1.0) }
    }

    /// Floats of one keypoint observation: (u, v, visible) per point, then (du/dt, dv/dt)
    /// per point with `env.keypoint_velocity`.
    fn keypoint_dim(&self) -> usize {
        (if self.cfg.keypoint_velocity { 5 } else { 3 }) * self.keypoints.len()
    }

    /// Car-Track: how this world maps actions to pedals (`env.car_pedals`).
    pub fn car_pedals(&self) -> adrl_config::CarPedals {
        self.cfg.car_pedals
    }

    /// Car-Track: where the car is and how fast it goes (None for the other tasks, and
    /// before the first reset).
    pub fn car_pose(&self) -> Option<driver::CarPose> {
        let c = self.car.as_ref()?;
        let (p, h) = (self.torso_pos(), self.heading());
        // A free joint's first three velocities are the body's linear velocity, in world axes.
        let v = self.data.qvel();
        Some(driver::CarPose {
            track: c.track,
            index: c.pos.index,
            lateral: c.pos.lateral,
            xy: [p[0], p[1]],
            heading: h,
            speed: v[0] * h[0] + v[1] * h[1],
        })
    }

    /// The car's heading in the ground plane (the chassis's forward axis), unit length.
    fn heading(&self) -> [f64; 2] {
        let m = self.data.xmat()[self.torso];
        let n = (m[0] * m[0] + m[3] * m[3]).sqrt().max(1e-9);
        [m[0] / n, m[3] / n]
    }

    /// The keypoint view of the `i`-th view's camera (`keypoints`), noise-free.
    pub fn keypoint_view(&self, i: usize) -> Vec<f32> {
        let mut no_noise = StdRng::seed_from_u64(0);
        keypoints::observe(&self.data, self.views[i].camera_id, &self.keypoint_positions(), 0.0, &mut no_noise)
    }

    /// The world position of a keypoint now.
    fn keypoint_position(&self, s: &keypoints::PointSource) -> [f64; 3] {
        let ahead = |metres: f64, side: f64| match &self.car {
            Some(c) => car::all_tracks()[c.track].point_ahead(c.pos.index, metres, side),
            None => [0.0, 0.0],
        };
        keypoints::world_point(&self.data, s, &ahead)
    }

    /// The keypoints' world positions now, in the order of the keypoint vector.
    pub fn keypoint_positions(&self) -> Vec<[f64; 3]> {
        self.keypoints.iter().map(|s| self.keypoint_position(s)).collect()
    }

    /// The keypoints as camera `i` projects them now, for drawing: (u, v, is the robot's)
    /// of the visible ones, whatever this instance observes.
    pub fn keypoint_overlay(&self, i: usize) -> Vec<(f64, f64, bool)> {
        keypoints::keypoint_sources(&self.scene, self.data.model())
            .iter()
            .filter_map(|s| self.project(i, self.keypoint_position(s)).map(|(u, v)| (u, v, s.on_robot())))
            .collect()
    }

    /// How many of the keypoints are the robot's (they come first).
    pub fn robot_keypoints(&self) -> usize {
        self.keypoints.iter().filter(|s| s.on_robot()).count()
    }

    /// Seeded reset: small uniform noise on the joints, as in the gym versions of the robots.
    pub fn reset(&mut self, seed: u64) -> Result<()> {
        self.data.reset();
        let mut rng = StdRng::seed_from_u64(seed);
        let free_quat = if self.cfg.task == Task::AntMaze { 3..7 } else { 0..0 };
        for (i, q) in self.data.qpos_mut().iter_mut().enumerate() {
            if !free_quat.contains(&i) {
                *q += rng.random_range(-0.005..0.005);
            }
        }
        for v in self.data.qvel_mut() {
            if self.cfg.task == Task::Hopper {
                // gymnasium: U(-5e-3, 5e-3) on qvel as on qpos.
                *v += rng.random_range(-0.005..0.005);
            } else {
                let n: f64 = rng.sample(StandardNormal);
                *v += 0.005 * n;
            }
        }
        if self.cfg.task == Task::CarTrack {
            self.place_car(seed, &mut rng);
        }
        self.data.forward();
        self.steps = 0;
        self.start_x = self.torso_pos()[0];
        self.start_goal_dist = self.goal_distance();
        // Each camera's noise has its own stream, apart from the physics' (which never
        // depends on which views render) and from the other cameras'.
        self.last_obs_time = self.data.time();
        for v in &mut self.views {
            v.noise_rng = StdRng::seed_from_u64(view_noise_seed(seed, v.view));
            v.last_points.clear();
        }
        for i in 0..self.views.len() {
            let f = self.render_timed(i)?;
            self.views[i].stack.reset(&f);
            self.views[i].last_frame = f;
        }
        Ok(())
    }

    /// The car at the start of its episode's track: on the centre line at arc 0, facing
    /// along it, with small seeded noise on its place and heading.
    fn place_car(&mut self, seed: u64, rng: &mut StdRng) {
        let track = car::track_of_episode(self.cfg.track, seed);
        let t = &car::all_tracks()[track];
        let (c, tg) = (t.center[0], t.tangent[0]);
        let lateral: f64 = rng.random_range(-0.3..0.3);
        let yaw = tg[1].atan2(tg[0]) + rng.random_range(-0.03..0.03);
        let (x, y) = (c[0] - tg[1] * lateral, c[1] + tg[0] * lateral);
        let q = self.data.qpos_mut();
        q[0] = x;
        q[1] = y;
        q[2] = 0.46;
        q[3..7].copy_from_slice(&[(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]);
        for v in self.data.qvel_mut() {
            *v = 0.0;
        }
        let pos = t.locate([x, y], None);
        self.car = Some(CarState { track, pos, progress: 0.0 });
        let model = self.data.model();
        for v in self.views.iter_mut().filter(|v| v.roadside) {
            v.camera_id = model
                .name_to_id(MjtObjBase::mjOBJ_CAMERA, &car::roadside_camera(track, v.view))
                .expect("a roadside camera per track and irrelevant view");
        }
    }

    /// The wheels' spin rates (fl, fr, rl, rr).
    fn wheel_spins(&self) -> [f64; 4] {
        let m = self.data.model();
        let qvel = self.data.qvel();
        ["spin_fl", "spin_fr", "spin_rl", "spin_rr"].map(|j| {
            let id = m.name_to_id(MjtObjBase::mjOBJ_JOINT, j).expect("the car's wheels");
            qvel[m.jnt_dofadr()[id] as usize]
        })
    }

    /// One agent step: the action held for `action_repeat` x `frame_skip` physics steps.
    pub fn step(&mut self, action: &[f32]) -> Result<StepOutcome> {
        if action.len() != self.action_dim {
            bail!("action has {} dimensions, {} needs {}", action.len(), self.cfg.task.name(), self.action_dim);
        }
        let car = self.cfg.task == Task::CarTrack;
        if !car {
            for (c, &a) in self.data.ctrl_mut().iter_mut().zip(action) {
                *c = (a as f64).clamp(-1.0, 1.0);
            }
        }
        let ctrl_cost: f64 = action.iter().map(|&a| (a as f64).clamp(-1.0, 1.0).powi(2)).sum();
        let mut reward = 0.0;
        let mut terminated = false;
        for _ in 0..self.cfg.action_repeat {
            let before = self.torso_pos();
            let dist_before = self.goal_distance();
            for _ in 0..self.scene.frame_skip {
                if car {
                    // Braking follows the wheels' spin: the controls change every physics step.
                    let ctrl = car::controls(action, self.wheel_spins(), self.cfg.car_pedals);
                    self.data.ctrl_mut().copy_from_slice(&ctrl);
                }
                self.data.step();
            }
            let dt = self.scene.frame_skip as f64 * self.data.model_opt().timestep;
            let (r, healthy, goal) = self.block_reward(before, dist_before, dt, ctrl_cost);
            reward += r;
            if !healthy || goal {
                terminated = true;
                break;
            }
        }
        self.steps += 1;
        let truncated = !terminated && self.steps >= self.cfg.max_episode_steps;
        for i in 0..self.views.len() {
            let f = self.render_timed(i)?;
            self.views[i].stack.push(&f);
            self.views[i].last_frame = f;
        }
        self.last_obs_time = self.data.time();
        Ok(StepOutcome { reward, terminated, truncated, time: self.data.time(), distance: self.distance() })
    }

    /// Reward of one frame-skip block, whether the robot is healthy, whether it reached the goal.
    fn block_reward(&mut self, before: [f64; 3], dist_before: f64, dt: f64, ctrl_cost: f64) -> (f64, bool, bool) {
        if let Some(c) = self.car {
            // Car-Track: Lillicrap et al.'s reward (car::reward); off the road, facing
            // backwards or stalled ends the episode (gym_torcs's rules).
            let t = &car::all_tracks()[c.track];
            let p = self.torso_pos();
            let pos = t.locate([p[0], p[1]], Some(c.pos.index));
            let mut delta = pos.arc - c.pos.arc;
            if delta < -t.length / 2.0 {
                delta += t.length;
            } else if delta > t.length / 2.0 {
                delta -= t.length;
            }
            let v = [(p[0] - before[0]) / dt, (p[1] - before[1]) / dt];
            let tg = t.tangent[pos.index];
            let on_road = t.on_road(pos.lateral);
            let forwards = t.faces_forwards(pos.index, self.heading());
            // gym_torcs: leaving the road costs the block's reward, and past the first
            // seconds a car slower than a walk along the track is stalled.
            let r = if on_road { car::reward(v, &pos, t) } else { self.cfg.car_off_track_reward };
            let along_kmh = 3.6 * (v[0] * tg[0] + v[1] * tg[1]);
            let stalled = self.data.time() > self.cfg.car_stall_after_s && along_kmh < self.cfg.car_min_progress_kmh;
            self.car = Some(CarState { track: c.track, pos, progress: c.progress + delta });
            let _ = ctrl_cost;
            return (r, on_road && forwards && !stalled, false);
        }
        let p = self.torso_pos();
        let vx = (p[0] - before[0]) / dt;
        let qpos = self.data.qpos();
        match self.cfg.task {
            Task::HopperStairs => {
                // Forward velocity, torso height above the stair under it, alive bonus.
                let height = p[2] - self.scene.terrain_height(p[0], p[1]);
                let angle = qpos[2];
                let healthy = height > 0.7 && angle.abs() < 0.5 && qpos.iter().all(|q| q.is_finite());
                let r = vx + 1.0 + 0.5 * (height - 1.2).clamp(-0.5, 0.3) - 1e-3 * ctrl_cost;
                (r, healthy, false)
            }
            Task::Hopper => {
                // gymnasium Hopper-v4/v5: healthy while z > 0.7, |angle| < 0.2 and every
                // element of (qpos[2:], qvel) within +-100; reward 1 + x velocity - 1e-3 |a|^2.
                let (z, angle) = (qpos[1], qpos[2]);
                let bounded = qpos[2..].iter().chain(self.data.qvel()).all(|v| v.is_finite() && v.abs() < 100.0);
                let healthy = z > 0.7 && angle.abs() < 0.2 && bounded;
                (1.0 + vx - 1e-3 * ctrl_cost, healthy, false)
            }
            Task::WalkerWall => {
                let height = p[2] - self.scene.terrain_height(p[0], p[1]);
                let angle = qpos[2];
                let healthy = height > 0.8 && height < 2.0 && angle.abs() < 1.0 && qpos.iter().all(|q| q.is_finite());
                (vx + 1.0 - 1e-3 * ctrl_cost, healthy, false)
            }
            Task::CarTrack => unreachable!("the car's reward is above"),
            Task::AntMaze => {
                // Progress towards the goal, forward velocity, distance from the walls.
                let dist = self.goal_distance();
                let progress = (dist_before - dist) / dt;
                let wall = self.scene.wall_distance(p[0], p[1]);
                let wall_penalty = ((0.6 - wall) / 0.6).max(0.0);
                let healthy = p[2] >= 0.2 && p[2] <= 1.0 && qpos.iter().all(|q| q.is_finite());
                let goal = dist < 0.5;
                let r = progress + 0.5 * vx + 0.5 - wall_penalty - 5e-4 * ctrl_cost + if goal { 10.0 } else { 0.0 };
                (r, healthy, goal)
            }
        }
    }

    pub fn torso_pos(&self) -> [f64; 3] {
        self.data.xpos()[self.torso]
    }

    fn goal_distance(&self) -> f64 {
        match self.scene.goal {
            Some(g) => {
                let p = self.torso_pos();
                ((p[0] - g[0]).powi(2) + (p[1] - g[1]).powi(2)).sqrt()
            }
            None => 0.0,
        }
    }

    fn distance(&self) -> f64 {
        if let Some(c) = &self.car {
            return c.progress;
        }
        match self.scene.goal {
            Some(_) => self.start_goal_dist - self.goal_distance(),
            None => self.torso_pos()[0] - self.start_x,
        }
    }

    /// What making the views' observations has cost so far (inside `reset` and `step`).
    pub fn render_cost(&self) -> PhaseCost {
        self.render_cost
    }

    fn render_timed(&mut self, i: usize) -> Result<Vec<u8>> {
        let s = Stopwatch::start();
        let f = self.render_index(i);
        self.render_cost.add_since(&s);
        f
    }

    fn render_index(&mut self, i: usize) -> Result<Vec<u8>> {
        match self.cfg.observation {
            // sigma^2 of the view on the visible points' coordinates.
            Observation::Keypoints => {
                let points = self.keypoint_positions();
                let dt = self.data.time() - self.last_obs_time;
                let velocity = self.cfg.keypoint_velocity;
                let v = &mut self.views[i];
                let k = keypoints::observe(&self.data, v.camera_id, &points, v.noise_var, &mut v.noise_rng);
                let mut out = k.clone();
                if velocity {
                    out.extend(keypoints::image_velocities(&k, &v.last_points, dt));
                }
                v.last_points = k;
                return Ok(f32_bytes(&out));
            }
            // sigma^2 of the view on every value.
            Observation::State => {
                let mut s = self.state_vector();
                let v = &mut self.views[i];
                let sd = v.noise_var.sqrt() as f32;
                if sd > 0.0 {
                    for x in s.iter_mut() {
                        *x += sd * v.noise_rng.sample::<f32, _>(StandardNormal);
                    }
                }
                return Ok(f32_bytes(&s));
            }
            Observation::Pixels => {}
        }
        let renderer = self.renderer.as_mut().expect("pixel views imply a renderer");
        let v = &mut self.views[i];
        renderer.set_camera(MjvCamera::new_fixed(v.camera_id));
        renderer.sync_data(&mut self.data).map_err(|e| anyhow::anyhow!("render (scene update) failed: {e:?}"))?;
        renderer.render().map_err(|e| anyhow::anyhow!("render failed: {e:?}"))?;
        let rgb = renderer.rgb_flat().context("renderer has no RGB buffer")?;
        let mut f = downsample_rgb(rgb, self.cfg.frame_size, self.cfg.render_scale);
        add_pixel_noise(&mut f, v.noise_var, &mut v.noise_rng);
        Ok(f)
    }

    /// The newest observation of the `i`-th view as actors send it: a frame (HWC u8, noise
    /// applied), or a vector as f32 bytes.
    pub fn frame(&self, i: usize) -> &[u8] {
        &self.views[i].last_frame
    }

    /// The stack of the `i`-th view as the networks take it: CHW floats in [0,1] for
    /// pixels, the stacked vectors (oldest first) otherwise.
    pub fn observation(&self, i: usize) -> Vec<f32> {
        match self.cfg.observation {
            Observation::Pixels => self.views[i].stack.to_chw(self.cfg.frame_size),
            _ => bytes_f32(&self.views[i].stack.bytes()),
        }
    }

    /// Hash of the physical state (time, qpos, qvel): equal across lockstep instances.
    pub fn state_hash(&self) -> u64 {
        let mut h = std::collections::hash_map::DefaultHasher::new();
        h.write_u64(self.data.time().to_bits());
        for x in self.data.qpos().iter().chain(self.data.qvel()) {
            h.write_u64(x.to_bits());
        }
        h.finish()
    }

    /// Make every robot geom transparent (tests: what a camera sees without the robot).
    pub fn hide_robot(&mut self) {
        self.hide_robot_except(None);
    }

    /// Make every robot geom but `keep` transparent.
    pub fn hide_robot_except(&mut self, keep: Option<usize>) {
        // SAFETY: only colours change; the layout the renderer and data rely on stays.
        let model = unsafe { self.data.model_mut() };
        let floor_and_scene = model.body_geomnum()[0] as usize;
        for (g, rgba) in model.geom_rgba_mut().iter_mut().enumerate().skip(floor_and_scene) {
            if Some(g) != keep {
                rgba[3] = 0.0;
            }
        }
    }

    /// Where the `i`-th view's camera projects a world point (`keypoints::project`).
    pub fn project(&self, i: usize, p: [f64; 3]) -> Option<(f64, f64)> {
        keypoints::project(&self.data, self.views[i].camera_id, p)
    }

    /// The centre of geom `g` now, and the robot's geoms (ids).
    pub fn geom_center(&self, g: usize) -> [f64; 3] {
        self.data.geom_xpos()[g]
    }

    pub fn robot_geoms(&self) -> std::ops::Range<usize> {
        self.data.model().body_geomnum()[0] as usize..self.data.model().ngeom() as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(task: Task) -> Config {
        let mut c = Config::default();
        c.env.task = task;
        c.env.frame_size = 32;
        c.env.max_episode_steps = 50;
        c
    }

    #[test]
    fn every_task_builds_with_the_papers_action_dims() {
        for (task, dim) in [(Task::AntMaze, 8), (Task::HopperStairs, 3), (Task::WalkerWall, 6), (Task::CarTrack, 3)] {
            let env = MultiViewEnv::new(&cfg(task), &[]).unwrap();
            assert_eq!(env.action_dim(), dim, "{task:?}");
        }
    }

    #[test]
    fn same_seed_and_actions_give_identical_states_other_seed_differs() {
        let run = |seed| {
            let mut env = MultiViewEnv::new(&cfg(Task::WalkerWall), &[]).unwrap();
            env.reset(seed).unwrap();
            for k in 0..20 {
                env.step(&[0.3 * (k as f32).sin(); 6]).unwrap();
            }
            env.state_hash()
        };
        assert_eq!(run(5), run(5));
        assert_ne!(run(5), run(6));
    }

    #[test]
    fn a_fallen_robot_terminates_and_time_limit_truncates() {
        for task in [Task::HopperStairs, Task::WalkerWall] {
            let mut env = MultiViewEnv::new(&cfg(task), &[]).unwrap();
            env.reset(1).unwrap();
            // Knock the torso over: a large pitch is unhealthy at once.
            env.data.qpos_mut()[2] = 1.4;
            env.data.forward();
            let out = env.step(&vec![0.0; env.action_dim()]).unwrap();
            assert!(out.terminated && !out.truncated, "{task:?}: {out:?}");
        }
        let mut c = cfg(Task::AntMaze);
        c.env.max_episode_steps = 3;
        let mut env = MultiViewEnv::new(&c, &[]).unwrap();
        env.reset(1).unwrap();
        let outs: Vec<_> = (0..3).map(|_| env.step(&[0.0; 8]).unwrap()).collect();
        assert!(!outs[1].done() && outs[2].truncated && !outs[2].terminated, "{outs:?}");
    }

    #[test]
    fn moving_forward_increases_distance_and_reward() {
        let mut env = MultiViewEnv::new(&cfg(Task::HopperStairs), &[]).unwrap();
        env.reset(1).unwrap();
        let still = env.step(&[0.0; 3]).unwrap();
        env.reset(1).unwrap();
        // Scripted state: the same pose, pushed forward along x.
        env.data.qvel_mut()[0] = 2.0;
        let pushed = env.step(&[0.0; 3]).unwrap();
        assert!(pushed.distance > still.distance + 0.05, "{pushed:?} vs {still:?}");
        assert!(pushed.reward > still.reward + 0.5, "{pushed:?} vs {still:?}");
        assert!(pushed.time > 0.0 && (pushed.time - still.time).abs() < 1e-12);
    }

    #[test]
    fn the_standard_hopper_has_gyms_observation_health_rules_and_reward() {
        let mut c = cfg(Task::Hopper);
        c.env.observation = Observation::State;
        c.env.frame_stack = 1;
        c.env.action_repeat = 1;
        c.env.max_episode_steps = 1000;
        let mut env = MultiViewEnv::new(&c, &[0]).unwrap();
        assert_eq!(env.shape(), TaskShape { action_dim: 3, obs: ObsShape::Vector { dim: 11 } });
        env.reset(1).unwrap();
        // qpos[1:] (z with rootz's ref: the torso height, then the angle and three joints)
        // and qvel (6), clipped to +-10; reset noise within +-5e-3.
        let obs = env.observation(0);
        assert_eq!(obs.len(), 11);
        assert!((obs[0] - 1.25).abs() <= 0.0051, "z = {}", obs[0]);
        assert!(obs[1..].iter().all(|x| x.abs() <= 0.0051), "{obs:?}");
        // Standing still at first: reward ~ 1 (healthy) + x velocity - ctrl cost.
        let out = env.step(&[0.0; 3]).unwrap();
        assert!((out.reward - 1.0).abs() < 0.1 && !out.done(), "{out:?}");
        assert!((out.time - 0.008).abs() < 1e-9, "frame skip 4 of 0.002 s");
        // |angle| >= 0.2 is unhealthy (the stairs task allows 0.5).
        env.reset(1).unwrap();
        env.data.qpos_mut()[2] = 0.25;
        env.data.forward();
        assert!(env.step(&[0.0; 3]).unwrap().terminated);
        // An episode of doing nothing falls within the time limit: it terminates.
        env.reset(2).unwrap();
        let mut steps = 0;
        while !env.step(&[0.0; 3]).unwrap().done() {
            steps += 1;
        }
        assert!(steps < 1000, "a passive hopper should fall");
    }

    fn drive(env: &mut MultiViewEnv, action: [f32; 3], steps: usize) -> (f64, StepOutcome) {
        let mut ret = 0.0;
        let mut last = None;
        for _ in 0..steps {
            let out = env.step(&action).unwrap();
            ret += out.reward;
            let done = out.done();
            last = Some(out);
            if done {
                break;
            }
        }
        (ret, last.expect("a step"))
    }

    #[test]
    fn the_car_earns_by_driving_along_the_track_and_ends_off_the_road_or_facing_backwards() {
        let mut c = cfg(Task::CarTrack);
        c.env.max_episode_steps = 1000;
        c.env.track = Some(1);
        let mut env = MultiViewEnv::new(&c, &[]).unwrap();
        // Along the track (full throttle, a little steering into the curve: the tracks turn
        // left), standing still (full brake), and across the road.
        env.reset(1).unwrap();
        let (along, out) = drive(&mut env, [1.0, -1.0, 0.15], 25);
        assert!(out.distance > 5.0 && !out.done(), "{out:?}");
        env.reset(1).unwrap();
        let (still, out) = drive(&mut env, [-1.0, 1.0, 0.0], 25);
        assert!(out.distance.abs() < 0.2 && !out.done(), "{out:?}");
        env.reset(1).unwrap();
        let yaw = env.data.qpos()[6].atan2(env.data.qpos()[3]) * 2.0 + std::f64::consts::FRAC_PI_2;
        env.data.qpos_mut()[3..7].copy_from_slice(&[(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]);
        env.data.forward();
        let (across, out) = drive(&mut env, [1.0, -1.0, 0.0], 60);
        assert!(out.terminated, "driving across the road must leave it: {out:?}");
        println!("along {along:.2} | still {still:.2} | across {across:.2}");
        assert!(along > still + 1.0 && along > across + 1.0, "along {along} still {still} across {across}");
        // Facing backwards ends the episode at once.
        env.reset(2).unwrap();
        let yaw = env.data.qpos()[6].atan2(env.data.qpos()[3]) * 2.0 + std::f64::consts::PI;
        env.data.qpos_mut()[3..7].copy_from_slice(&[(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]);
        env.data.forward();
        assert!(env.step(&[-1.0, -1.0, 0.0]).unwrap().terminated);
        // Far off the road ends it too, and that block earns gym_torcs's penalty.
        env.reset(3).unwrap();
        env.data.qpos_mut()[0] += 30.0;
        env.data.forward();
        let off = env.step(&[-1.0, -1.0, 0.0]).unwrap();
        assert!(off.terminated && off.reward == c.env.car_off_track_reward, "{off:?}");
    }

    #[test]
    fn a_stopped_car_is_stalled_once_the_first_seconds_are_over() {
        let mut c = cfg(Task::CarTrack);
        c.env.max_episode_steps = 1000;
        c.env.track = Some(2);
        let mut env = MultiViewEnv::new(&c, &[]).unwrap();
        env.reset(1).unwrap();
        // Full brake: it stands on the road, alive until env.car_stall_after_s has passed.
        let (_, out) = drive(&mut env, [-1.0, 1.0, 0.0], 1000);
        assert!(out.terminated, "{out:?}");
        let block = c.env.action_repeat as f64 * 5.0 * 0.004;
        assert!((out.time - c.env.car_stall_after_s).abs() <= block + 1e-9, "stalled at {} s", out.time);
        // Without a grace period a standing car is stalled at its first block.
        c.env.car_stall_after_s = 0.0;
        let mut env = MultiViewEnv::new(&c, &[]).unwrap();
        env.reset(1).unwrap();
        let first = env.step(&[-1.0, 1.0, 0.0]).unwrap();
        assert!(first.terminated, "standing still past a stall time of 0 s: {first:?}");
    }

    #[test]
    fn the_stall_clock_is_one_more_state_float_running_from_one_to_zero() {
        let mut c = cfg(Task::CarTrack);
        c.env.observation = Observation::State;
        c.env.max_episode_steps = 1000;
        c.env.track = Some(2);
        let plain = MultiViewEnv::new(&c, &[]).unwrap().state_vector().len();
        c.env.car_observe_stall_clock = true;
        let mut env = MultiViewEnv::new(&c, &[]).unwrap();
        assert_eq!(env.state_vector().len(), plain + 1, "the layout before a reset");
        env.reset(1).unwrap();
        let clock = |env: &MultiViewEnv| *env.state_vector().last().unwrap();
        assert_eq!(clock(&env), 1.0);
        let (_, out) = drive(&mut env, [1.0, -1.0, 0.0], 10);
        let expected = 1.0 - out.time / c.env.car_stall_after_s;
        assert!((clock(&env) as f64 - expected).abs() < 1e-6, "{} after {} s", clock(&env), out.time);
        // Full brake until the stall rule ends the episode: the clock reads 0 by then.
        let (_, out) = drive(&mut env, [-1.0, 1.0, 0.0], 1000);
        assert!(out.terminated && clock(&env) == 0.0, "{out:?}, clock {}", clock(&env));
    }

    #[test]
    fn terrain_matches_the_stairs() {
        let s = Scene::new(Task::HopperStairs);
        assert_eq!(s.terrain_height(0.0, 0.0), 0.0);
        assert!((s.terrain_height(4.5, 0.0) - 0.3).abs() < 1e-9);
        assert!((s.terrain_height(6.5, 0.0) - 0.1).abs() < 1e-9);
        let a = Scene::new(Task::AntMaze);
        assert_eq!(a.obstacles.len(), 5);
        assert!(a.wall_distance(3.0, -1.0) == 0.0 && a.wall_distance(0.0, 0.0) > 1.0);
    }
}

#[cfg(test)]
mod render_tests {
    use super::*;

    fn cfg(task: Task) -> Config {
        let mut c = Config::default();
        c.env.task = task;
        c.env.frame_size = 48;
        c
    }

    fn mean_abs_diff(a: &[u8], b: &[u8]) -> f64 {
        a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).abs()).sum::<f64>() / a.len() as f64
    }

    #[test]
    fn four_cameras_give_four_distinct_images_for_every_task() {
        for task in Task::ALL {
            let mut env = MultiViewEnv::new(&cfg(task), &[0, 1, 2, 3]).unwrap();
            env.reset(3).unwrap();
            let mut diffs = Vec::new();
            for i in 0..4 {
                for j in i + 1..4 {
                    let d = mean_abs_diff(env.frame(i), env.frame(j));
                    assert!(d > 2.0, "{task:?}: cameras {i} and {j} look alike (mean |diff| {d:.2})");
                    diffs.push(d);
                }
            }
            println!("{task:?}: mean pairwise |diff| {:.1}", diffs.iter().sum::<f64>() / diffs.len() as f64);
        }
    }

    #[test]
    fn the_robot_is_visible_to_relevant_cameras_and_not_to_an_irrelevant_one() {
        for task in Task::ALL {
            let mut c = cfg(task);
            c.run.actors = 4;
            c.env.irrelevant_views = 1; // camera 3 (top) turned away
            let render = |hide: bool| {
                let mut env = MultiViewEnv::new(&c, &[0, 1, 3]).unwrap();
                if hide {
                    env.hide_robot();
                }
                env.reset(3).unwrap();
                (env.frame(0).to_vec(), env.frame(1).to_vec(), env.frame(2).to_vec())
            };
            let (front, left, away) = render(false);
            let (front_hidden, left_hidden, away_hidden) = render(true);
            let front_sees = mean_abs_diff(&front, &front_hidden) > 0.5;
            if task == Task::CarTrack {
                // Like TORCS's inside-car view, the inside camera does not show the car.
                assert!(!front_sees, "the inside camera shows the car");
            } else {
                assert!(front_sees, "{task:?}: front camera does not see the robot");
            }
            assert!(mean_abs_diff(&left, &left_hidden) > 0.5, "{task:?}: camera 1 does not see the robot");
            assert_eq!(away, away_hidden, "{task:?}: the irrelevant camera sees the robot");
        }
    }

    #[test]
    fn keypoint_projections_land_on_the_pixels_mujoco_renders() {
        // Each robot geom alone on an empty robot: the centroid of the pixels it changes
        // must sit where its centre projects, in every camera (84x84; within 1.5 pixels:
        // a capsule's silhouette centroid is its centre's projection up to perspective).
        let side = 84;
        let mut c = cfg(Task::HopperStairs);
        c.env.frame_size = side;
        let probe = MultiViewEnv::new(&c, &[]).unwrap();
        let mut checked = 0;
        for g in probe.robot_geoms() {
            let mut only = MultiViewEnv::new(&c, &[0, 1, 2, 3]).unwrap();
            only.hide_robot_except(Some(g));
            only.reset(4).unwrap();
            let mut none = MultiViewEnv::new(&c, &[0, 1, 2, 3]).unwrap();
            none.hide_robot();
            none.reset(4).unwrap();
            for view in 0..4 {
                let (a, b) = (only.frame(view), none.frame(view));
                let (mut sx, mut sy, mut n) = (0.0, 0.0, 0.0);
                for y in 0..side {
                    for x in 0..side {
                        let k = (y * side + x) * 3;
                        if (0..3).any(|ch| a[k + ch] != b[k + ch]) {
                            sx += x as f64 + 0.5;
                            sy += y as f64 + 0.5;
                            n += 1.0;
                        }
                    }
                }
                let Some((u, v)) = only.project(view, only.geom_center(g)) else { continue };
                if n < 4.0 {
                    continue; // too small (or hidden behind the frame's edge) to measure
                }
                let (cx, cy) = (sx / n, sy / n);
                let err = ((cx - u * side as f64).powi(2) + (cy - v * side as f64).powi(2)).sqrt();
                assert!(
                    err < 1.5,
                    "geom {g} camera {view}: rendered at ({cx:.1}, {cy:.1}), projected at ({:.1}, {:.1})",
                    u * side as f64,
                    v * side as f64
                );
                checked += 1;
            }
        }
        assert!(checked >= 12, "only {checked} geom/camera pairs measured");
    }

    #[test]
    fn keypoint_views_differ_by_camera_and_an_irrelevant_camera_sees_nothing() {
        for task in Task::PAPER {
            let mut c = cfg(task);
            c.run.actors = 4;
            c.env.observation = Observation::Keypoints;
            c.env.irrelevant_views = 1; // the top camera turned away
            let mut env = MultiViewEnv::new(&c, &[0, 1, 2, 3]).unwrap();
            env.reset(3).unwrap();
            let views: Vec<Vec<f32>> = (0..4).map(|i| env.keypoint_view(i)).collect();
            let n = env.robot_keypoints();
            assert!(n >= 8, "{task:?}: {n} robot points");
            for (i, v) in views.iter().enumerate().take(3) {
                let robot_visible = (0..n).filter(|k| v[3 * k + 2] == 1.0).count();
                // The inside camera sits on the car's nose: the car is behind it.
                let want = if task == Task::CarTrack && i == 0 { 0 } else { n };
                assert_eq!(robot_visible, want, "{task:?}: camera {i} sees {robot_visible} of {n} robot points");
                assert!(v.chunks(3).all(|p| p[2] == 1.0 || (p[0], p[1]) == (0.0, 0.0)), "invisible points are zeros");
            }
            let seen: Vec<usize> =
                views[3].chunks(3).enumerate().filter(|(_, p)| p[2] == 1.0).map(|(k, _)| k).collect();
            assert!(
                views[3].iter().all(|&x| x == 0.0),
                "{task:?}: the irrelevant camera sees points {seen:?} of {}",
                views[3].len() / 3
            );
            for i in 0..3 {
                for j in i + 1..3 {
                    let d: f32 = views[i].iter().zip(&views[j]).map(|(a, b)| (a - b).abs()).sum();
                    assert!(d > 0.1, "{task:?}: cameras {i} and {j} see the same keypoints");
                }
            }
        }
    }

    #[test]
    fn keypoint_noise_moves_only_visible_coordinates() {
        let mut c = cfg(Task::HopperStairs);
        c.env.observation = Observation::Keypoints;
        c.env.env_noise_var = 0.01;
        let mut env = MultiViewEnv::new(&c, &[0]).unwrap();
        env.reset(5).unwrap();
        let clean = env.keypoint_view(0);
        let noisy = bytes_f32(env.frame(0));
        let mut diffs = Vec::new();
        for (p, q) in clean.chunks(3).zip(noisy.chunks(3)) {
            assert_eq!(p[2], q[2], "visibility is never noisy");
            if p[2] == 0.0 {
                assert_eq!((q[0], q[1]), (0.0, 0.0));
            } else {
                diffs.extend([(q[0] - p[0]) as f64, (q[1] - p[1]) as f64]);
            }
        }
        let var = diffs.iter().map(|d| d * d).sum::<f64>() / diffs.len() as f64;
        assert!(diffs.len() >= 20 && (var - 0.01).abs() < 0.006, "variance {var} over {} coordinates", diffs.len());
    }

    /// The noise of view `i` of `env` now: observed minus clean, over the visible coordinates
    /// (point index, coordinate) -> error.
    fn keypoint_noise(env: &MultiViewEnv, i: usize) -> Vec<((usize, usize), f64)> {
        let (clean, noisy) = (env.keypoint_view(i), bytes_f32(env.frame(i)));
        let mut out = Vec::new();
        for (k, (p, q)) in clean.chunks(3).zip(noisy.chunks(3)).enumerate() {
            if p[2] == 1.0 {
                out.extend([((k, 0), (q[0] - p[0]) as f64), ((k, 1), (q[1] - p[1]) as f64)]);
            }
        }
        out
    }

    #[test]
    fn every_view_draws_its_own_noise_and_a_view_repeats_its_own_with_the_seed() {
        let mut c = cfg(Task::HopperStairs);
        c.run.actors = 4;
        c.env.observation = Observation::Keypoints;
        c.env.env_noise_var = 0.01;
        // As the system runs a lockstep episode: one instance per camera (the actors), all
        // reset with one seed and stepped with the same actions; and one instance with all
        // four cameras (an evaluation world).
        let mut actors: Vec<MultiViewEnv> = (0..4).map(|v| MultiViewEnv::new(&c, &[v]).unwrap()).collect();
        let mut all = MultiViewEnv::new(&c, &[0, 1, 2, 3]).unwrap();
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for env in actors.iter_mut().chain([&mut all]) {
            env.reset(9).unwrap();
        }
        for k in 0..40 {
            let (front, left) = (keypoint_noise(&actors[0], 0), keypoint_noise(&actors[1], 0));
            for (at, e) in &front {
                if let Some((_, f)) = left.iter().find(|(b, _)| b == at) {
                    x.push(*e);
                    y.push(*f);
                }
            }
            for (v, actor) in actors.iter().enumerate() {
                assert_eq!(actor.frame(0), all.frame(v), "camera {v} at step {k}: its noise depends on the process");
            }
            let a = [0.3 * (k as f32 * 0.7).sin(), -0.2, 0.1];
            for env in actors.iter_mut().chain([&mut all]) {
                env.step(&a).unwrap();
            }
        }
        let n = x.len() as f64;
        let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
        let cov: f64 = x.iter().zip(&y).map(|(a, b)| (a - mx) * (b - my)).sum::<f64>() / n;
        let sd = |v: &[f64], m: f64| (v.iter().map(|a| (a - m).powi(2)).sum::<f64>() / n).sqrt();
        let corr = cov / (sd(&x, mx) * sd(&y, my));
        assert!(n >= 500.0 && corr.abs() < 0.12, "front and left noise correlate: r = {corr:.3} over {n} pairs");
        // The same camera with the same seed draws the same noise; another seed other noise.
        let mut again = MultiViewEnv::new(&c, &[0]).unwrap();
        again.reset(9).unwrap();
        let mut other = MultiViewEnv::new(&c, &[0]).unwrap();
        other.reset(10).unwrap();
        actors[0].reset(9).unwrap();
        assert_eq!(again.frame(0), actors[0].frame(0));
        assert_ne!(keypoint_noise(&other, 0), keypoint_noise(&again, 0));
    }

    #[test]
    fn keypoint_velocities_follow_the_points_and_vanish_where_a_point_is_not_seen_twice() {
        let mut c = cfg(Task::HopperStairs);
        c.env.observation = Observation::Keypoints;
        c.env.keypoint_velocity = true;
        let mut env = MultiViewEnv::new(&c, &[0]).unwrap();
        let points = env.keypoints.len();
        assert_eq!(env.shape().obs, ObsShape::Vector { dim: 5 * points });
        env.reset(3).unwrap();
        let first = bytes_f32(env.frame(0));
        assert!(first[3 * points..].iter().all(|&v| v == 0.0), "no velocity before the first step");
        let before = env.keypoint_view(0);
        // Pushed forward at 2 m/s: the ground markers move against the tracking camera.
        env.data.qvel_mut()[0] = 2.0;
        let t0 = env.data.time();
        env.step(&[0.0; 3]).unwrap();
        let (after, obs) = (env.keypoint_view(0), bytes_f32(env.frame(0)));
        assert_eq!(&obs[..3 * points], &after[..], "positions come first, as without velocities");
        let dt = env.data.time() - t0;
        let mut moving = 0;
        for k in 0..points {
            let (du, dv) = (obs[3 * points + 2 * k], obs[3 * points + 2 * k + 1]);
            if before[3 * k + 2] == 1.0 && after[3 * k + 2] == 1.0 {
                let want =
                    ((after[3 * k] - before[3 * k]) / dt as f32, (after[3 * k + 1] - before[3 * k + 1]) / dt as f32);
                assert!((du - want.0).abs() < 1e-3 && (dv - want.1).abs() < 1e-3, "point {k}: {du}, {dv} vs {want:?}");
                moving += (du.abs() > 0.2) as usize;
            } else {
                assert_eq!((du, dv), (0.0, 0.0), "point {k} was not visible in both steps");
            }
        }
        assert!(moving >= 2, "only {moving} points move in the image at 2 m/s");
    }

    #[test]
    fn perturbed_view_gets_extra_noise_of_the_configured_variance() {
        let mut c = cfg(Task::WalkerWall);
        c.env.perturbed_view_var = 0.05;
        c.env.perturbed_view = Some(1);
        let clean = {
            let mut env = MultiViewEnv::with_cameras(&c, &[1], [false; MAX_VIEWS], [0.0; MAX_VIEWS]).unwrap();
            env.reset(2).unwrap();
            env.frame(0).to_vec()
        };
        let mut env = MultiViewEnv::new(&c, &[0, 1]).unwrap();
        env.reset(2).unwrap();
        let noisy = env.frame(1);
        // Mid-range pixels only, where clipping at 0 and 1 does not shrink the variance much.
        let d: Vec<f64> = clean
            .iter()
            .zip(noisy)
            .filter(|(c, _)| (80..=175).contains(*c))
            .map(|(c, n)| (*n as f64 - *c as f64) / 255.0)
            .collect();
        let var = d.iter().map(|x| x * x).sum::<f64>() / d.len() as f64;
        assert!(d.len() > 1000 && (var - 0.05).abs() < 0.012, "measured variance {var} over {} pixels", d.len());
        // The other camera is clean (sigma_E^2 = 0).
        let mut clean0 = MultiViewEnv::with_cameras(&c, &[0], [false; MAX_VIEWS], [0.0; MAX_VIEWS]).unwrap();
        clean0.reset(2).unwrap();
        assert_eq!(clean0.frame(0), env.frame(0));
    }
}
