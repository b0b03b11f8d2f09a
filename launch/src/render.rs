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
}

pub fn run(args: RenderArgs) -> Result<()> {
    let tasks: Vec<Task> = if args.task == "all" {
        Task::ALL.to_vec()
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
            for (i, name) in CAMERA_NAMES.iter().enumerate() {
                let path = args.out.join(format!("{}-{name}{suffix}.png", task.name()));
                write_png(&path, env.frame(i), args.size, args.size)?;
                println!("wrote {}", path.display());
            }
            sheet_rows.push((0..MAX_VIEWS).map(|i| env.frame(i).to_vec()).collect());
        }
    }
    let path = args.out.join("contact-sheet.png");
    let (w, h, sheet) = contact_sheet(&sheet_rows, args.size, 2);
    write_png(&path, &sheet, w, h)?;
    println!(
        "wrote {} (rows: task x [clean, noise 0.05, irrelevant]; columns: {})",
        path.display(),
        CAMERA_NAMES.join(", ")
    );
    Ok(())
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
