//! MJCF scenes of the paper's three MuJoCo tasks, written out from Rust so that the
//! terrain the reward uses (stair heights, wall positions) and the model agree by
//! construction. Robots follow the standard MuJoCo hopper, walker2d and ant, in local
//! coordinates (MuJoCo 3 has no `coordinate="global"`).

use std::fmt::Write;

use adrl_config::Task;

/// An axis-aligned box of the scene: centre and half sizes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneBox {
    pub center: [f64; 3],
    pub half: [f64; 3],
    pub rgba: [f32; 4],
}

/// Camera placement around the tracked robot: distance, azimuth (0 = from -y, looking
/// along +y), elevation above the horizon, and the look-at point relative to the torso.
#[derive(Debug, Clone, Copy)]
pub struct CameraRig {
    pub distance: f64,
    pub azimuth_deg: f64,
    pub elevation_deg: f64,
    pub lookat: [f64; 3],
}

/// The four cameras of a task in view order: front, left, right, top.
pub const CAMERA_NAMES: [&str; 4] = ["front", "left", "right", "top"];

/// The names of a task's four cameras (Car-Track has TORCS-like views of its own).
pub fn camera_names(task: Task) -> [&'static str; 4] {
    match task {
        Task::CarTrack => super::car::CAR_CAMERAS,
        _ => CAMERA_NAMES,
    }
}

/// Angle between the front camera and the left/right/top cameras (paper: 30 degrees).
pub const VIEW_ANGLE_DEG: f64 = 30.0;

pub struct Scene {
    pub task: Task,
    /// Static obstacles (stairs, walls) for the reward's terrain queries.
    pub obstacles: Vec<SceneBox>,
    /// Ant-Maze goal in the xy-plane.
    pub goal: Option<[f64; 2]>,
    pub front_rig: CameraRig,
    /// Physics steps per agent step before `action_repeat` (gym's frame_skip).
    pub frame_skip: usize,
}

impl Scene {
    pub fn new(task: Task) -> Scene {
        match task {
            Task::HopperStairs => Scene {
                task,
                obstacles: hopper_stairs(),
                goal: None,
                front_rig: CameraRig { distance: 2.7, azimuth_deg: 0.0, elevation_deg: 8.0, lookat: [0.0, 0.0, -0.45] },
                frame_skip: 4,
            },
            Task::WalkerWall => Scene {
                task,
                obstacles: walker_walls(),
                goal: None,
                front_rig: CameraRig { distance: 2.9, azimuth_deg: 0.0, elevation_deg: 8.0, lookat: [0.0, 0.0, -0.45] },
                frame_skip: 4,
            },
            // Flat ground, the standard model: the cameras of Hopper-Stairs.
            Task::Hopper => Scene {
                task,
                obstacles: Vec::new(),
                goal: None,
                front_rig: CameraRig { distance: 2.7, azimuth_deg: 0.0, elevation_deg: 8.0, lookat: [0.0, 0.0, -0.45] },
                frame_skip: 4,
            },
            // The car's cameras are fixed to it (`car::mjcf`); the rig is unused.
            Task::CarTrack => Scene {
                task,
                obstacles: Vec::new(),
                goal: None,
                front_rig: CameraRig { distance: 0.0, azimuth_deg: 0.0, elevation_deg: 0.0, lookat: [0.0; 3] },
                frame_skip: 5,
            },
            Task::AntMaze => Scene {
                task,
                obstacles: ant_maze_walls(),
                goal: Some(ANT_GOAL),
                front_rig: CameraRig {
                    distance: 4.0,
                    azimuth_deg: -90.0,
                    elevation_deg: 35.0,
                    lookat: [0.0, 0.0, -0.3],
                },
                frame_skip: 2,
            },
        }
    }

    /// The names of the task's four cameras in view order (the model's camera names).
    pub fn camera_names(&self) -> [&'static str; 4] {
        camera_names(self.task)
    }

    /// Rig of camera `view` (0 front, 1 left, 2 right, 3 top); `irrelevant` turns it away.
    pub fn camera_rig(&self, view: usize) -> CameraRig {
        let mut rig = self.front_rig;
        match view {
            1 => rig.azimuth_deg -= VIEW_ANGLE_DEG,
            2 => rig.azimuth_deg += VIEW_ANGLE_DEG,
            3 => rig.elevation_deg += VIEW_ANGLE_DEG,
            _ => {}
        }
        rig
    }

    /// Height of the terrain (floor or top of an obstacle) under the point (x, y).
    pub fn terrain_height(&self, x: f64, y: f64) -> f64 {
        self.obstacles
            .iter()
            .filter(|b| (x - b.center[0]).abs() <= b.half[0] && (y - b.center[1]).abs() <= b.half[1])
            .map(|b| b.center[2] + b.half[2])
            .fold(0.0, f64::max)
    }

