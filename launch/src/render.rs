//! `adrl render`: one PNG per camera of a task (and one per perturbation), for a person to look at.

use std::path::PathBuf;

use adrl_common::config::{Config, MAX_VIEWS, Task};
use adrl_common::envs::frames::write_png;
use adrl_common::envs::{CAMERA_NAMES, MultiViewEnv};
use anyhow::{Context, Result};

#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// hopper-stairs, walker-wall or ant-maze; "all" renders every task.
    #[arg(long, default_value = "all")]
    pub task: String,
    #[arg(long, default_value = "renders")]
    pub out: PathBuf,
    /// Frame side in pixels.
    #[arg(long, default_value_t = 84)]
    pub size: usize,
    /// Agent steps with a fixed pseudo-random action before the picture, so the robot moves.
    #[arg(long, default_value_t = 10)]
    pub steps: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// "pixels" (the frames), or "keypoints": each camera's keypoints drawn over its frame
    /// (robot red, landmarks blue), to check the projection by eye.
    #[arg(long, default_value = "pixels")]
    pub observation: String,
}

pub fn run(args: RenderArgs) -> Result<()> {
    let keypoints = match args.observation.as_str() {
        "pixels" => false,
        "keypoints" => true,
        other => anyhow::bail!("--observation {other}: use pixels or keypoints"),
    };
    let tasks: Vec<Task> = if args.task == "all" {
        Task::PAPER.to_vec()
    } else {
        vec![Task::parse(&args.task).map_err(anyhow::Error::msg)?]
    };
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    // One contact sheet too: a row per task and variant, a column per camera.
    let mut sheet_rows: Vec<Vec<Vec<u8>>> = Vec::new();
    for task in tasks {
        let mut cfg = Config::default();
        cfg.env.task = task;
        cfg.env.frame_size = args.size;
        let views: Vec<usize> = (0..MAX_VIEWS).collect();
        let variants: [(&str, [bool; MAX_VIEWS], [f64; MAX_VIEWS]); 3] = [
            ("", [false; MAX_VIEWS], [0.0; MAX_VIEWS]),
            ("-noise-0.05", [false; MAX_VIEWS], [0.05; MAX_VIEWS]),
            ("-irrelevant", [true; MAX_VIEWS], [0.0; MAX_VIEWS]),
        ];
        for (suffix, irrelevant, noise) in variants {
            let mut env = MultiViewEnv::with_cameras(&cfg, &views, irrelevant, noise)?;
            env.reset(args.seed)?;
            let dim = env.action_dim();
            for k in 0..args.steps {
                let a: Vec<f32> = (0..dim).map(|i| (((k * 7 + i * 3) % 11) as f32 / 5.0 - 1.0) * 0.5).collect();
                if env.step(&a)?.done() {
                    break;
                }
            }
            let kind = if keypoints { "-keypoints" } else { "" };
            let mut row = Vec::new();
            for (i, name) in CAMERA_NAMES.iter().enumerate() {
                let mut frame = env.frame(i).to_vec();
                if keypoints {
                    draw_keypoints(&mut frame, args.size, &env.keypoint_overlay(i));
                }
                let path = args.out.join(format!("{}-{name}{suffix}{kind}.png", task.name()));
                write_png(&path, &frame, args.size, args.size)?;
                println!("wrote {}", path.display());
                row.push(frame);
            }
            sheet_rows.push(row);
        }
    }
    let path = args.out.join(if keypoints { "contact-sheet-keypoints.png" } else { "contact-sheet.png" });
    let (w, h, sheet) = contact_sheet(&sheet_rows, args.size, 2);
    write_png(&path, &sheet, w, h)?;
    println!(
        "wrote {} (rows: task x [clean, noise 0.05, irrelevant]; columns: {})",
        path.display(),
        CAMERA_NAMES.join(", ")
    );
    Ok(())
}

/// Mark each visible keypoint (u, v in [0, 1)) with a small square: red for the robot's,
/// blue for landmarks.
fn draw_keypoints(frame: &mut [u8], side: usize, points: &[(f64, f64, bool)]) {
    let r = (side / 42).max(1) as i64;
    for &(u, v, robot) in points {
        let colour = if robot { [230, 20, 20] } else { [20, 60, 230] };
        let (cx, cy) = ((u * side as f64) as i64, (v * side as f64) as i64);
        for y in cy - r..=cy + r {
            for x in cx - r..=cx + r {
                if (0..side as i64).contains(&x) && (0..side as i64).contains(&y) {
                    let k = (y as usize * side + x as usize) * 3;
                    frame[k..k + 3].copy_from_slice(&colour);
                }
            }
        }
    }
}

/// Tile square RGB frames into a grid with a white gap between them.
fn contact_sheet(rows: &[Vec<Vec<u8>>], side: usize, gap: usize) -> (usize, usize, Vec<u8>) {
    let cols = rows.iter().map(|r| r.len()).max().unwrap_or(0);
    let (w, h) = (cols * (side + gap) + gap, rows.len() * (side + gap) + gap);
    let mut out = vec![255u8; w * h * 3];
    for (r, row) in rows.iter().enumerate() {
        for (c, frame) in row.iter().enumerate() {
            let (x0, y0) = (gap + c * (side + gap), gap + r * (side + gap));
            for y in 0..side {
                let dst = ((y0 + y) * w + x0) * 3;
                out[dst..dst + side * 3].copy_from_slice(&frame[y * side * 3..(y + 1) * side * 3]);
            }
        }
    }
    (w, h, out)
}
