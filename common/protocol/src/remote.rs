//! The same protocol over zenoh (TCP only), for actors on other hosts.
//!
//! iceoryx2 stops at one host; zenoh carries the same messages between hosts. The layouts
//! are the ones above (`Control`, `StepHeader`, `ParamHeader`), encoded with bincode, and
//! the semantics are the same:
//! - `adrl/<run>/steps`: actor -> learner, one `StepHeader` + payload per tick, reliable
//!   and blocking under congestion (nothing an actor sends is dropped);
//! - `adrl/<run>/control`: learner -> actors, dropping under congestion (a hung remote
//!   actor never stalls the learner; the deadline masks it);
//! - `adrl/<run>/params/<w>`: learner -> actor w, newest only, dropping under congestion
//!   too; a late joiner asks the learner's queryable on the same key for the newest blob
//!   (iceoryx2's history 1);
//! - `adrl/<run>/config`: the learner's queryable answers with the run's config (TOML), so a
//!   remote actor needs nothing but the endpoint, the run id and its view.
//!
//! A message is [u32 LE header length | bincode header | payload]; anything that does not
//! decode is rejected and counted like a foreign iceoryx2 sample.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Result, anyhow, bail};
use serde::Serialize;
use serde::de::DeserializeOwned;
use zenoh::Wait;
use zenoh::handlers::{FifoChannelHandler, RingChannelHandler};
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::query::Queryable;
use zenoh::sample::Sample;

use super::transport::{ActorTransport, LearnerTransport, Received, Via};
use super::{Control, PROTOCOL_VERSION, ParamHeader, StepHeader, now_ns};

/// Steps the learner's subscriber buffers (all remote actors together) before zenoh's
/// own flow control holds the senders back.
const STEP_QUEUE: usize = 1024;

fn zerr(what: &'static str) -> impl FnOnce(zenoh::Error) -> anyhow::Error {
    move |e| anyhow!("zenoh: {what}: {e}")
}

fn bincode_config() -> impl bincode::config::Config {
    bincode::config::standard().with_fixed_int_encoding()
}

/// Key of `what` in run `run_id`.
pub fn key(run_id: &str, what: &str) -> String {
    format!("adrl/{run_id}/{what}")
}

pub use adrl_config::check_endpoint;

/// TLS on a zenoh session (a `tls/HOST:PORT` endpoint): the learner presents a certificate,
/// an actor checks it against the CA that signed it. It encrypts and authenticates the
/// learner; the actors are still authenticated by their credentials.
#[derive(Debug, Clone, PartialEq, Default)]
pub enum Tls {
    #[default]
    None,
    Listen {
        certificate: PathBuf,
        private_key: PathBuf,
    },
    Connect {
        root_ca: PathBuf,
    },
}

impl Tls {
    /// The learner's, from `runtime.tls_certificate` and `runtime.tls_private_key`.
    pub fn of(runtime: &adrl_config::RuntimeConfig) -> Tls {
        match (&runtime.tls_certificate, &runtime.tls_private_key) {
            (Some(c), Some(k)) => Tls::Listen { certificate: c.clone(), private_key: k.clone() },
            _ => Tls::None,
        }
    }

    /// An actor's: `--tls-root-ca`, which a tls/ endpoint needs unless the user's zenoh
    /// config file gives it.
    pub fn actor(endpoint: &str, root_ca: Option<&Path>, zenoh_config: Option<&Path>) -> Result<Tls> {
        match root_ca {
            Some(f) if !endpoint.starts_with("tls/") => {
                bail!("--tls-root-ca {} is for a tls/HOST:PORT learner; {endpoint} is not one", f.display())
            }
            Some(f) => Ok(Tls::Connect { root_ca: f.to_path_buf() }),
            None if endpoint.starts_with("tls/") && zenoh_config.is_none() => bail!(
                "--connect {endpoint} is encrypted: give --tls-root-ca FILE (the PEM of the CA that signed the learner's certificate)"
            ),
            None => Ok(Tls::None),
        }
    }

    fn settings(&self) -> Result<Vec<(&'static str, String)>> {
        let readable = |what: &str, f: &Path| -> Result<String> {
            std::fs::metadata(f)
                .map_err(|e| anyhow!("{what} {} cannot be read ({e}); give an existing PEM file", f.display()))?;
            Ok(serde_json::to_string(f)?)
        };
        Ok(match self {
            Tls::None => vec![],
            Tls::Listen { certificate, private_key } => vec![
                ("transport/link/tls/listen_certificate", readable("runtime.tls_certificate", certificate)?),
                ("transport/link/tls/listen_private_key", readable("runtime.tls_private_key", private_key)?),
            ],
            Tls::Connect { root_ca } => {
                vec![("transport/link/tls/root_ca_certificate", readable("--tls-root-ca", root_ca)?)]
            }
        })
    }
}

