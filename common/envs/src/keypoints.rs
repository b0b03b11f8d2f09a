//! Keypoint views: what camera w would see of the robot and the task's landmarks, as 2D
//! image-plane projections through that camera's pose and field of view, exactly as
//! MuJoCo renders it (the same `cam_xpos`/`cam_xmat`/`cam_fovy` and body poses the renderer
//! reads), instead of pixels. Far cheaper than a rendered frame, yet views still differ as
//! cameras do: the top view loses height, the side views lose depth, and a camera turned
//! away sees nothing.
//!
//! Per point, three numbers: (u, v, visible), with (u, v) in [0, 1) image coordinates
//! (u to the right, v down; the centre is (0.5, 0.5)). A point behind the camera or off the
//! frame is invisible: (0, 0, 0). Occlusion is not modelled: a landmark behind the robot
//! stays visible.
//!
//! The points, in a fixed order per task:
//! - the robot: both ends of every capsule of its body (the centre of a sphere): limbs,
//!   joints and feet;
//! - landmarks: the top front and back edge of every stair and wall (at the track's centre
//!   line), Ant-Maze's goal and the four top corners of each of its walls, and markers on
//!   the ground every metre along the track of the planar tasks (so that a camera that
//!   tracks the robot still sees it move).

use mujoco_rs::prelude::*;
use rand::RngExt;
use rand_distr::StandardNormal;

use super::scene::Scene;
use adrl_config::Task;

/// Where a keypoint is in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PointSource {
    /// One end of a capsule geom (+1 or -1 along its axis), or a geom's centre (0).
    Geom { geom: usize, end: f64 },
    /// A corner of a box geom (the signs of its half sizes).
    BoxCorner { geom: usize, signs: [f64; 3] },
    /// A fixed point of the scene.
    Fixed([f64; 3]),
    /// Car-Track: the road's edge (`side` +1 left, -1 right) `metres` ahead of the car.
    TrackAhead { metres: f64, side: f64 },
}

impl PointSource {
    /// Whether the point is on the robot (or the car), rather than a landmark.
    pub fn on_robot(&self) -> bool {
        matches!(self, PointSource::Geom { .. } | PointSource::BoxCorner { .. })
    }
}

/// The simulation state of a task (what `MultiViewEnv` owns).
pub type Data = MjData<Box<MjModel>>;

/// Ground markers of the planar tasks, one per metre along the track.
const MARKERS_X: std::ops::RangeInclusive<i32> = -2..=14;

/// The keypoints of a task: the robot's (geoms of bodies other than the world) first,
/// then the landmarks.
pub fn keypoint_sources(scene: &Scene, model: &MjModel) -> Vec<PointSource> {
    let mut out = Vec::new();
    if scene.task == Task::CarTrack {
        // The chassis's eight corners, then both road edges every 5 m up to 50 m ahead.
        let chassis = model.name_to_id(MjtObjBase::mjOBJ_GEOM, "chassis").expect("the car's chassis");
        for sx in [-1.0, 1.0] {
            for sy in [-1.0, 1.0] {
                for sz in [-1.0, 1.0] {
                    out.push(PointSource::BoxCorner { geom: chassis, signs: [sx, sy, sz] });
                }
            }
        }
        for k in 1..=10 {
            for side in [1.0, -1.0] {
                out.push(PointSource::TrackAhead { metres: 5.0 * k as f64, side });
            }
        }
        return out;
    }
    let bodies = model.geom_bodyid();
    let types = model.geom_type();
    for g in 0..bodies.len() {
        if bodies[g] == 0 {
            continue; // the floor and the scene's obstacles
        }
        if MjtGeom::from(types[g]) == MjtGeom::mjGEOM_CAPSULE {
            out.push(PointSource::Geom { geom: g, end: -1.0 });
            out.push(PointSource::Geom { geom: g, end: 1.0 });
        } else {
            out.push(PointSource::Geom { geom: g, end: 0.0 });
        }
    }
    match scene.task {
        Task::AntMaze => {
            if let Some(g) = scene.goal {
                out.push(PointSource::Fixed([g[0], g[1], 0.0]));
            }
            for b in &scene.obstacles {
                let top = b.center[2] + b.half[2];
                for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                    out.push(PointSource::Fixed([b.center[0] + sx * b.half[0], b.center[1] + sy * b.half[1], top]));
                }
            }
        }
        _ => {
            for b in &scene.obstacles {
                let top = b.center[2] + b.half[2];
                out.push(PointSource::Fixed([b.center[0] - b.half[0], 0.0, top]));
                out.push(PointSource::Fixed([b.center[0] + b.half[0], 0.0, top]));
            }
            for x in MARKERS_X {
                let x = x as f64;
                out.push(PointSource::Fixed([x, 0.0, scene.terrain_height(x, 0.0)]));
            }
        }
    }
    out
}

