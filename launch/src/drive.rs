//! `adrl drive`: the scripted Car-Track driver (`envs::driver`) on each track: laps, lap
//! time and speeds, the reference a learned driver is read against.

use adrl_common::config::{Config, Observation, Task};
use adrl_common::envs::MultiViewEnv;
use adrl_common::envs::car::{self, TEST_TRACK};
use adrl_common::envs::driver::{Driver, Ending, drive};
use anyhow::{Result, bail};

#[derive(clap::Args, Debug)]
pub struct DriveArgs {
    /// The task to drive: only car-track has a car.
    #[arg(long, default_value = "car-track")]
    pub task: String,
    /// The track (0-4 train, 5 is the held-out test track); default: every track.
    #[arg(long)]
    pub track: Option<usize>,
    /// Laps to drive.
    #[arg(long, default_value_t = 1.0)]
    pub laps: f64,
    /// Speed on straights (m/s).
    #[arg(long, default_value_t = Driver::default().cruise)]
    pub speed: f64,
    /// Lateral acceleration allowed in bends (m/s^2).
    #[arg(long, default_value_t = Driver::default().lateral_accel)]
    pub lateral_accel: f64,
    /// Reset seed (the start's small offset and heading noise).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

pub fn run(args: DriveArgs) -> Result<i32> {
    if Task::parse(&args.task).map_err(anyhow::Error::msg)? != Task::CarTrack {
        bail!("--task {}: only car-track has a car to drive", args.task);
    }
    if args.track.is_some_and(|t| t >= car::TRACKS) {
        bail!(
            "--track {}: the tracks are 0-{} ({TEST_TRACK} is the test track)",
            args.track.unwrap_or(0),
            car::TRACKS - 1
        );
    }
    let crawl = Config::default().env.car_min_progress_kmh / 3.6;
    if !(args.laps > 0.0 && args.speed > crawl && args.lateral_accel > 0.0) {
        bail!(
            "--laps and --lateral-accel must be positive and --speed above {crawl:.1} m/s (env.car_min_progress_kmh: slower, the car is stalled)"
        );
    }
    let driver = Driver { cruise: args.speed, lateral_accel: args.lateral_accel, ..Driver::default() };
    let tracks: Vec<usize> = args.track.map_or_else(|| (0..car::TRACKS).collect(), |t| vec![t]);
    println!(
        "| track | length (m) | laps | lap time (s) | s per 100 m | mean speed (m/s) | max speed (m/s) | return | ended |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---|");
    let mut failed = 0;
    for track in tracks {
        let mut cfg = Config::default();
        cfg.env.task = Task::CarTrack;
        cfg.env.observation = Observation::State;
        // The driver decides every physics block (0.02 s); room for the laps at ~1.5 m/s.
        cfg.env.action_repeat = 1;
        cfg.env.max_episode_steps = (args.laps * 50_000.0).ceil() as usize;
        cfg.env.track = Some(track);
        let mut env = MultiViewEnv::new(&cfg, &[])?;
        let d = drive(&mut env, &driver, args.seed, args.laps)?;
        let length = car::all_tracks()[track].length;
        if d.ending != Ending::LapsDone {
            failed += 1;
        }
        let ended = d.ending.describe();
        let lap = d.lap_time.map_or("-".to_string(), |t| format!("{t:.1}"));
        let per_100 = d.lap_time.map_or("-".to_string(), |t| format!("{:.2}", 100.0 * t / length));
        println!(
            "| {track}{} | {length:.0} | {:.2} | {lap} | {per_100} | {:.1} | {:.1} | {:.0} | {ended} |",
            if track == TEST_TRACK { " (test)" } else { "" },
            d.laps,
            d.distance / d.time.max(1e-9),
            d.max_speed,
            d.ret,
        );
    }
    Ok(if failed == 0 { 0 } else { 1 })
}
