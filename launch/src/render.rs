//! `adrl render`: one PNG per camera of a task (and one per perturbation), for a person to look at.

use std::path::PathBuf;

use adrl_common::config::{Config, MAX_VIEWS, Task};
use adrl_common::envs::frames::write_png;
use adrl_common::envs::{MultiViewEnv, camera_names};
use anyhow::{Context, Result};

#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// hopper-stairs, walker-wall, ant-maze, car-track (also writes its six tracks from
    /// above) or hopper; "all" renders the paper's four tasks.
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
    /// What to draw: the frames, or each camera's keypoints over its frame.
    #[arg(long, value_enum, default_value_t = Drawn::Pixels)]
    pub observation: Drawn,
}

/// `adrl render --observation`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Drawn {
    /// The frames the pixel actors observe.
    Pixels,
    /// Each camera's keypoints drawn over its frame (robot red, landmarks blue), to check
    /// the projection by eye.
    Keypoints,
}

pub fn run(args: RenderArgs) -> Result<()> {
    let keypoints = args.observation == Drawn::Keypoints;
    let tasks: Vec<Task> = if args.task == "all" {
        Task::PAPER.to_vec()
    } else {
        vec![Task::parse(&args.task).map_err(anyhow::Error::msg)?]
    };
    std::fs::create_dir_all(&args.out).with_context(|| format!("cannot create {}", args.out.display()))?;
    // One contact sheet too: a row per task and variant, a column per camera.
    let mut sheet_rows: Vec<Vec<Vec<u8>>> = Vec::new();
    for &task in &tasks {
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
            for (i, name) in env.scene().camera_names().iter().enumerate() {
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
    if tasks.contains(&Task::CarTrack) {
        // The six tracks from above: the images the road is drawn with.
        for (i, (png, r)) in adrl_common::envs::car::all_textures().iter().enumerate() {
            let role = if i == adrl_common::envs::car::TEST_TRACK { "test" } else { "training" };
            let path = args.out.join(format!("car-track-track{i}.png"));
            std::fs::write(&path, png).with_context(|| format!("cannot write {}", path.display()))?;
            let t = &adrl_common::envs::car::all_tracks()[i];
            println!(
                "wrote {} ({role} track: {:.0} m long, {:.1} m wide, {:.0} x {:.0} m)",
                path.display(),
                t.length,
                t.width,
                r[2] - r[0],
                r[3] - r[1]
            );
        }
    }
    if tasks.contains(&Task::CarTrack) {
        let path = args.out.join("car-track-tracks.png");
        let (w, h, sheet) = tracks_sheet(240)?;
        write_png(&path, &sheet, w, h)?;
        println!("wrote {} (tracks 0-4 train, 5 tests; left to right, top to bottom; same scale)", path.display());
    }
    let path = args.out.join(if keypoints { "contact-sheet-keypoints.png" } else { "contact-sheet.png" });
    let (w, h, sheet) = contact_sheet(&sheet_rows, args.size, 2);
    write_png(&path, &sheet, w, h)?;
    println!(
        "wrote {} (rows: task x [clean, noise 0.05, irrelevant]; columns: the task's cameras 0-3, {})",
        path.display(),
        tasks.iter().map(|&t| format!("{}: {}", t.name(), camera_names(t).join(", "))).collect::<Vec<_>>().join("; ")
    );
    Ok(())
}

/// The six tracks' images side by side, 3 x 2 cells of `cell` pixels, all at the scale of
/// the largest (nearest-pixel downsampling).
fn tracks_sheet(cell: usize) -> Result<(usize, usize, Vec<u8>)> {
    let textures = adrl_common::envs::car::all_textures();
    let decoded: Vec<(usize, usize, Vec<u8>)> = textures
        .iter()
        .map(|(png, _)| {
            let mut dec = png::Decoder::new(std::io::Cursor::new(png.as_slice())).read_info()?;
            let mut buf = vec![0; dec.output_buffer_size().unwrap_or(0)];
            let info = dec.next_frame(&mut buf)?;
            buf.truncate(info.buffer_size());
            Ok((info.width as usize, info.height as usize, buf))
        })
        .collect::<Result<_>>()?;
    let biggest = decoded.iter().map(|(w, h, _)| (*w).max(*h)).max().unwrap_or(1);
    let scale = biggest as f64 / cell as f64;
    let gap = 4;
    let (w, h) = (3 * (cell + gap) + gap, 2 * (cell + gap) + gap);
    let mut out = vec![255u8; w * h * 3];
    for (k, (tw, th, img)) in decoded.iter().enumerate() {
        let (x0, y0) = (gap + (k % 3) * (cell + gap), gap + (k / 3) * (cell + gap));
        for y in 0..cell {
            for x in 0..cell {
                let (sx, sy) = ((x as f64 * scale) as usize, (y as f64 * scale) as usize);
                if sx < *tw && sy < *th {
                    let (d, s) = (((y0 + y) * w + x0 + x) * 3, (sy * tw + sx) * 3);
                    out[d..d + 3].copy_from_slice(&img[s..s + 3]);
                }
            }
        }
    }
    Ok((w, h, out))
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