/// One encoded message: [u32 LE header length | bincode header | payload].
pub fn encode<H: Serialize>(header: &H, payload: &[&[u8]]) -> Vec<u8> {
    let h = bincode::serde::encode_to_vec(header, bincode_config()).expect("protocol headers always encode");
    let mut out = Vec::with_capacity(4 + h.len() + payload.iter().map(|p| p.len()).sum::<usize>());
    out.extend_from_slice(&(h.len() as u32).to_le_bytes());
    out.extend_from_slice(&h);
    for p in payload {
        out.extend_from_slice(p);
    }
    out
}

/// The header and payload of a message, or None when it is not one of ours.
pub fn decode<H: DeserializeOwned>(bytes: &[u8]) -> Option<(H, &[u8])> {
    let len = u32::from_le_bytes(bytes.get(..4)?.try_into().ok()?) as usize;
    let body = bytes.get(4..4usize.checked_add(len)?)?;
    let (h, used) = bincode::serde::decode_from_slice::<H, _>(body, bincode_config()).ok()?;
    (used == len).then(|| (h, &bytes[4 + len..]))
}

/// A step message with its frame and features (f32 LE), as `send_step` lays it out.
pub fn encode_step(header: StepHeader, frame: &[u8], features: &[f32]) -> Vec<u8> {
    let h = StepHeader {
        frame_len: frame.len() as u32,
        feature_len: features.len() as u32,
        sent_at_ns: now_ns(),
        ..header
    };
    encode(&h, &[frame, super::bytemuck_cast(features)])
}

/// The environment variable naming the credentials file of remote actors' authentication
/// (zenoh's user/password): for the learner a dictionary, one `user:password` per line
/// (every actor it admits); for an actor its own `user:password` (the first line). Read
/// from the environment or the command line, never from the run's config, which the
/// learner serves to every actor.
pub const CREDENTIALS_ENV: &str = "ADRL_ZENOH_CREDENTIALS";

/// Who authenticates how on a zenoh session.
#[derive(Debug, Clone, PartialEq)]
pub enum Auth {
    /// No user/password of ours (the user's zenoh config file may still set some).
    None,
    /// The learner: admit the `user:password` lines of this file.
    Dictionary(std::path::PathBuf),
    /// An actor: present these.
    User { user: String, password: String },
}

impl Auth {
    /// The credentials file: `--credentials FILE` if given, else `$ADRL_ZENOH_CREDENTIALS`.
    pub fn credentials_file(given: Option<&Path>) -> Option<std::path::PathBuf> {
        given.map(Path::to_path_buf).or_else(|| std::env::var_os(CREDENTIALS_ENV).map(Into::into))
    }

    /// The learner's side: the dictionary file, checked to hold at least one `user:password`.
    pub fn learner(file: Option<&Path>) -> Result<Auth> {
        let Some(f) = Self::credentials_file(file) else { return Ok(Auth::None) };
        let entries = read_credentials(&f)?;
        if entries.is_empty() {
            bail!("credentials file {} has no user:password line; write one per actor it admits", f.display());
        }
        Ok(Auth::Dictionary(f))
    }

    /// An actor's side: the first `user:password` of the file.
    pub fn actor(file: Option<&Path>) -> Result<Auth> {
        let Some(f) = Self::credentials_file(file) else { return Ok(Auth::None) };
        let (user, password) = read_credentials(&f)?.into_iter().next().ok_or_else(|| {
            anyhow!("credentials file {} has no user:password line; write this actor's on the first line", f.display())
        })?;
        Ok(Auth::User { user, password })
    }
}

/// How a learner's session admits peers: the user's zenoh config file (TLS, interfaces),
/// our authentication, and whether listening off this host unauthenticated is intended
/// (`runtime.insecure`).
pub struct Admission<'a> {
    pub zenoh_config: Option<&'a Path>,
    pub auth: Auth,
    pub tls: Tls,
    pub insecure: bool,
}

