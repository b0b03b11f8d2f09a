//! The training thread: the method's updates run beside the tick loop.
//!
//! After each tick the loop hands the due updates to this thread and goes on. It touches
//! the method again only after `Learner::settle` (the thread is done and the replies kept
//! back meanwhile are stored), with one exception: in an independent stage the method
//! declares steady (`Method::steady_until`), the loop goes on sending ticks with a snapshot
//! of the exploration levels and keeps the replies back, for at most `window` ticks (one
//! update's worth of `ddpg.updates_per_tick`). So an update that takes longer than a tick
//! spreads over the ticks around it instead of stretching one, no update trains on data
//! more than `window` ticks old, and the number of updates per tick is what the config says.

use std::sync::mpsc;
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow};
use rand::rngs::StdRng;
use tch::Device;

use crate::algorithms::{Method, TrainContext};

/// The method and the random stream its updates and lockstep actions draw from: whoever
/// holds the lock may use both.
pub struct Trainee {
    pub method: Box<dyn Method>,
    pub rng: StdRng,
}

pub type SharedTrainee = Arc<Mutex<Trainee>>;

/// The method, for whoever may use it now (the tick loop after settling, or the thread).
pub fn lock(t: &SharedTrainee) -> Result<MutexGuard<'_, Trainee>> {
    t.lock().map_err(|_| anyhow!("the training thread failed while it held the method (see its message above)"))
}

/// What an independent stage looks like while an update runs: the next ticks' controls
/// come from here.
#[derive(Debug, Clone)]
pub struct Steady {
    /// The environment step before which the method's stage and eps stay as they are.
    pub until: u64,
    pub eps: Vec<f64>,
}

/// Ticks of an update's worth at `updates_per_tick` (1 at one update per tick or more).
pub fn window(updates_per_tick: f64) -> u64 {
    if updates_per_tick > 0.0 { (1.0 / updates_per_tick).ceil().max(1.0) as u64 } else { 1 }
}

struct Job {
    ticks: u64,
    updates_before: u64,
    param_every: u64,
}

/// A finished job: updates made, and the workers' parameter blobs where the update count
/// passed a multiple of `runtime.param_every_updates` (copied right after the updates).
pub struct Trained {
    pub updates: u64,
    pub blobs: Option<Vec<(usize, Vec<f32>)>>,
    /// How long the thread trained (and copied the blobs).
    pub took: Duration,
    /// How long the tick loop waited for it.
    pub waited: Duration,
}

pub struct TrainingThread {
    jobs: Option<mpsc::Sender<Job>>,
    done: mpsc::Receiver<Result<Trained>>,
    handle: Option<JoinHandle<()>>,
    in_flight: bool,
}

impl TrainingThread {
    /// `threads`: libtorch's intra-op threads (`net.intra_op_threads()`), set again on this
    /// thread, which also flushes denormals (both are per-thread settings).
    pub fn spawn(trainee: SharedTrainee, device: Device, threads: i32) -> Result<TrainingThread> {
        let (jobs, job_rx) = mpsc::channel::<Job>();
        let (done_tx, done) = mpsc::channel();
        let handle = std::thread::Builder::new()
            .name("adrl-training".into())
            .spawn(move || {
                adrl_common::nets::flush_denormals();
                tch::set_num_threads(threads);
                for job in job_rx {
                    if done_tx.send(train(&trainee, device, &job)).is_err() {
                        break;
                    }
                }
            })
            .context("cannot start the training thread")?;
        Ok(TrainingThread { jobs: Some(jobs), done, handle: Some(handle), in_flight: false })
    }

    pub fn in_flight(&self) -> bool {
        self.in_flight
    }

    /// Train for `ticks` ticks; `updates_before` and `param_every` decide the broadcast.
    pub fn start(&mut self, ticks: u64, updates_before: u64, param_every: u64) -> Result<()> {
        debug_assert!(!self.in_flight, "one job at a time");
        let jobs = self.jobs.as_ref().context("the training thread is stopped")?;
        if jobs.send(Job { ticks, updates_before, param_every }).is_err() {
            return Err(self.failure());
        }
        self.in_flight = true;
        Ok(())
    }

    /// The job in flight once it is done (waiting for it with `wait`); None when there is
    /// none, or it still runs and `wait` is false.
    pub fn finish(&mut self, wait: bool) -> Result<Option<Trained>> {
        if !self.in_flight {
            return Ok(None);
        }
        let t0 = Instant::now();
        let got = if wait {
            self.done.recv().map_err(|_| ())
        } else {
            match self.done.try_recv() {
                Ok(r) => Ok(r),
                Err(mpsc::TryRecvError::Empty) => return Ok(None),
                Err(mpsc::TryRecvError::Disconnected) => Err(()),
            }
        };
        self.in_flight = false;
        match got {
            Ok(r) => r.map(|t| Some(Trained { waited: t0.elapsed(), ..t })),
            Err(()) => Err(self.failure()),
        }
    }

    /// Why the thread is gone: its panic message.
    fn failure(&mut self) -> anyhow::Error {
        let why = match self.handle.take().map(|h| h.join()) {
            Some(Err(p)) => {
                p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            }
            _ => None,
        };
        anyhow!("the training thread stopped: {}", why.unwrap_or_else(|| "no message".into()))
    }
}

impl Drop for TrainingThread {
    fn drop(&mut self) {
        self.jobs = None; // ends the thread's loop
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

fn train(trainee: &SharedTrainee, device: Device, job: &Job) -> Result<Trained> {
    let t0 = Instant::now();
    let mut t = lock(trainee)?;
    let Trainee { method, rng } = &mut *t;
    let updates = method.train(&mut TrainContext { rng, device, ticks: job.ticks })?;
    let every = job.param_every.max(1);
    let crossed = (job.updates_before + updates) / every > job.updates_before / every;
    let blobs = crossed.then(|| method.worker_params());
    Ok(Trained { updates, blobs, took: t0.elapsed(), waited: Duration::ZERO })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_window_is_one_update_worth_of_ticks() {
        assert_eq!(window(1.0), 1);
        assert_eq!(window(2.0), 1);
        assert_eq!(window(0.5), 2);
        assert_eq!(window(0.3), 4);
        assert_eq!(window(0.0), 1);
    }
}
