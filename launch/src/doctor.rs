//! `adrl doctor`: what this build and machine can do, one line each, before a user spends
//! an hour on a run that cannot work here: libtorch and whether it has CUDA, MuJoCo, the
//! headless renderer, the cores, the matrix-product rate.

use std::time::Instant;

use adrl_common::config::{Config, Observation};
use adrl_common::envs::MultiViewEnv;
use adrl_learner::device::{CUDA_BUILD_HINT, TorchBuild};
use anyhow::Result;

pub fn run() -> Result<()> {
    let torch = TorchBuild::detect();
    println!("torch     {}", torch.summary());
    if let Some(dir) = &torch.lib_dir {
        println!("          loaded from {dir}");
    }
    if torch.cuda_linked {
        let use_it = if torch.devices > 0 {
            "net.device = \"cuda\" trains on GPU 0"
        } else {
            "net.device = \"cuda\" is refused here"
        };
        println!("          {use_it}");
    } else {
        println!("          net.device = \"cuda\" is refused; {CUDA_BUILD_HINT}");
    }
    println!("blas      {}", crate::mkl_dispatch::summary());
    println!("mujoco    {}", adrl_common::envs::mujoco_version());
    println!("rendering {}", rendering());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    println!("cpu       {cores} cores available to this process");
    Ok(())
}

/// Headless rendering works if one hopper frame renders: the backend and what a frame costs,
/// or the error (pixel observations need it; keypoints and state do not).
fn rendering() -> String {
    let mut cfg = Config::default();
    cfg.env.observation = Observation::Pixels;
    let t0 = Instant::now();
    let frame = MultiViewEnv::new(&cfg, &[0]).and_then(|mut env| {
        env.reset(1)?;
        let t = Instant::now();
        env.step(&vec![0.0; env.action_dim()])?;
        let step = t.elapsed();
        let lit = env.frame(0).iter().filter(|&&b| b > 0).count();
        Ok((step, lit, env.frame(0).len()))
    });
    match frame {
        Ok((step, lit, _)) if lit > 0 => format!(
            "headless EGL works: a {}x{} frame of {} in {:.1} ms (start-up {:.1} s)",
            cfg.env.frame_size,
            cfg.env.frame_size,
            cfg.env.task.name(),
            step.as_secs_f64() * 1e3,
            t0.elapsed().as_secs_f64()
        ),
        Ok((_, _, len)) => {
            format!("headless EGL rendered a black frame ({len} bytes): check the Mesa drivers (libgl1-mesa-dri)")
        }
        Err(e) => format!(
            "headless EGL failed: {e:#} (pixel views need it: apt install libegl1 libegl-mesa0 libgl1-mesa-dri)"
        ),
    }
}