impl Admission<'_> {
    /// The learner's admission for `runtime` (credentials from the environment).
    pub fn of(runtime: &adrl_config::RuntimeConfig) -> Result<Admission<'_>> {
        Ok(Admission {
            zenoh_config: runtime.zenoh_config.as_deref(),
            auth: Auth::learner(None)?,
            tls: Tls::of(runtime),
            insecure: runtime.insecure,
        })
    }

    /// Refuse to listen on `endpoint` where other hosts can reach it and nothing would
    /// authenticate them: no credentials, no authentication or TLS in the user's zenoh
    /// file, and `runtime.insecure` not set. Returns the session config otherwise.
    pub fn check(&self, endpoint: &str) -> Result<zenoh::Config> {
        check_endpoint(endpoint).map_err(|e| anyhow!("runtime.listen: {e}"))?;
        let c = session_config(self.zenoh_config, "peer", &[endpoint], &[], &self.auth, &self.tls)?;
        if !is_loopback(endpoint) && !self.insecure && self.auth == Auth::None && !file_secures(&c) {
            bail!(
                "runtime.listen = \"{endpoint}\" is reachable from the network and nothing authenticates the actors: give credentials ({CREDENTIALS_ENV}=FILE, one user:password per remote actor) or set runtime.insecure = true"
            );
        }
        Ok(c)
    }
}

/// The `user:password` lines of a credentials file (blank lines and `#` comments skipped).
fn read_credentials(f: &Path) -> Result<Vec<(String, String)>> {
    let text = std::fs::read_to_string(f)
        .map_err(|e| anyhow!("cannot read credentials file {} ({e}); give an existing file", f.display()))?;
    text.lines()
        .map(str::trim)
        .enumerate()
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
        .map(|(i, l)| match l.split_once(':') {
            Some((u, p)) if !u.is_empty() && !p.is_empty() => Ok((u.to_string(), p.to_string())),
            _ => Err(anyhow!("credentials file {} line {}: write user:password", f.display(), i + 1)),
        })
        .collect()
}

