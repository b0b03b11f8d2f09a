//! A scripted driver for Car-Track: pure pursuit on the centre line, and a speed
//! controller that slows down in time for the curvature ahead. It shows that the physics
//! and every track can be driven, and gives each track a reference lap time (`adrl drive`).

use anyhow::Result;

use adrl_config::CarPedals;

use super::MultiViewEnv;
use super::car::{self, MAX_STEER, Track};

/// Distance between the front and the rear axle (`car::mjcf`: wheels at x = +-0.75 m).
const WHEELBASE: f64 = 1.5;

/// Where the car is and how it moves, as the driver reads it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CarPose {
    pub track: usize,
    /// The nearest centre-line sample.
    pub index: usize,
    /// Signed distance from the centre line, positive to the left (m).
    pub lateral: f64,
    /// World position in the ground plane (m).
    pub xy: [f64; 2],
    /// Unit forward axis of the chassis in the ground plane.
    pub heading: [f64; 2],
    /// Speed along the heading (m/s).
    pub speed: f64,
}

/// The driver's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Driver {
    /// Speed on a straight (m/s).
    pub cruise: f64,
    /// Lateral acceleration it allows itself in a bend (m/s^2): a bend of curvature k is
    /// taken at sqrt(lateral_accel / k).
    pub lateral_accel: f64,
    /// Deceleration it plans with when a bend is coming (m/s^2).
    pub braking: f64,
}

impl Default for Driver {
    /// A moderate driver: 10 m/s on straights, 3 m/s^2 in bends (the tyres hold ~10).
    fn default() -> Driver {
        Driver { cruise: 10.0, lateral_accel: 3.0, braking: 3.0 }
    }
}

impl Driver {
    /// The action (acceleration, braking, steering, each in [-1, 1]; or one pedal axis and
    /// steering) for `pose`, its pedals mapped as `pedals` maps them.
    pub fn action(&self, pose: &CarPose, pedals: CarPedals) -> Vec<f32> {
        let track = &car::all_tracks()[pose.track];
        let steer = self.steering(pose, track);
        let target = self.target_speed(pose, track);
        let err = target - pose.speed;
        let (accel, brake) = if err >= 0.0 { (0.5 * err + 0.1, 0.0) } else { (0.0, -0.4 * err) };
        car::action_of(pedals, accel, brake, steer)
    }

    /// Pure pursuit: the front wheels' angle that puts the car (its centre, 0.75 m ahead of
    /// the rear axle: close enough at these look-ahead distances) on an arc through the
    /// centre-line point one look-ahead distance ahead.
    fn steering(&self, pose: &CarPose, track: &Track) -> f32 {
        let lookahead = (3.0 + 0.6 * pose.speed.max(0.0)).clamp(4.0, 15.0);
        let p = track.point_ahead(pose.index, lookahead, 0.0);
        let (dx, dy) = (p[0] - pose.xy[0], p[1] - pose.xy[1]);
        let h = pose.heading;
        // The target in the car's frame (x forward, y left).
        let (fx, fy) = (h[0] * dx + h[1] * dy, -h[1] * dx + h[0] * dy);
        let alpha = fy.atan2(fx);
        let d = (fx * fx + fy * fy).sqrt().max(1e-6);
        let delta = (2.0 * WHEELBASE * alpha.sin() / d).atan();
        (delta / MAX_STEER).clamp(-1.0, 1.0) as f32
    }

    /// The highest speed from which every bend within the braking distance can still be
    /// taken at `lateral_accel`.
    fn target_speed(&self, pose: &CarPose, track: &Track) -> f64 {
        let n = track.center.len();
        let ds = track.length / n as f64;
        let horizon = self.cruise * self.cruise / (2.0 * self.braking) + 10.0;
        let samples = (horizon / ds).ceil() as usize;
        let mut target = self.cruise;
        for k in 0..samples {
            let kappa = track.curvature((pose.index + k) % n).abs();
            let v_bend = (self.lateral_accel / kappa.max(1e-6)).sqrt();
            // From distance s, braking at `braking` reaches v_bend in time.
            let v = (v_bend * v_bend + 2.0 * self.braking * k as f64 * ds).sqrt();
            target = target.min(v);
        }
        target
    }
}