    /// Distance in the xy-plane from (x, y) to the nearest obstacle (0 inside one).
    pub fn wall_distance(&self, x: f64, y: f64) -> f64 {
        self.obstacles
            .iter()
            .map(|b| {
                let dx = ((x - b.center[0]).abs() - b.half[0]).max(0.0);
                let dy = ((y - b.center[1]).abs() - b.half[1]).max(0.0);
                (dx * dx + dy * dy).sqrt()
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// The MJCF text with the given cameras turned away from the robot.
    pub fn mjcf(&self, irrelevant: &[bool; 4], offscreen_size: usize) -> String {
        if self.task == Task::CarTrack {
            return super::car::mjcf(irrelevant, offscreen_size);
        }
        let mut x = String::new();
        let name = self.task.name();
        let timestep = if self.task == Task::AntMaze { 0.01 } else { 0.002 };
        let off = offscreen_size.max(64);
        let cameras: String = (0..4).map(|v| self.camera_xml(v, irrelevant[v])).collect();
        let (defaults, robot) = match self.task {
            Task::HopperStairs => hopper_body(&cameras),
            Task::Hopper => standard_hopper_body(&cameras),
            Task::WalkerWall => walker_body(&cameras),
            Task::AntMaze => ant_body(&cameras),
            Task::CarTrack => unreachable!("the car's model is car::mjcf"),
        };
        // No shadows, no multisampling, no reflections: ~20x cheaper on llvmpipe.
        writeln!(
            x,
            r#"<mujoco model="{name}">
  <compiler angle="degree" inertiafromgeom="true"/>
  <option timestep="{timestep}" integrator="RK4"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="{off}" offheight="{off}"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.55 0.55 0.55" specular="0 0 0"/>
    <map znear="0.02"/>
  </visual>
{defaults}  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.9" rgb2="0.1 0.15 0.25" width="32" height="32"/>
    <texture name="checker" type="2d" builtin="checker" rgb1="0.35 0.42 0.35" rgb2="0.25 0.3 0.25" width="64" height="64"/>
    <material name="floor" texture="checker" texrepeat="80 80" texuniform="false" reflectance="0"/>
  </asset>
  <worldbody>
    <light directional="true" castshadow="false" pos="0 0 5" dir="0.2 0.3 -1" diffuse="0.4 0.4 0.4"/>
    <geom name="floor" type="plane" size="40 40 0.1" pos="10 0 0" material="floor" condim="3" conaffinity="1" contype="1"/>"#
        )
        .unwrap();
        for (i, b) in self.obstacles.iter().enumerate() {
            writeln!(
                x,
                r#"    <geom name="obstacle{i}" type="box" pos="{} {} {}" size="{} {} {}" rgba="{} {} {} {}" condim="3" conaffinity="1" contype="1"/>"#,
                b.center[0], b.center[1], b.center[2], b.half[0], b.half[1], b.half[2], b.rgba[0], b.rgba[1], b.rgba[2], b.rgba[3]
            )
            .unwrap();
        }
        if let Some(g) = self.goal {
            writeln!(
                x,
                r#"    <geom name="goal" type="cylinder" pos="{} {} 0.01" size="0.5 0.01" rgba="0.95 0.8 0.1 1" contype="0" conaffinity="0"/>"#,
                g[0], g[1]
            )
            .unwrap();
        }
        x.push_str(&robot);
        x.push_str("  </worldbody>\n");
        x.push_str(&actuators(self.task));
        x.push_str("</mujoco>\n");
        x
    }

    /// A camera inside the torso body that keeps its offset to the robot's centre of mass.
    fn camera_xml(&self, view: usize, irrelevant: bool) -> String {
        let rig = self.camera_rig(view);
        let (az, el) = (rig.azimuth_deg.to_radians(), rig.elevation_deg.to_radians());
        let offset = [rig.distance * az.sin() * el.cos(), -rig.distance * az.cos() * el.cos(), rig.distance * el.sin()];
        let pos = [offset[0] + rig.lookat[0], offset[1] + rig.lookat[1], offset[2] + rig.lookat[2]];
        // Forward = towards the robot; an irrelevant camera looks the other way, up at the sky.
        let mut fwd = [-offset[0], -offset[1], -offset[2]];
        if irrelevant {
            fwd = [offset[0], offset[1], offset[2].abs() + 0.5 * rig.distance];
        }
        let right = normalize(cross(fwd, [0.0, 0.0, 1.0]));
        let up = normalize(cross(right, fwd));
        format!(
            "      <camera name=\"{}\" mode=\"trackcom\" fovy=\"45\" pos=\"{:.4} {:.4} {:.4}\" xyaxes=\"{:.5} {:.5} {:.5} {:.5} {:.5} {:.5}\"/>\n",
            CAMERA_NAMES[view], pos[0], pos[1], pos[2], right[0], right[1], right[2], up[0], up[1], up[2]
        )
    }
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn normalize(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-12);
    [v[0] / n, v[1] / n, v[2] / n]
}

/// Three stairs up and three down, 0.1 m each, 1 m deep, starting 2 m ahead.
fn hopper_stairs() -> Vec<SceneBox> {
    let colours = [[0.75, 0.45, 0.3, 1.0], [0.3, 0.45, 0.75, 1.0]];
    let heights = [0.1, 0.2, 0.3, 0.2, 0.1];
    heights
        .iter()
        .enumerate()
        .map(|(i, &h)| SceneBox {
            center: [2.5 + i as f64, 0.0, h / 2.0],
            half: [0.5, 1.0, h / 2.0],
            rgba: colours[i % 2],
        })
        .collect()
}

/// Three low walls across the track that the walker must step, jump or slide over.
fn walker_walls() -> Vec<SceneBox> {
    [3.0, 6.0, 9.0]
        .iter()
        .map(|&x| SceneBox { center: [x, 0.0, 0.06], half: [0.1, 1.5, 0.06], rgba: [0.8, 0.35, 0.3, 1.0] })
        .collect()
}

pub const ANT_GOAL: [f64; 2] = [9.0, 0.0];

/// Five walls: three borders and two staggered inner walls that force a zig-zag.
fn ant_maze_walls() -> Vec<SceneBox> {
    let (h, t) = (0.5, 0.15);
    let border = [0.55, 0.55, 0.65, 1.0];
    vec![
        SceneBox { center: [4.0, 3.0, h / 2.0], half: [6.0, t, h / 2.0], rgba: border },
        SceneBox { center: [4.0, -3.0, h / 2.0], half: [6.0, t, h / 2.0], rgba: border },
        SceneBox { center: [-2.0, 0.0, h / 2.0], half: [t, 3.0, h / 2.0], rgba: border },
        SceneBox { center: [3.0, -1.0, h / 2.0], half: [t, 2.0, h / 2.0], rgba: [0.8, 0.3, 0.3, 1.0] },
        SceneBox { center: [6.5, 1.0, h / 2.0], half: [t, 2.0, h / 2.0], rgba: [0.3, 0.3, 0.8, 1.0] },
    ]
}

const PLANAR_ROOT: &str = r#"      <joint name="rootx" type="slide" axis="1 0 0" limited="false" armature="0" damping="0"/>
      <joint name="rootz" type="slide" axis="0 0 1" limited="false" armature="0" damping="0"/>
      <joint name="rooty" type="hinge" axis="0 1 0" limited="false" armature="0" damping="0"/>
      <geom name="torso" type="capsule" fromto="0 0 0.2 0 0 -0.2" size="0.05" rgba="0.85 0.2 0.2 1"/>
"#;

/// One hopper/walker leg: thigh, shin, foot (standard dimensions), suffix for names.
fn planar_leg(suffix: &str, rgba: &str, foot_fromto: &str, foot_friction: f64) -> String {
    format!(
        r#"      <body name="thigh{suffix}" pos="0 0 -0.2">
        <joint name="thigh{suffix}" type="hinge" axis="0 -1 0" range="-150 0"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.45" size="0.05" rgba="{rgba}"/>
        <body name="leg{suffix}" pos="0 0 -0.45">
          <joint name="leg{suffix}" type="hinge" axis="0 -1 0" range="-150 0"/>
          <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.04" rgba="{rgba}"/>
          <body name="foot{suffix}" pos="0 0 -0.5">
            <joint name="foot{suffix}" type="hinge" axis="0 -1 0" range="-45 45"/>
            <geom type="capsule" fromto="{foot_fromto}" size="0.06" friction="{foot_friction}" rgba="{rgba}"/>
          </body>
        </body>
      </body>
"#
    )
}

const PLANAR_DEFAULTS: &str = r#"  <default>
    <joint armature="1" damping="1" limited="true"/>
    <geom conaffinity="0" contype="1" condim="3" friction="0.9 0.1 0.1" solimp="0.8 0.8 0.01" solref="0.02 1"/>
  </default>
"#;

fn hopper_body(cameras: &str) -> (String, String) {
    let body = format!(
        "    <body name=\"torso\" pos=\"0 0 1.25\">\n{PLANAR_ROOT}{cameras}{}    </body>\n",
        planar_leg("", "0.9 0.7 0.3 1", "-0.13 0 0 0.26 0 0", 2.0)
    );
    (PLANAR_DEFAULTS.to_string(), body)
}

/// gymnasium's hopper.xml (Hopper-v4/v5) in local coordinates: the same joints and geoms,
/// its defaults (every geom collides, condim 1, margin 0.001), and rootz with ref 1.25 so
/// that qpos[1] is the torso's height as in gym's observation and health check.
fn standard_hopper_body(cameras: &str) -> (String, String) {
    let defaults = r#"  <default>
    <joint armature="1" damping="1" limited="true"/>
    <geom conaffinity="1" condim="1" contype="1" margin="0.001" friction="0.9" solimp="0.8 0.8 0.01" solref="0.02 1"/>
  </default>
"#;
    // PLANAR_ROOT with rootz's ref.
    let root = PLANAR_ROOT.replace(
        r#"name="rootz" type="slide" axis="0 0 1" limited="false" armature="0" damping="0""#,
        r#"name="rootz" type="slide" axis="0 0 1" limited="false" armature="0" damping="0" ref="1.25""#,
    );
    let body = format!(
        "    <body name=\"torso\" pos=\"0 0 1.25\">\n{root}{cameras}{}    </body>\n",
        planar_leg("", "0.9 0.7 0.3 1", "-0.13 0 0 0.26 0 0", 2.0)
    );
    (defaults.to_string(), body)
}

fn walker_body(cameras: &str) -> (String, String) {
    let body = format!(
        "    <body name=\"torso\" pos=\"0 0 1.25\">\n{PLANAR_ROOT}{cameras}{}{}    </body>\n",
        planar_leg("_right", "0.9 0.7 0.3 1", "0 0 0 0.2 0 0", 0.9),
        planar_leg("_left", "0.3 0.6 0.9 1", "0 0 0 0.2 0 0", 1.9)
    );
    (PLANAR_DEFAULTS.to_string(), body)
}

fn ant_body(cameras: &str) -> (String, String) {
    let mut legs = String::new();
    // (name, hip direction, ankle axis, ankle range)
    for (i, (dx, dy, axis, range)) in [
        (0.2, 0.2, "-1 1 0", "30 70"),
        (-0.2, 0.2, "1 1 0", "-70 -30"),
        (-0.2, -0.2, "-1 1 0", "-70 -30"),
        (0.2, -0.2, "1 1 0", "30 70"),
    ]
    .into_iter()
    .enumerate()
    {
        let n = i + 1;
        let rgba = if dx > 0.0 { "0.9 0.7 0.3 1" } else { "0.3 0.6 0.9 1" };
        write!(
            legs,
            r#"      <body name="leg{n}" pos="0 0 0">
        <geom type="capsule" fromto="0 0 0 {dx} {dy} 0" size="0.08" rgba="{rgba}"/>
        <body name="hip{n}" pos="{dx} {dy} 0">
          <joint name="hip_{n}" type="hinge" axis="0 0 1" range="-30 30"/>
          <geom type="capsule" fromto="0 0 0 {dx} {dy} 0" size="0.08" rgba="{rgba}"/>
          <body name="ankle{n}" pos="{dx} {dy} 0">
            <joint name="ankle_{n}" type="hinge" axis="{axis}" range="{range}"/>
            <geom type="capsule" fromto="0 0 0 {} {} 0" size="0.08" rgba="{rgba}"/>
          </body>
        </body>
      </body>
"#,
            2.0 * dx,
            2.0 * dy
        )
        .unwrap();
    }
    let defaults = r#"  <default>
    <joint armature="1" damping="1" limited="true"/>
    <geom conaffinity="0" contype="1" condim="3" density="5.0" friction="1 0.5 0.5" margin="0.01"/>
  </default>
"#;
    let body = format!(
        r#"    <body name="torso" pos="0 0 0.75">
      <joint name="root" type="free" limited="false" armature="0" damping="0" margin="0.01"/>
      <geom name="torso" type="sphere" size="0.25" rgba="0.85 0.2 0.2 1"/>
{cameras}{legs}    </body>
"#
    );
    (defaults.to_string(), body)
}

fn actuators(task: Task) -> String {
    let (joints, gear): (Vec<String>, f64) = match task {
        Task::HopperStairs | Task::Hopper => (["thigh", "leg", "foot"].map(String::from).to_vec(), 200.0),
        Task::WalkerWall => (
            ["thigh_right", "leg_right", "foot_right", "thigh_left", "leg_left", "foot_left"]
                .map(String::from)
                .to_vec(),
            100.0,
        ),
        Task::AntMaze => ((1..=4).flat_map(|n| [format!("hip_{n}"), format!("ankle_{n}")]).collect(), 150.0),
        Task::CarTrack => unreachable!("the car's actuators are car::mjcf's"),
    };
    let mut s = String::from("  <actuator>\n");
    for j in joints {
        writeln!(s, r#"    <motor joint="{j}" gear="{gear}" ctrllimited="true" ctrlrange="-1 1"/>"#).unwrap();
    }
    s.push_str("  </actuator>\n");
    s
}