/// Whether `endpoint`'s host is this host's loopback (nothing off the host can reach it).
pub fn is_loopback(endpoint: &str) -> bool {
    let addr = endpoint.strip_prefix("tcp/").or_else(|| endpoint.strip_prefix("tls/"));
    let host = addr.and_then(|a| a.rsplit_once(':')).map(|(h, _)| h).unwrap_or("");
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// Whether a zenoh config file of the user's sets up authentication or encryption itself.
fn file_secures(c: &zenoh::Config) -> bool {
    let set = |k: &str| c.get_json(k).is_ok_and(|v| v != "null" && v != "\"\"" && v != "false");
    // TLS authenticates the actors only with client certificates (mTLS); without, it
    // encrypts, and any peer that reaches the port may still connect.
    set("transport/auth/usrpwd/dictionary_file")
        || (set("transport/link/tls/listen_private_key") && set("transport/link/tls/enable_mtls"))
}

/// A zenoh session's config: the user's file (TLS, authentication) if given, our mode
/// and endpoints, our authentication, and no multicast scouting or gossip (only the
/// endpoints we are told).
fn session_config(
    file: Option<&Path>,
    mode: &str,
    listen: &[&str],
    connect: &[&str],
    auth: &Auth,
    tls: &Tls,
) -> Result<zenoh::Config> {
    let mut c = match file {
        Some(f) => zenoh::Config::from_file(f)
            .map_err(|e| anyhow!("zenoh config {}: {e}; fix the file or leave the option out", f.display()))?,
        None => zenoh::Config::default(),
    };
    let settings = [
        ("mode", serde_json::to_string(mode)?),
        ("listen/endpoints", serde_json::to_string(listen)?),
        ("connect/endpoints", serde_json::to_string(connect)?),
        ("scouting/multicast/enabled", "false".into()),
        ("scouting/gossip/enabled", "false".into()),
    ];
    for (k, v) in settings {
        c.insert_json5(k, &v).map_err(|e| anyhow!("zenoh config {k}: {e}"))?;
    }
    let auth_settings = match auth {
        Auth::None => vec![],
        Auth::Dictionary(f) => vec![("transport/auth/usrpwd/dictionary_file", serde_json::to_string(f)?)],
        Auth::User { user, password } => vec![
            ("transport/auth/usrpwd/user", serde_json::to_string(user)?),
            ("transport/auth/usrpwd/password", serde_json::to_string(password)?),
        ],
    };
    for (k, v) in auth_settings.into_iter().chain(tls.settings()?) {
        c.insert_json5(k, &v).map_err(|e| anyhow!("zenoh config {k}: {e}"))?;
    }
    Ok(c)
}

/// Decode a parameter message: (version, floats), if it is a whole one of this version.
pub fn decode_params(bytes: &[u8]) -> Option<(ParamHeader, Vec<f32>)> {
    let (h, payload) = decode::<ParamHeader>(bytes)?;
    (h.protocol_version == PROTOCOL_VERSION && payload.len() as u64 == 4 * h.num_floats)
        .then(|| (h, crate::bytes_f32(payload)))
}

/// The learner's end: it listens on `runtime.listen`, receives remote actors' steps, and
/// sends them controls and parameters.
pub struct LearnerEndpoint {
    session: zenoh::Session,
    steps: Subscriber<FifoChannelHandler<Sample>>,
    control: Publisher<'static>,
    /// (actor, its parameter publisher) for every remote actor that runs a network.
    params: Vec<(usize, Publisher<'static>)>,
    /// The newest encoded blob per actor, for the queryable late joiners ask.
    newest: Arc<Mutex<Vec<Option<Vec<u8>>>>>,
    /// A step message taken by `wait`, handed out first by the next `drain`.
    held: Option<Vec<u8>>,
    _config: Queryable<()>,
    _params_query: Queryable<()>,
}

impl LearnerEndpoint {
    /// Listen on `endpoint` (tcp/HOST:PORT) for run `run_id`; `config_toml` is served to
    /// remote actors; `param_actors` are the remote actors that get parameter blobs.
    pub fn open(
        endpoint: &str,
        admission: &Admission,
        run_id: &str,
        views: usize,
        config_toml: String,
        param_actors: &[usize],
    ) -> Result<LearnerEndpoint> {
        let c = admission.check(endpoint)?;
        let session = zenoh::open(c).wait().map_err(|e| {
            anyhow!("zenoh: cannot listen on {endpoint} ({e}); is the address this host's and the port free? (runtime.listen)")
        })?;
        let steps = session
            .declare_subscriber(key(run_id, "steps"))
            .with(zenoh::handlers::FifoChannel::new(STEP_QUEUE))
            .wait()
            .map_err(zerr("steps subscriber"))?;
        let control = session
            .declare_publisher(key(run_id, "control"))
            .congestion_control(CongestionControl::Drop)
            .express(true)
            .wait()
            .map_err(zerr("control publisher"))?;
        let params = param_actors
            .iter()
            .map(|&a| {
                // Dropping, like controls: a hung remote actor's full link must not stall the
                // learner. A dropped blob is replaced by the next broadcast, and a (re)joining
                // actor asks the queryable for the newest.
                let p = session
                    .declare_publisher(key(run_id, &format!("params/{a}")))
                    .congestion_control(CongestionControl::Drop)
                    .wait()
                    .map_err(zerr("params publisher"))?;
                Ok((a, p))
            })
            .collect::<Result<Vec<_>>>()?;
        let config_key = key(run_id, "config");
        let config = session
            .declare_queryable(&config_key)
            .callback(move |q| {
                let _ = q.reply(q.key_expr().clone(), config_toml.clone().into_bytes()).wait();
            })
            .wait()
            .map_err(zerr("config queryable"))?;
        let newest = Arc::new(Mutex::new(vec![None; views]));
        let prefix = key(run_id, "params/");
        let served = newest.clone();
        let params_query = session
            .declare_queryable(key(run_id, "params/*"))
            .callback(move |q| {
                let Some(a) = q.key_expr().as_str().strip_prefix(&prefix).and_then(|s| s.parse::<usize>().ok()) else {
                    return;
                };
                let blob = served.lock().ok().and_then(|n| n.get(a).cloned().flatten());
                if let Some(blob) = blob {
                    let _ = q.reply(q.key_expr().clone(), blob).wait();
                }
            })
            .wait()
            .map_err(zerr("params queryable"))?;
        Ok(LearnerEndpoint {
            session,
            steps,
            control,
            params,
            newest,
            held: None,
            _config: config,
            _params_query: params_query,
        })
    }

    /// The next received step message (raw bytes: `decode` them), if one is queued.
    fn try_receive(&self) -> Option<Vec<u8>> {
        self.steps.try_recv().ok().flatten().map(|s| s.payload().to_bytes().into_owned())
    }
}

impl LearnerTransport for LearnerEndpoint {
    fn via(&self) -> Via {
        Via::Remote
    }

    fn wait(&mut self, timeout: Duration) -> Result<bool> {
        if self.held.is_none() {
            self.held = self.steps.recv_timeout(timeout).ok().flatten().map(|s| s.payload().to_bytes().into_owned());
        }
        Ok(self.held.is_some())
    }

    fn drain(&mut self, accept: &mut dyn FnMut(Received<'_>)) -> Result<()> {
        while let Some(msg) = self.held.take().or_else(|| self.try_receive()) {
            match decode::<StepHeader>(&msg) {
                Some((h, payload)) => accept(Received::Step(h, payload)),
                None => accept(Received::Malformed(msg.len())),
            }
        }
        Ok(())
    }

    fn send_control(&self, c: &Control) -> Result<()> {
        self.control.put(encode(c, &[])).wait().map_err(zerr("send control"))
    }

    /// Publish worker `worker`'s blob to remote actor `actor` (if it is one) and keep it as
    /// the newest for a late joiner.
    fn send_params(&self, actor: usize, worker: usize, version: u64, params: &[f32]) -> Result<()> {
        let Some((_, p)) = self.params.iter().find(|(a, _)| *a == actor) else { return Ok(()) };
        let h = ParamHeader {
            protocol_version: PROTOCOL_VERSION,
            worker: worker as u32,
            version,
            num_floats: params.len() as u64,
        };
        let msg = encode(&h, &[super::bytemuck_cast(params)]);
        if let Ok(mut n) = self.newest.lock()
            && let Some(slot) = n.get_mut(actor)
        {
            *slot = Some(msg.clone());
        }
        p.put(msg).wait().map_err(zerr("send params"))
    }
}

impl Drop for LearnerEndpoint {
    fn drop(&mut self) {
        let _ = self.session.close().wait();
    }
}

/// A remote actor's end: it connects to the learner's `runtime.listen` endpoint.
pub struct ActorEndpoint {
    session: zenoh::Session,
    steps: Publisher<'static>,
    control: Subscriber<FifoChannelHandler<Sample>>,
    params: Subscriber<RingChannelHandler<Sample>>,
    /// The newest blob the learner had when we connected (its queryable's answer).
    first_params: Mutex<Option<(u64, Vec<f32>)>>,
}

impl ActorEndpoint {
    /// Connect to the learner at `endpoint` as actor `view` of run `run_id`, waiting up to
    /// `timeout` for it; returns the endpoint and the run's config (TOML).
    pub fn connect(
        endpoint: &str,
        zenoh_config: Option<&Path>,
        auth: &Auth,
        tls: &Tls,
        run_id: &str,
        view: usize,
        timeout: Duration,
    ) -> Result<(ActorEndpoint, String)> {
        check_endpoint(endpoint).map_err(|e| anyhow!("--connect: {e}"))?;
        let mut c = session_config(zenoh_config, "client", &[], &[endpoint], auth, tls)?;
        // Keep trying to reach the learner for `timeout` (it may start after us).
        let ms = timeout.as_millis().max(1000) as u64;
        c.insert_json5("connect/timeout_ms", &ms.to_string()).map_err(|e| anyhow!("zenoh config timeout: {e}"))?;
        let t0 = Instant::now();
        let session = zenoh::open(c).wait().map_err(|e| {
            anyhow!(
                "zenoh: cannot reach the learner at {endpoint} ({e}); is it running with runtime.listen = \"{endpoint}\", and are this actor's credentials ({CREDENTIALS_ENV} or --credentials) among those it admits?"
            )
        })?;
        let steps = session
            .declare_publisher(key(run_id, "steps"))
            .congestion_control(CongestionControl::Block)
            .express(true)
            .wait()
            .map_err(zerr("steps publisher"))?;
        let control = session
            .declare_subscriber(key(run_id, "control"))
            .with(zenoh::handlers::FifoChannel::new(64))
            .wait()
            .map_err(zerr("control subscriber"))?;
        let params = session
            .declare_subscriber(key(run_id, &format!("params/{view}")))
            .with(zenoh::handlers::RingChannel::new(1))
            .wait()
            .map_err(zerr("params subscriber"))?;
        // Retry with backoff (0.2 s doubling to 2 s), saying what it waits for when the wait
        // has doubled since the last note (the learner may start or restart after us).
        let (mut pause, mut next_note) = (Duration::from_millis(200), Duration::from_secs(5));
        let config = loop {
            let replies = session
                .get(key(run_id, "config"))
                .timeout(Duration::from_secs(2))
                .wait()
                .map_err(zerr("ask for the config"))?;
            if let Some(text) = replies
                .into_iter()
                .find_map(|r| r.result().ok().map(|s| String::from_utf8_lossy(&s.payload().to_bytes()).into_owned()))
            {
                break text;
            }
            if t0.elapsed() > timeout {
                bail!(
                    "no learner of run '{run_id}' answered at {endpoint} within {:.0} s; check the run id and that the learner runs with runtime.listen",
                    timeout.as_secs_f64()
                );
            }
            if t0.elapsed() >= next_note {
                eprintln!(
                    "actor {view}: waiting for the learner of run '{run_id}' at {endpoint} to answer ({:.0} s; gives up after {:.0} s)",
                    t0.elapsed().as_secs_f64(),
                    timeout.as_secs_f64()
                );
                next_note = t0.elapsed() * 2;
            }
            std::thread::sleep(pause);
            pause = (pause * 2).min(Duration::from_secs(2));
        };
        let first_params = session
            .get(key(run_id, &format!("params/{view}")))
            .timeout(Duration::from_secs(5))
            .wait()
            .ok()
            .and_then(|replies| {
                replies.into_iter().find_map(|r| r.result().ok().and_then(|s| decode_params(&s.payload().to_bytes())))
            })
            .map(|(h, f)| (h.version, f));
        Ok((ActorEndpoint { session, steps, control, params, first_params: Mutex::new(first_params) }, config))
    }

    /// A hello for `view` from this process, and nothing else (a peer that only claims a
    /// view: the tests of the learner's refusals).
    pub fn send_hello(&self, view: usize) -> Result<()> {
        let h = StepHeader {
            version: PROTOCOL_VERSION,
            actor_id: view as u32,
            incarnation: std::process::id(),
            flags: super::flags::HELLO,
            ..Default::default()
        };
        self.send_step(h, &[], &[])
    }
}

impl ActorTransport for ActorEndpoint {
    fn via(&self) -> Via {
        Via::Remote
    }

    fn send_step(&self, header: StepHeader, frame: &[u8], features: &[f32]) -> Result<()> {
        self.steps.put(encode_step(header, frame, features)).wait().map_err(zerr("send step"))
    }

    /// Undecodable controls are skipped.
    fn receive_controls(&self, timeout: Duration) -> Result<Vec<Control>> {
        let mut out = Vec::new();
        let mut next = self.control.recv_timeout(timeout).ok().flatten();
        while let Some(s) = next {
            if let Some((c, _)) = decode::<Control>(&s.payload().to_bytes()) {
                out.push(c);
            }
            next = self.control.try_recv().ok().flatten();
        }
        Ok(out)
    }

    fn receive_params(&self) -> Result<Option<(u64, Vec<f32>)>> {
        let mut newest = self.first_params.lock().ok().and_then(|mut f| f.take());
        while let Ok(Some(s)) = self.params.try_recv() {
            if let Some((h, f)) = decode_params(&s.payload().to_bytes())
                && newest.as_ref().is_none_or(|(v, _)| h.version >= *v)
            {
                newest = Some((h.version, f));
            }
        }
        Ok(newest)
    }
}

impl Drop for ActorEndpoint {
    fn drop(&mut self) {
        let _ = self.session.close().wait();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{ControlKind, Stage};

    #[test]
    fn messages_round_trip_and_garbage_is_rejected() {
        let c = Control {
            version: PROTOCOL_VERSION,
            kind: ControlKind::Reset,
            stage: Stage::Lockstep,
            expect_mask: 0b1011,
            tick: 42,
            seed: 7,
            ..Default::default()
        };
        let bytes = encode(&c, &[]);
        let (back, rest) = decode::<Control>(&bytes).expect("decodes");
        assert_eq!((back.kind, back.stage, back.expect_mask, back.tick, back.seed), (c.kind, c.stage, 0b1011, 42, 7));
        assert!(rest.is_empty());

        let h = StepHeader { version: PROTOCOL_VERSION, actor_id: 2, reward: 1.5, ..Default::default() };
        let msg = encode_step(h, &[1, 2, 3], &[0.5, -1.0]);
        let (back, payload) = decode::<StepHeader>(&msg).expect("decodes");
        assert_eq!((back.actor_id, back.frame_len, back.feature_len, back.reward), (2, 3, 2, 1.5));
        assert_eq!(back.check(payload.len(), 4, 3), Ok(()));
        let (frame, features) = crate::split_step_payload(&back, payload);
        assert_eq!((frame, features), (vec![1, 2, 3], vec![0.5, -1.0]));

        // Truncated, oversized length, foreign bytes, an invalid enum value: all rejected.
        assert!(decode::<StepHeader>(&msg[..10]).is_none());
        assert!(decode::<StepHeader>(&[255, 255, 255, 255, 0]).is_none());
        assert!(decode::<Control>(b"hello, learner").is_none());
        let mut bad = encode(&c, &[]);
        bad[4 + 4] = 9; // kind: no ControlKind has discriminant 9
        assert!(decode::<Control>(&bad).is_none());

        let p = ParamHeader { protocol_version: PROTOCOL_VERSION, worker: 1, version: 3, num_floats: 2 };
        let blob = encode(&p, &[crate::bytemuck_cast(&[1.0f32, 2.0])]);
        assert_eq!(decode_params(&blob).map(|(h, f)| (h.version, f)), Some((3, vec![1.0, 2.0])));
        let wrong = encode(&ParamHeader { num_floats: 3, ..p }, &[crate::bytemuck_cast(&[1.0f32, 2.0])]);
        assert!(decode_params(&wrong).is_none(), "a blob shorter than its header says");
    }

    #[test]
    fn endpoints_are_checked_with_a_fix() {
        assert!(check_endpoint("tcp/10.0.0.1:7447").is_ok());
        assert!(check_endpoint("tcp/[::1]:7447").is_ok());
        assert!(check_endpoint("tls/10.0.0.1:7447").is_ok());
        for bad in ["10.0.0.1:7447", "udp/1.2.3.4:5", "tcp/1.2.3.4", "tcp/:7447", "tcp/h:0", "tcp/h:99999"] {
            let e = check_endpoint(bad).unwrap_err();
            assert!(e.contains("tcp/HOST:PORT"), "{bad}: {e}");
        }
    }

    #[test]
    fn listening_beyond_loopback_needs_credentials_or_an_explicit_insecure() {
        for (ep, lo) in [
            ("tcp/127.0.0.1:7447", true),
            ("tcp/127.8.0.1:7447", true),
            ("tcp/localhost:7447", true),
            ("tcp/[::1]:7447", true),
            ("tcp/0.0.0.0:7447", false),
            ("tcp/10.231.7.1:7447", false),
            ("tcp/[::]:7447", false),
            ("tls/127.0.0.1:7447", true),
            ("tls/10.231.7.1:7447", false),
        ] {
            assert_eq!(is_loopback(ep), lo, "{ep}");
        }
        let open = |insecure| Admission { zenoh_config: None, auth: Auth::None, tls: Tls::None, insecure };
        let e = open(false).check("tcp/0.0.0.0:7447").unwrap_err().to_string();
        assert!(e.contains("ADRL_ZENOH_CREDENTIALS") && e.contains("runtime.insecure = true"), "{e}");
        assert!(open(true).check("tcp/0.0.0.0:7447").is_ok());
        assert!(open(false).check("tcp/127.0.0.1:7447").is_ok());
        let dir = std::env::temp_dir().join(format!("adrl-credentials-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("actors.txt");
        std::fs::write(&file, "# one line per remote actor\nactor2:s3cret\n\nactor3:other\n").unwrap();
        let with = Admission {
            zenoh_config: None,
            auth: Auth::learner(Some(&file)).unwrap(),
            tls: Tls::None,
            insecure: false,
        };
        assert!(with.check("tcp/0.0.0.0:7447").is_ok());
        assert_eq!(Auth::actor(Some(&file)).unwrap(), Auth::User { user: "actor2".into(), password: "s3cret".into() });
        std::fs::write(&file, "actor2\n").unwrap();
        let e = Auth::learner(Some(&file)).unwrap_err().to_string();
        assert!(e.contains("line 1: write user:password"), "{e}");
        std::fs::write(&file, "# nothing\n").unwrap();
        assert!(Auth::learner(Some(&file)).unwrap_err().to_string().contains("no user:password line"));
        assert!(Auth::actor(Some(&dir.join("missing"))).unwrap_err().to_string().contains("cannot read credentials"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_learner_with_credentials_admits_an_actor_that_has_them_and_refuses_a_wrong_password() {
        let port = 18447 + (std::process::id() % 1000) as u16;
        let ep = format!("tcp/127.0.0.1:{port}");
        let run = format!("a{}", std::process::id());
        let dir = std::env::temp_dir().join(format!("adrl-auth-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let dictionary = dir.join("learner.txt");
        std::fs::write(&dictionary, "actor2:s3cret\n").unwrap();
        let admission = Admission {
            zenoh_config: None,
            auth: Auth::learner(Some(&dictionary)).unwrap(),
            tls: Tls::None,
            insecure: false,
        };
        let _learner = LearnerEndpoint::open(&ep, &admission, &run, 4, "[run]\nactors = 4\n".into(), &[2]).unwrap();
        let right = Auth::User { user: "actor2".into(), password: "s3cret".into() };
        let (_, config) =
            ActorEndpoint::connect(&ep, None, &right, &Tls::None, &run, 2, Duration::from_secs(10)).unwrap();
        assert!(config.contains("actors = 4"));
        for wrong in [Auth::User { user: "actor2".into(), password: "guess".into() }, Auth::None] {
            let e = ActorEndpoint::connect(&ep, None, &wrong, &Tls::None, &run, 2, Duration::from_secs(2));
            let e = e.err().unwrap_or_else(|| panic!("{wrong:?} was admitted")).to_string();
            assert!(e.contains("credentials"), "{e}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A CA and a learner certificate for 127.0.0.1 signed by it, made with the openssl
    /// command; None (the test says it is skipped) where there is no openssl.
    fn test_certificates(dir: &Path) -> Option<(PathBuf, PathBuf, PathBuf)> {
        let openssl = |command: &str| {
            let args = command.split_whitespace();
            std::process::Command::new("openssl").args(args).current_dir(dir).output().is_ok_and(|o| o.status.success())
        };
        std::fs::write(dir.join("san.ext"), "subjectAltName=IP:127.0.0.1\n").unwrap();
        let new_key = "-newkey rsa:2048 -nodes -days 2";
        let ok = openssl(&format!("req -x509 {new_key} -keyout ca.key -out ca.pem -subj /CN=adrl-test-ca"))
            && openssl(&format!("req {new_key} -keyout learner.key -out learner.csr -subj /CN=127.0.0.1"))
            && openssl(
                "x509 -req -in learner.csr -CA ca.pem -CAkey ca.key -CAcreateserial -days 2 -extfile san.ext -out learner.pem",
            )
            && openssl(&format!("req -x509 {new_key} -keyout other.key -out other-ca.pem -subj /CN=someone-else"));
        ok.then(|| (dir.join("learner.pem"), dir.join("learner.key"), dir.join("ca.pem")))
    }

    #[test]
    fn over_tls_an_actor_that_trusts_the_learners_ca_joins_and_one_that_does_not_is_refused() {
        let dir = std::env::temp_dir().join(format!("adrl-tls-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let Some((certificate, private_key, ca)) = test_certificates(&dir) else {
            println!("skipped: no openssl command to make the test's certificates");
            return;
        };
        let port = 19447 + (std::process::id() % 1000) as u16;
        let ep = format!("tls/127.0.0.1:{port}");
        let run = format!("s{}", std::process::id());
        let tls = Tls::Listen { certificate, private_key };
        let admission = Admission { zenoh_config: None, auth: Auth::None, tls, insecure: false };
        let _learner = LearnerEndpoint::open(&ep, &admission, &run, 4, "[run]\nactors = 4\n".into(), &[2]).unwrap();
        let trusted = Tls::actor(&ep, Some(&ca), None).unwrap();
        let (_, config) =
            ActorEndpoint::connect(&ep, None, &Auth::None, &trusted, &run, 2, Duration::from_secs(10)).unwrap();
        assert!(config.contains("actors = 4"), "the config over TLS: {config}");
        let stranger = Tls::Connect { root_ca: dir.join("other-ca.pem") };
        let e = ActorEndpoint::connect(&ep, None, &Auth::None, &stranger, &run, 2, Duration::from_secs(2));
        assert!(e.is_err(), "an actor that does not trust the learner's CA connected");
        // A tls/ endpoint without a CA, and a CA for a tcp/ one, are refused in one line.
        let e = Tls::actor(&ep, None, None).unwrap_err().to_string();
        assert!(e.contains("--tls-root-ca"), "{e}");
        assert!(Tls::actor("tcp/127.0.0.1:7447", Some(&ca), None).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// What only zenoh's ends do: serve the run's config and the newest blob to an actor
    /// that joins late (every message kind both ends carry: `transport`'s tests).
    #[test]
    fn a_late_joiner_gets_the_config_and_the_newest_blob_over_loopback() {
        let port = 17447 + (std::process::id() % 1000) as u16;
        let ep = format!("tcp/127.0.0.1:{port}");
        let run = format!("t{}", std::process::id());
        let open = Admission { zenoh_config: None, auth: Auth::None, tls: Tls::None, insecure: false };
        let learner = LearnerEndpoint::open(&ep, &open, &run, 4, "[run]\nactors = 4\n".into(), &[2]).unwrap();
        learner.send_params(2, 0, 4, &[0.0]).unwrap();
        learner.send_params(2, 0, 5, &[1.0, 2.0, 3.0]).unwrap();
        let (actor, config) =
            ActorEndpoint::connect(&ep, None, &Auth::None, &Tls::None, &run, 2, Duration::from_secs(10)).unwrap();
        assert!(config.contains("actors = 4"));
        assert_eq!(
            actor.receive_params().unwrap(),
            Some((5, vec![1.0, 2.0, 3.0])),
            "the newest blob for a late joiner"
        );
    }
}
