//! Transport part of `adrl bench`: the actor/learner exchange on its own, with echo
//! processes standing in for the actors (no physics, no networks), over the real protocol
//! module (iceoryx2 and, for remote actors, zenoh over loopback TCP) and, for comparison,
//! over Unix domain sockets carrying the same bytes.

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use adrl_common::protocol::remote::{ActorEndpoint, Admission, Auth, LearnerEndpoint, Tls};
use adrl_common::protocol::transport::{LocalActorEnds, LocalLearnerEnds};
use adrl_common::protocol::{
    self, ActorTransport, Control, ControlKind, LearnerTransport, PROTOCOL_VERSION, Received, StepHeader,
};
use anyhow::{Context, Result, bail};

use crate::bench::Measurement;

#[derive(clap::Args, Debug)]
pub struct EchoArgs {
    #[arg(long)]
    pub run_id: String,
    #[arg(long)]
    pub id: usize,
    #[arg(long)]
    pub frame_bytes: usize,
    #[arg(long, default_value_t = 50)]
    pub features: usize,
    /// Use this Unix socket instead of iceoryx2.
    #[arg(long)]
    pub uds: Option<String>,
    /// Use zenoh, connecting to this learner endpoint (tcp/HOST:PORT), instead of iceoryx2.
    #[arg(long)]
    pub zenoh: Option<String>,
}

/// A stand-in actor: answer every control with one frame-sized step message.
pub fn echo(a: EchoArgs) -> Result<()> {
    let frame = vec![7u8; a.frame_bytes];
    let features = vec![0.5f32; a.features];
    if let Some(path) = a.uds {
        let mut s = UnixStream::connect(&path).with_context(|| format!("connect {path}"))?;
        let mut ctrl = [0u8; 16];
        let mut msg = Vec::with_capacity(frame.len() + 4 * features.len() + 8);
        loop {
            if s.read_exact(&mut ctrl).is_err() {
                return Ok(());
            }
            let tick = u64::from_le_bytes(ctrl[..8].try_into().unwrap());
            if tick == u64::MAX {
                return Ok(());
            }
            msg.clear();
            msg.extend_from_slice(&tick.to_le_bytes());
            msg.extend_from_slice(&frame);
            for f in &features {
                msg.extend_from_slice(&f.to_le_bytes());
            }
            s.write_all(&(msg.len() as u32).to_le_bytes())?;
            s.write_all(&msg)?;
        }
    }
    // The protocol's own actor ends, as the actor process opens them.
    let link: Box<dyn ActorTransport> = match a.zenoh {
        Some(endpoint) => {
            let connect = Duration::from_secs(30);
            Box::new(ActorEndpoint::connect(&endpoint, None, &Auth::None, &Tls::None, &a.run_id, a.id, connect)?.0)
        }
        None => Box::new(LocalActorEnds::open(&a.run_id, a.id, frame.len() + 4 * features.len())?),
    };
    let mut param_version = 0;
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(120) {
        for c in link.receive_controls(Duration::from_millis(100))? {
            if c.kind == ControlKind::Shutdown {
                return Ok(());
            }
            if let Some((v, _)) = link.receive_params()? {
                param_version = v;
            }
            link.send_step(echo_header(a.id, &c, param_version), &frame, &features)?;
        }
    }
    Ok(())
}

/// The control of bench tick `tick`, addressed to everyone.
fn tick_control(tick: u64) -> Control {
    Control {
        version: PROTOCOL_VERSION,
        tick,
        expect_mask: u32::MAX,
        sent_at_ns: protocol::now_ns(),
        ..Default::default()
    }
}

/// An echo's answer to control `c`.
fn echo_header(id: usize, c: &Control, param_version: u64) -> StepHeader {
    StepHeader {
        version: PROTOCOL_VERSION,
        actor_id: id as u32,
        tick: c.tick,
        param_version,
        control_latency_ns: protocol::now_ns().saturating_sub(c.sent_at_ns),
        ..Default::default()
    }
}

fn spawn_echoes(n: usize, extra: &[String]) -> Result<Vec<Child>> {
    let exe = std::env::current_exe()?;
    (0..n)
        .map(|w| {
            let mut args = vec!["bench-echo".to_string(), "--id".into(), w.to_string()];
            args.extend(extra.iter().cloned());
            Command::new(&exe).args(&args).stdin(Stdio::null()).spawn().context("spawn echo")
        })
        .collect()
}