/// The world position of a keypoint in the current state.
pub fn world_point(data: &Data, source: &PointSource, ahead: &dyn Fn(f64, f64) -> [f64; 2]) -> [f64; 3] {
    match *source {
        PointSource::Fixed(p) => p,
        PointSource::TrackAhead { metres, side } => {
            let p = ahead(metres, side);
            [p[0], p[1], 0.0]
        }
        PointSource::BoxCorner { geom, signs } => {
            let (c, m, h) = (data.geom_xpos()[geom], data.geom_xmat()[geom], data.model().geom_size()[geom]);
            let l = [signs[0] * h[0], signs[1] * h[1], signs[2] * h[2]];
            [
                c[0] + m[0] * l[0] + m[1] * l[1] + m[2] * l[2],
                c[1] + m[3] * l[0] + m[4] * l[1] + m[5] * l[2],
                c[2] + m[6] * l[0] + m[7] * l[1] + m[8] * l[2],
            ]
        }
        PointSource::Geom { geom, end } => {
            let c = data.geom_xpos()[geom];
            if end == 0.0 {
                return c;
            }
            // A capsule's axis is its frame's z: the third column of the row-major matrix.
            let m = data.geom_xmat()[geom];
            let half = data.model().geom_size()[geom][1];
            [c[0] + end * half * m[2], c[1] + end * half * m[5], c[2] + end * half * m[8]]
        }
    }
}

/// Project a world point into camera `cam`: (u, v) in image coordinates of a square frame,
/// [0, 1) when on the frame, or None when behind the camera or off the frame.
/// p_cam = R^T (p - cam_pos) with R = cam_xmat (columns: the camera's x, y, z axes); the
/// camera looks along -z with y up; f = (1/2) / tan(fovy / 2) in frame heights.
pub fn project(data: &Data, cam: usize, p: [f64; 3]) -> Option<(f64, f64)> {
    let pos = data.cam_xpos()[cam];
    let r = data.cam_xmat()[cam];
    let d = [p[0] - pos[0], p[1] - pos[1], p[2] - pos[2]];
    // R^T d: the dot products of d with R's columns.
    let x = r[0] * d[0] + r[3] * d[1] + r[6] * d[2];
    let y = r[1] * d[0] + r[4] * d[1] + r[7] * d[2];
    let z = r[2] * d[0] + r[5] * d[1] + r[8] * d[2];
    if -z <= 1e-9 {
        return None;
    }
    let f = 0.5 / (data.model().cam_fovy()[cam].to_radians() / 2.0).tan();
    let (u, v) = (0.5 + f * x / -z, 0.5 - f * y / -z);
    ((0.0..1.0).contains(&u) && (0.0..1.0).contains(&v)).then_some((u, v))
}

/// The keypoint view of camera `cam`: (u, v, visible) per world point, with N(0, noise_var) on
/// the coordinates of visible points.
pub fn observe(data: &Data, cam: usize, points: &[[f64; 3]], noise_var: f64, rng: &mut impl rand::Rng) -> Vec<f32> {
    let sd = noise_var.sqrt();
    let mut out = Vec::with_capacity(3 * points.len());
    for &p in points {
        match project(data, cam, p) {
            Some((u, v)) => {
                let (nu, nv): (f64, f64) =
                    if sd > 0.0 { (rng.sample(StandardNormal), rng.sample(StandardNormal)) } else { (0.0, 0.0) };
                out.extend([(u + sd * nu) as f32, (v + sd * nv) as f32, 1.0]);
            }
            None => out.extend([0.0, 0.0, 0.0]),
        }
    }
    out
}

/// Image velocities of the points of a keypoint view: (du/dt, dv/dt) per point, in frame
/// heights per second, from the previous observation `prev` (the same layout as `now`:
/// (u, v, visible) per point) `dt` simulated seconds earlier. A point not visible in both
/// has no velocity (0, 0), and neither has any point without a previous observation (the
/// first step of an episode) or over no time.
pub fn image_velocities(now: &[f32], prev: &[f32], dt: f64) -> Vec<f32> {
    let points = now.len() / 3;
    if prev.len() != now.len() || dt <= 0.0 {
        return vec![0.0; 2 * points];
    }
    let rate = (1.0 / dt) as f32;
    now.chunks_exact(3)
        .zip(prev.chunks_exact(3))
        .flat_map(
            |(p, q)| {
                if p[2] == 1.0 && q[2] == 1.0 { [(p[0] - q[0]) * rate, (p[1] - q[1]) * rate] } else { [0.0, 0.0] }
            },
        )
        .collect()
}
