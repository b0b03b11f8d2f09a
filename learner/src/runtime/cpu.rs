//! Where the machine's CPU went between two progress lines: how busy all cores were, and how
//! much of it this learner took, split into the tick loop's thread and the rest (the
//! training thread and libtorch's threads). With the rates of the same line this says per
//! tick what the parts cost inside a training, which the benchmark sets against the parts
//! measured alone (docs/bench.md).
//!
//! Linux only (`/proc/stat`, `getrusage`, the thread CPU clock); elsewhere the figures are
//! absent, never made up.

use std::time::Duration;

/// CPU counters at one moment.
#[derive(Clone, Copy, Debug)]
pub struct CpuMark {
    /// All cores together, from `/proc/stat`: (busy, total) in clock ticks.
    machine: Option<MachineTicks>,
    /// User + system time of this process (every thread).
    process: Option<Duration>,
    /// CPU time of the calling thread: the tick loop's when the window is its own.
    thread: Option<Duration>,
}

pub use crate::records::CpuShares;

impl CpuMark {
    pub fn now() -> CpuMark {
        CpuMark { machine: machine_ticks(), process: process_time(), thread: adrl_common::profile::thread_cpu_time() }
    }

    /// The shares used from `self` to `later` over `wall`.
    pub fn shares_until(&self, later: &CpuMark, wall: Duration) -> CpuShares {
        let wall = wall.as_secs_f64().max(1e-9);
        let per_wall =
            |a: Option<Duration>, b: Option<Duration>| a.zip(b).map(|(a, b)| b.saturating_sub(a).as_secs_f64() / wall);
        CpuShares {
            cores: later
                .machine
                .map(|m| m.cores)
                .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
            machine_busy: self.machine_share(later, |m| m.busy),
            steal: self.machine_share(later, |m| m.steal),
            learner: per_wall(self.process, later.process),
            tick_loop: per_wall(self.thread, later.thread),
        }
    }
}

impl CpuMark {
    /// The share of all cores' ticks from `self` to `later` that `part` counts.
    fn machine_share(&self, later: &CpuMark, part: fn(&MachineTicks) -> u64) -> Option<f64> {
        self.machine.zip(later.machine).and_then(|(a, b)| {
            let total = b.total.saturating_sub(a.total);
            (total > 0).then(|| part(&b).saturating_sub(part(&a)) as f64 / total as f64)
        })
    }
}

/// `/proc/stat`'s counters of all cores together, and how many cores they add up.
#[derive(Clone, Copy, Debug, PartialEq)]
struct MachineTicks {
    busy: u64,
    steal: u64,
    total: u64,
    cores: usize,
}

/// The first line of `/proc/stat`: `cpu user nice system idle iowait irq softirq steal ...`;
/// idle and iowait are the idle part. The `cpuN` lines after it count the cores.
fn parse_proc_stat(text: &str) -> Option<MachineTicks> {
    let line = text.lines().next()?;
    let mut fields = line.split_whitespace();
    if fields.next()? != "cpu" {
        return None;
    }
    // guest and guest_nice are already inside user and nice.
    let v: Vec<u64> = fields.take(8).map(|f| f.parse().ok()).collect::<Option<_>>()?;
    if v.len() < 5 {
        return None;
    }
    let total: u64 = v.iter().sum();
    let idle = v[3] + v[4];
    let cores = text
        .lines()
        .skip(1)
        .filter(|l| l.strip_prefix("cpu").is_some_and(|n| n.starts_with(|c: char| c.is_ascii_digit())))
        .count()
        .max(1);
    Some(MachineTicks { busy: total - idle, steal: v.get(7).copied().unwrap_or(0), total, cores })
}

fn machine_ticks() -> Option<MachineTicks> {
    parse_proc_stat(&std::fs::read_to_string("/proc/stat").ok()?)
}

fn timeval(t: libc::timeval) -> Duration {
    Duration::from_secs(t.tv_sec.max(0) as u64) + Duration::from_micros(t.tv_usec.max(0) as u64)
}

fn process_time() -> Option<Duration> {
    // SAFETY: getrusage writes one struct we own; no pointers are kept.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    (unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) } == 0).then(|| timeval(u.ru_utime) + timeval(u.ru_stime))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn proc_stat_busy_excludes_idle_and_iowait() {
        let text =
            "cpu  100 5 50 800 20 3 2 40 0 0\ncpu0 50 2 25 400 10 1 1 20 0 0\ncpu1 50 3 25 400 10 2 1 20 0 0\nintr 7\n";
        assert_eq!(parse_proc_stat(text), Some(MachineTicks { busy: 200, steal: 40, total: 1020, cores: 2 }));
        // A kernel without the steal column (before 2.6.11) counts none.
        assert_eq!(parse_proc_stat("cpu 1 2 3 4 5\ncpu0 1 2 3 4 5\n").map(|m| m.steal), Some(0));
        assert_eq!(parse_proc_stat("intr 1 2 3\n"), None);
        assert_eq!(parse_proc_stat("cpu 1 2\n"), None);
    }

    #[test]
    fn a_spinning_thread_shows_as_about_one_core_of_its_process() {
        let a = CpuMark::now();
        let start = std::time::Instant::now();
        let mut x = 0u64;
        while start.elapsed() < Duration::from_millis(200) {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
        let s = a.shares_until(&CpuMark::now(), start.elapsed());
        let tick_loop = s.tick_loop.expect("thread clock on Linux");
        let learner = s.learner.expect("getrusage on Linux");
        // A loaded machine may take some of the 200 ms from this thread; it never gives more.
        assert!(tick_loop > 0.2 && tick_loop < 1.05, "{s:?}");
        assert!(learner + 0.02 >= tick_loop, "{s:?}");
        let busy = s.machine_busy.expect("/proc/stat on Linux");
        assert!((0.0..=1.0).contains(&busy), "{s:?}");
        let steal = s.steal.expect("/proc/stat on Linux");
        assert!((0.0..=busy).contains(&steal), "{s:?}");
    }
}