fn quantiles(mut v: Vec<f64>) -> (f64, f64, f64) {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    (at(0.5), at(0.99), at(0.0))
}

fn row(name: &str, unit: &str, v: Vec<f64>) -> Measurement {
    let (median, p99, min) = quantiles(v);
    let m = Measurement { section: "transport".into(), name: name.into(), unit: unit.into(), median, min, max: p99 };
    println!("{:<10} {:<44} {:>12.1} {:<14} [min {:.1}, p99 {:.1}]", m.section, m.name, m.median, m.unit, min, p99);
    m
}

/// Per-tick exchange with `n` echo actors over iceoryx2, then the same bytes over UDS and
/// over zenoh. (For these rows `max` holds the p99.)
pub fn run(n: usize, frame_bytes: usize, ticks: usize, blob_floats: usize) -> Result<Vec<Measurement>> {
    let mut out = iceoryx_rows(n, frame_bytes, ticks, blob_floats)?;
    out.push(uds_row(n, frame_bytes, ticks)?);
    out.extend(zenoh_rows(n, frame_bytes, ticks, blob_floats)?);
    Ok(out)
}

/// One bench tick's times: the round trip (us; -1 when an echo answered with a parameter
/// version below the one asked for) and each answer's one-way step and control latency.
struct TickTimes {
    round_trip: f64,
    one_way: Vec<f64>,
    control: Vec<f64>,
}

/// Tick `tick` with `n` echoes over the learner's end `link`; None if not every echo
/// answered within `patience`.
fn exchange(
    link: &mut dyn LearnerTransport,
    n: usize,
    tick: u64,
    want_version: Option<u64>,
    patience: Duration,
) -> Result<Option<TickTimes>> {
    let t0 = Instant::now();
    link.send_control(&tick_control(tick))?;
    let mut times = TickTimes { round_trip: 0.0, one_way: Vec::new(), control: Vec::new() };
    let mut outdated = false;
    while times.one_way.len() < n && !outdated {
        if t0.elapsed() > patience {
            return Ok(None);
        }
        link.wait(Duration::from_millis(20))?;
        link.drain(&mut |received| {
            if let Received::Step(h, _) = received
                && h.tick == tick
            {
                // Answered before the blob arrived: the caller asks again.
                outdated |= want_version.is_some_and(|v| h.param_version < v);
                times.one_way.push(protocol::now_ns().saturating_sub(h.sent_at_ns) as f64 / 1e3);
                times.control.push(h.control_latency_ns as f64 / 1e3);
            }
        })?;
    }
    times.round_trip = if outdated { -1.0 } else { t0.elapsed().as_secs_f64() * 1e6 };
    Ok(Some(times))
}