/// How a drive ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Drive {
    /// Laps completed (distance along the track over its length).
    pub laps: f64,
    /// Simulated time until the end (s).
    pub time: f64,
    /// Distance along the track (m).
    pub distance: f64,
    /// The episode's return.
    pub ret: f64,
    /// The time of the first full lap (s), if one was completed.
    pub lap_time: Option<f64>,
    pub ending: Ending,
    pub max_speed: f64,
}

/// Why a drive ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    /// The laps asked for.
    LapsDone,
    /// The task's rules ended the episode: the car left the road,
    OffRoad,
    /// faced backwards,
    Backwards,
    /// or was slower than `env.car_min_progress_kmh` after `env.car_stall_after_s`.
    Stalled,
    /// `env.max_episode_steps`.
    StepLimit,
}

impl Ending {
    pub fn describe(self) -> &'static str {
        match self {
            Ending::LapsDone => "laps done",
            Ending::OffRoad => "off the road",
            Ending::Backwards => "facing backwards",
            Ending::Stalled => "stalled (too slow)",
            Ending::StepLimit => "step limit",
        }
    }
}

/// Drive the car of `env` (a Car-Track world) with `driver` from a reset with `seed` until
/// it has completed `laps` laps, the episode ends, or the episode's step limit.
pub fn drive(env: &mut MultiViewEnv, driver: &Driver, seed: u64, laps: f64) -> Result<Drive> {
    env.reset(seed)?;
    let pose = env.car_pose().ok_or_else(|| anyhow::anyhow!("only Car-Track has a car to drive"))?;
    let length = car::all_tracks()[pose.track].length;
    let mut out = Drive {
        laps: 0.0,
        time: 0.0,
        distance: 0.0,
        ret: 0.0,
        lap_time: None,
        ending: Ending::LapsDone,
        max_speed: 0.0,
    };
    let start = env.data.time();
    loop {
        let pose = env.car_pose().expect("a car");
        let step = env.step(&driver.action(&pose, env.car_pedals()))?;
        out.ret += step.reward;
        out.time = step.time - start;
        out.distance = step.distance;
        out.laps = step.distance / length;
        out.max_speed = out.max_speed.max(pose.speed);
        if out.lap_time.is_none() && out.laps >= 1.0 {
            out.lap_time = Some(out.time);
        }
        if out.laps >= laps {
            return Ok(out);
        }
        if step.terminated {
            let (p, t) = (env.car_pose().expect("a car"), &car::all_tracks()[pose.track]);
            out.ending = if !t.on_road(p.lateral) {
                Ending::OffRoad
            } else if !t.faces_forwards(p.index, p.heading) {
                Ending::Backwards
            } else {
                Ending::Stalled
            };
            return Ok(out);
        }
        if step.truncated {
            out.ending = Ending::StepLimit;
            return Ok(out);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use adrl_config::{Config, Observation, Task};

    /// A Car-Track world on `track` that renders nothing, with room for two laps.
    pub fn car_world(track: usize) -> MultiViewEnv {
        car_world_with(track, CarPedals::Shifted)
    }

    fn car_world_with(track: usize, pedals: CarPedals) -> MultiViewEnv {
        let mut c = Config::default();
        c.env.car_pedals = pedals;
        c.env.task = Task::CarTrack;
        c.env.observation = Observation::State;
        c.env.action_repeat = 1;
        c.env.max_episode_steps = 100_000;
        c.env.track = Some(track);
        MultiViewEnv::new(&c, &[]).unwrap()
    }

    #[test]
    fn a_roadside_camera_sees_the_car_only_while_it_passes() {
        let mut c = Config::default();
        c.env.task = Task::CarTrack;
        c.env.observation = Observation::Keypoints;
        c.env.action_repeat = 1;
        c.env.max_episode_steps = 100_000;
        c.env.track = Some(2);
        c.run.actors = 4;
        c.env.irrelevant_views = 1;
        // View 3 alone: irrelevant, so the roadside camera of track 2.
        let mut env = MultiViewEnv::new(&c, &[3]).unwrap();
        env.reset(1).unwrap();
        let (robot, length) = (env.robot_keypoints(), car::all_tracks()[2].length);
        let driver = Driver::default();
        let (mut seen, mut steps) = (0, 0);
        loop {
            let out = env.step(&driver.action(&env.car_pose().unwrap(), env.car_pedals())).unwrap();
            steps += 1;
            let v = env.keypoint_view(0);
            seen += usize::from((0..robot).any(|k| v[3 * k + 2] == 1.0));
            if out.distance >= length || out.done() {
                assert!(!out.terminated, "{out:?}");
                break;
            }
        }
        println!("the roadside camera saw the car in {seen} of {steps} steps");
        assert!(seen > 0 && seen * 20 < steps, "seen in {seen} of {steps} steps of a lap");
    }

    #[test]
    fn the_scripted_driver_laps_every_track_and_is_slowest_per_metre_on_the_test_track() {
        let mut per_metre = Vec::new();
        for track in 0..car::TRACKS {
            let mut env = car_world(track);
            let d = drive(&mut env, &Driver::default(), 1, 1.0).unwrap();
            let length = car::all_tracks()[track].length;
            println!(
                "track {track}: {length:.0} m, lap {:.1} s ({:.1} m/s average, {:.1} max), return {:.0}",
                d.time,
                d.distance / d.time,
                d.max_speed,
                d.ret
            );
            assert!(d.laps >= 1.0 && d.ending == Ending::LapsDone, "track {track}: {d:?}");
            per_metre.push(d.lap_time.expect("a lap") / length);
        }
        let hardest_training = per_metre[..car::TRAINING_TRACKS].iter().fold(0.0f64, |m, &t| m.max(t));
        assert!(per_metre[car::TEST_TRACK] >= hardest_training, "lap time per metre: {per_metre:?}");
    }

    #[test]
    fn the_scripted_driver_laps_with_either_pedal_mapping_and_a_zero_action_brakes_only_when_shifted() {
        for pedals in [CarPedals::Shifted, CarPedals::Rectified, CarPedals::OneAxis] {
            let d = drive(&mut car_world_with(0, pedals), &Driver::default(), 1, 1.0).unwrap();
            assert!(d.laps >= 1.0 && d.ending == Ending::LapsDone, "{pedals:?}: {d:?}");
            for (accel, brake) in [(0.0, 0.0), (0.3, 0.0), (1.0, 0.0), (0.0, 0.4), (0.0, 1.0)] {
                let action = car::action_of(pedals, accel, brake, 0.5);
                assert_eq!(action.len(), car::action_dim(pedals), "{pedals:?}");
                let (a, b) = car::pedals_of(&action, pedals);
                assert!((a - accel).abs() < 1e-6 && (b - brake).abs() < 1e-6, "{pedals:?} {accel} {brake}: {a} {b}");
            }
        }
        assert_eq!(car::pedals_of(&[0.0; 3], CarPedals::Shifted), (0.5, 0.5));
        assert_eq!(car::pedals_of(&[0.0; 3], CarPedals::Rectified), (0.0, 0.0));
        // One axis: a zero action presses neither pedal, and no action presses both.
        assert_eq!(car::pedals_of(&[0.0; 2], CarPedals::OneAxis), (0.0, 0.0));
        for a in [-1.0, -0.3, 0.2, 1.0] {
            let (accel, brake) = car::pedals_of(&[a, 0.0], CarPedals::OneAxis);
            assert!(accel == 0.0 || brake == 0.0, "{a}: {accel} {brake}");
        }
    }
}
