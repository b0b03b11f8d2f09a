//! What a thread's work costs, phase by phase: CPU time from the thread's own clock (what
//! the work took of a core) beside wall time (what it took, preemptions included), and how
//! often the thread was preempted. The actors profile their steps with it, so that a
//! training shows which part of a step costs more inside the system than alone
//! (docs/bench.md).
//!
//! Linux only (the thread CPU clock, `getrusage(RUSAGE_THREAD)`); elsewhere the CPU figures
//! are absent, never made up.

use std::time::{Duration, Instant};

/// CPU time of the calling thread.
pub fn thread_cpu_time() -> Option<Duration> {
    // SAFETY: clock_gettime writes one struct we own.
    let mut t: libc::timespec = unsafe { std::mem::zeroed() };
    (unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) } == 0)
        .then(|| Duration::new(t.tv_sec.max(0) as u64, t.tv_nsec.clamp(0, 999_999_999) as u32))
}

/// How many times the calling thread was preempted (involuntary context switches).
pub fn thread_preemptions() -> Option<u64> {
    // SAFETY: getrusage writes one struct we own; no pointers are kept.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    (unsafe { libc::getrusage(libc::RUSAGE_THREAD, &mut u) } == 0).then_some(u.ru_nivcsw.max(0) as u64)
}

/// The accumulated cost of one phase.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PhaseCost {
    pub cpu: Duration,
    pub wall: Duration,
    /// Times the phase ran.
    pub count: u64,
}

impl PhaseCost {
    /// Add what the work since `since` cost.
    pub fn add_since(&mut self, since: &Stopwatch) {
        let (cpu, wall) = since.elapsed();
        self.cpu += cpu;
        self.wall += wall;
        self.count += 1;
    }

    /// Run `f` and add its cost.
    pub fn time<T>(&mut self, f: impl FnOnce() -> T) -> T {
        let s = Stopwatch::start();
        let out = f();
        self.add_since(&s);
        out
    }

    /// `self` less `part` (a phase nested inside it), never below zero.
    pub fn less(&self, part: &PhaseCost) -> PhaseCost {
        PhaseCost {
            cpu: self.cpu.saturating_sub(part.cpu),
            wall: self.wall.saturating_sub(part.wall),
            count: self.count,
        }
    }
}

/// A start mark on the calling thread's CPU clock and the wall clock.
pub struct Stopwatch {
    cpu: Option<Duration>,
    wall: Instant,
}

impl Stopwatch {
    /// The wall clock is read first here and last in `elapsed`, so the CPU clock's interval
    /// lies inside the wall clock's and CPU time never exceeds wall time (read the other way
    /// round, the first clock read was CPU counted outside the wall interval).
    pub fn start() -> Stopwatch {
        let wall = Instant::now();
        Stopwatch { cpu: thread_cpu_time(), wall }
    }

    /// (CPU, wall) since the start; CPU is zero where the thread clock is missing.
    pub fn elapsed(&self) -> (Duration, Duration) {
        let cpu = self.cpu.zip(thread_cpu_time()).map_or(Duration::ZERO, |(a, b)| b.saturating_sub(a));
        let wall = self.wall.elapsed();
        (cpu, wall)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_busy_phase_costs_cpu_and_a_sleeping_one_only_wall() {
        let (mut busy, mut asleep) = (PhaseCost::default(), PhaseCost::default());
        // Busy until the thread itself has used 20 ms of CPU (however loaded the machine is,
        // and it may be: wall time would only bound what the thread got).
        busy.time(|| {
            // Read inside the timed closure, after its stopwatch started: what the
            // stopwatch measures then includes all 20 ms.
            let start = thread_cpu_time().expect("thread CPU time on Linux");
            let mut x = 0u64;
            while thread_cpu_time().unwrap() - start < Duration::from_millis(20) {
                for _ in 0..1000 {
                    x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
                }
            }
        });
        asleep.time(|| std::thread::sleep(Duration::from_millis(50)));
        assert_eq!((busy.count, asleep.count), (1, 1));
        assert!(busy.cpu >= Duration::from_millis(20) && busy.cpu <= busy.wall, "{busy:?}");
        assert!(asleep.wall >= Duration::from_millis(50) && asleep.cpu < Duration::from_millis(5), "{asleep:?}");
        let rest = busy.less(&asleep);
        assert_eq!(rest.cpu, busy.cpu.saturating_sub(asleep.cpu));
        assert!(thread_preemptions().is_some());
    }
}