/// The exchange and the parameter broadcast over iceoryx2 (the local actors' path).
fn iceoryx_rows(n: usize, frame_bytes: usize, ticks: usize, blob_floats: usize) -> Result<Vec<Measurement>> {
    let run_id = format!("bench-transport-{}", std::process::id());
    let actors: Vec<usize> = (0..n).collect();
    let mut link = LocalLearnerEnds::open(&run_id, &actors, blob_floats)?;
    let extra = vec!["--run-id".to_string(), run_id.clone(), "--frame-bytes".into(), frame_bytes.to_string()];
    let mut children = spawn_echoes(n, &extra)?;
    let mut tick = 0u64;
    let exchange = |link: &mut LocalLearnerEnds, tick: u64, want_version: Option<u64>| {
        exchange(link, n, tick, want_version, Duration::from_secs(5))?
            .with_context(|| format!("echo actors did not answer tick {tick}"))
    };
    // Warm-up: connections are made lazily; wait until every echo answers.
    let t0 = Instant::now();
    loop {
        tick += 1;
        if exchange(&mut link, tick, None).is_ok() {
            break;
        }
        if t0.elapsed() > Duration::from_secs(30) {
            bail!("echo actors never answered");
        }
    }
    for _ in 0..50 {
        tick += 1;
        exchange(&mut link, tick, None)?;
    }
    let (mut rt, mut ow, mut cl) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..ticks {
        tick += 1;
        let t = exchange(&mut link, tick, None)?;
        rt.push(t.round_trip);
        ow.extend(t.one_way);
        cl.extend(t.control);
    }
    let kb = frame_bytes as f64 / 1024.0;
    let mut out = vec![
        row(&format!("iceoryx2 tick round trip, {n} views x {kb:.0} KB"), "us", rt),
        row(&format!("iceoryx2 actor->learner step, one way ({n} views)"), "us", ow),
        row(&format!("iceoryx2 learner->actor control, one way ({n} views)"), "us", cl),
    ];
    // Parameter broadcast: publish a blob to every actor, then a tick that must carry it.
    let blob = vec![0.25f32; blob_floats];
    let mut bc = Vec::new();
    for v in 1..=20u64 {
        let t0 = Instant::now();
        for w in 0..n {
            link.send_params(w, w, v, &blob)?;
        }
        loop {
            tick += 1;
            if exchange(&mut link, tick, Some(v))?.round_trip >= 0.0 {
                break;
            }
        }
        bc.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    out.push(row(&format!("iceoryx2 {:.1} MB blob to {n} actors + 1 tick", blob_floats as f64 * 4e-6), "ms", bc));
    let bye =
        Control { version: PROTOCOL_VERSION, kind: ControlKind::Shutdown, expect_mask: u32::MAX, ..Default::default() };
    let _ = link.send_control(&bye);
    for c in children.iter_mut() {
        let _ = c.wait();
    }
    drop(link);
    let _ = protocol::remove_run_files(&run_id);
    Ok(out)
}

/// The same exchange's round trip over Unix domain sockets.
fn uds_row(n: usize, frame_bytes: usize, ticks: usize) -> Result<Measurement> {
    let path = format!("/tmp/adrl-bench-{}.sock", std::process::id());
    let _ = std::fs::remove_file(&path);
    let server = UnixListener::bind(&path)?;
    let mut children = spawn_echoes(
        n,
        &[
            "--run-id".into(),
            "uds".into(),
            "--frame-bytes".into(),
            frame_bytes.to_string(),
            "--uds".into(),
            path.clone(),
        ],
    )?;
    let mut socks: Vec<UnixStream> = (0..n).map(|_| server.accept().map(|(s, _)| s)).collect::<std::io::Result<_>>()?;
    let mut buf = vec![0u8; frame_bytes + 4096];
    let mut uds_rt = Vec::new();
    for t in 0..(ticks + 50) as u64 {
        let t0 = Instant::now();
        for s in socks.iter_mut() {
            let mut msg = [0u8; 16];
            msg[..8].copy_from_slice(&t.to_le_bytes());
            s.write_all(&msg)?;
        }
        for s in socks.iter_mut() {
            let mut len = [0u8; 4];
            s.read_exact(&mut len)?;
            let len = u32::from_le_bytes(len) as usize;
            s.read_exact(&mut buf[..len])?;
        }
        if t >= 50 {
            uds_rt.push(t0.elapsed().as_secs_f64() * 1e6);
        }
    }
    for s in socks.iter_mut() {
        let mut msg = [0u8; 16];
        msg[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        let _ = s.write_all(&msg);
    }
    for c in children.iter_mut() {
        let _ = c.wait();
    }
    let _ = std::fs::remove_file(&path);
    let kb = frame_bytes as f64 / 1024.0;
    Ok(row(&format!("unix socket tick round trip, {n} views x {kb:.0} KB"), "us", uds_rt))
}

/// The same exchange and broadcast over zenoh on loopback TCP (the remote actors' path).
fn zenoh_rows(n: usize, frame_bytes: usize, ticks: usize, blob_floats: usize) -> Result<Vec<Measurement>> {
    let run_id = format!("bench-zenoh-{}", std::process::id());
    let endpoint = format!("tcp/127.0.0.1:{}", 20000 + std::process::id() % 20000);
    let all: Vec<usize> = (0..n).collect();
    let loopback = Admission { zenoh_config: None, auth: Auth::None, tls: Tls::None, insecure: false };
    let learner = LearnerEndpoint::open(&endpoint, &loopback, &run_id, n.max(1), String::new(), &all)?;
    let extra = [
        "--run-id".to_string(),
        run_id.clone(),
        "--frame-bytes".into(),
        frame_bytes.to_string(),
        "--zenoh".into(),
        endpoint.clone(),
    ];
    let mut children = spawn_echoes(n, &extra)?;
    let mut z = ZenohExchange { learner, n, tick: 0, lost: 0 };
    // Subscriptions propagate after the connection: tick until every echo answers.
    let t0 = Instant::now();
    while z.exchange(None, Duration::from_millis(500))?.is_none() {
        if t0.elapsed() > Duration::from_secs(30) {
            bail!("zenoh echo actors never answered");
        }
    }
    let rt = z.round_trips(ticks)?;
    let bc = z.broadcasts(blob_floats)?;
    if z.lost > 0 {
        println!("transport  zenoh: {} ticks unanswered within {PATIENCE:?} (a control dropped), retried", z.lost);
    }
    let bye =
        Control { version: PROTOCOL_VERSION, kind: ControlKind::Shutdown, expect_mask: u32::MAX, ..Default::default() };
    for _ in 0..3 {
        let _ = z.learner.send_control(&bye);
        std::thread::sleep(Duration::from_millis(20));
    }
    for c in children.iter_mut() {
        let _ = c.wait();
    }
    let kb = frame_bytes as f64 / 1024.0;
    Ok(vec![
        row(&format!("zenoh (tcp, loopback) tick round trip, {n} views x {kb:.0} KB"), "us", rt),
        row(
            &format!("zenoh (tcp, loopback) {:.1} MB blob to {n} actors + 1 tick", blob_floats as f64 * 4e-6),
            "ms",
            bc,
        ),
    ])
}

// Controls and blobs go out with CongestionControl::Drop (a hung remote actor must not
// stall the learner), so on a starved machine a control can be dropped behind a blob in
// the send queue and its tick never answered. The runtime masks such a tick by its
// deadline; the bench retries it under a new tick, leaves it out of the round trips, and
// says how many it retried.
const PATIENCE: Duration = Duration::from_secs(1);
const MAX_LOST: usize = 25;

/// The learner's side of the zenoh exchange with `n` echo actors.
struct ZenohExchange {
    learner: LearnerEndpoint,
    n: usize,
    tick: u64,
    /// Ticks left unanswered within `PATIENCE` so far.
    lost: usize,
}

impl ZenohExchange {
    /// One tick: its round trip (us), -1 if an echo answered with a parameter version
    /// below `want_version`, None if not every echo answered within `patience`.
    fn exchange(&mut self, want_version: Option<u64>, patience: Duration) -> Result<Option<f64>> {
        self.tick += 1;
        Ok(exchange(&mut self.learner, self.n, self.tick, want_version, patience)?.map(|t| t.round_trip))
    }

    fn lose(&mut self) -> Result<()> {
        self.lost += 1;
        if self.lost > MAX_LOST {
            bail!("zenoh echo actors left {MAX_LOST} ticks unanswered for {PATIENCE:?} each; is the machine starved?");
        }
        Ok(())
    }

    /// `ticks` round trips after 50 of warm-up (us).
    fn round_trips(&mut self, ticks: usize) -> Result<Vec<f64>> {
        let (mut rt, mut k) = (Vec::new(), 0);
        while k < ticks + 50 {
            match self.exchange(None, PATIENCE)? {
                Some(r) => {
                    if k >= 50 {
                        rt.push(r);
                    }
                    k += 1;
                }
                None => self.lose()?,
            }
        }
        Ok(rt)
    }

    /// 20 broadcasts of a blob to every echo, each until a tick carries it (ms).
    fn broadcasts(&mut self, blob_floats: usize) -> Result<Vec<f64>> {
        let blob = vec![0.25f32; blob_floats];
        let mut bc = Vec::new();
        for v in 1..=20u64 {
            let t0 = Instant::now();
            let send = |z: &Self| -> Result<()> {
                for w in 0..z.n {
                    z.learner.send_params(w, w, v, &blob)?;
                }
                Ok(())
            };
            send(self)?;
            // A dropped blob is replaced by the next broadcast in the runtime; here by a
            // resend after 50 ticks without it, its time counted in the row.
            let mut waited = 0;
            loop {
                match self.exchange(Some(v), PATIENCE)? {
                    Some(r) if r >= 0.0 => break,
                    Some(_) => waited += 1,
                    None => self.lose()?,
                }
                if waited == 50 {
                    send(self)?;
                    waited = 0;
                }
            }
            bc.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        Ok(bc)
    }
}
