//! Actors on another host: two network namespaces joined by a veth pair stand for two
//! machines. The learner and actors 0-1 run in one (iceoryx2), actors 2-3 in the other
//! (zenoh over TCP to the learner's `runtime.listen`). A remote actor is SIGKILLed mid-run:
//! it is masked, restarted (by hand, as a remote host's service manager would) and rejoins;
//! nothing received is lost; the run ends cleanly and leaves no namespace, process or
//! shared-memory file behind. Network peers claiming a local view, or a live remote one,
//! are refused, and so is an actor with a wrong password (the learner admits only the
//! credentials in its file).

use std::process::Command;
use std::time::Duration;

use adrl_learner::records::{ProgressLine, read_lines};
use adrl_system_tests::*;

const MINUTE: Duration = Duration::from_secs(60);

/// The learner's endpoint as the remote host reaches it over the veth pair.
const LEARNER_ENDPOINT: &str = "tcp/10.231.7.1:7447";

/// Two namespaces and the veth pair between them; removed on drop (also on a failed assert).
struct Hosts {
    learner: String,
    remote: String,
}

fn ip(args: &[&str]) -> std::io::Result<std::process::Output> {
    Command::new("ip").args(args).output()
}

impl Hosts {
    /// None (with the reason) where namespaces cannot be made: not root, no `ip`.
    fn create(tag: &str) -> Result<Hosts, String> {
        let h = Hosts { learner: format!("adrl-{tag}-a"), remote: format!("adrl-{tag}-b") };
        h.remove();
        let run = |args: &[&str]| -> Result<(), String> {
            let out = ip(args).map_err(|e| format!("cannot run ip ({e})"))?;
            if out.status.success() {
                Ok(())
            } else {
                Err(format!("ip {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()))
            }
        };
        let (a, b) = (h.learner.as_str(), h.remote.as_str());
        let (va, vb) = (format!("va-{tag}"), format!("vb-{tag}"));
        run(&["netns", "add", a])?;
        run(&["netns", "add", b])?;
        run(&["link", "add", &va, "type", "veth", "peer", "name", &vb])?;
        run(&["link", "set", &va, "netns", a])?;
        run(&["link", "set", &vb, "netns", b])?;
        for (ns, dev, addr) in [(a, &va, "10.231.7.1/24"), (b, &vb, "10.231.7.2/24")] {
            run(&["-n", ns, "addr", "add", addr, "dev", dev])?;
            run(&["-n", ns, "link", "set", dev, "up"])?;
            run(&["-n", ns, "link", "set", "lo", "up"])?;
        }
        Ok(h)
    }

    fn remove(&self) {
        // Deleting a namespace deletes the veth pair with it.
        for ns in [&self.learner, &self.remote] {
            let _ = ip(&["netns", "delete", ns]);
        }
    }

    fn exec(&self, ns: &str, args: &[&str]) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", ns]).arg(adrl_bin()).args(args);
        c
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        self.remove();
    }
}

fn remote_actor(hosts: &Hosts, endpoint: &str, run_id: &str, view: usize, credentials: &std::path::Path) -> LiveRun {
    let creds = credentials.to_str().unwrap();
    LiveRun::start(hosts.exec(
        &hosts.remote,
        &[
            "actor",
            "--connect",
            endpoint,
            "--run-id",
            run_id,
            "--view",
            &view.to_string(),
            "--connect-timeout",
            "60",
            "--credentials",
            creds,
        ],
    ))
}

/// The credentials files: the learner's (every actor it admits) and one per actor.
fn credentials(dir: &std::path::Path) -> impl Fn(&str) -> std::path::PathBuf + '_ {
    let lines = [("actor2", "pw-two"), ("actor3", "pw-three"), ("probe", "pw-probe")];
    let all: String = lines.iter().map(|(u, p)| format!("{u}:{p}\n")).collect();
    std::fs::write(dir.join("learner.txt"), all).unwrap();
    for (u, p) in lines {
        std::fs::write(dir.join(format!("{u}.txt")), format!("{u}:{p}\n")).unwrap();
    }
    std::fs::write(dir.join("wrong.txt"), "actor2:guessed\n").unwrap();
    move |who: &str| dir.join(format!("{who}.txt"))
}

/// The two hosts, or None (and a line saying why the test is skipped) where network
/// namespaces are not available.
fn hosts_or_skip(tag: &str) -> Option<Hosts> {
    Hosts::create(tag)
        .map_err(|why| {
            println!("skipped: network namespaces are not available here ({why}); run as root with iproute2")
        })
        .ok()
}

#[test]
fn remote_actors_in_another_namespace_train_with_local_ones_and_one_killed_rejoins() {
    let run_id = "multihost";
    let Some(hosts) = hosts_or_skip("mh") else { return };
    let out = scratch(run_id);
    let endpoint = LEARNER_ENDPOINT;
    let mut o = tiny_overrides(&out);
    o.extend(
        [
            &format!("runtime.listen=\"{endpoint}\""),
            "runtime.remote_views=[2, 3]",
            "runtime.actor_deadline_ms=1500",
            "adrl.iterations=50",
            "adrl.stage_ratio_first=1.0",
            "run.total_steps=100000",
            "run.log_every=10",
        ]
        .map(String::from),
    );
    let creds = credentials(&out);
    let mut train = hosts.exec(&hosts.learner, &["train", "--actors", "4", "--run-id", run_id]);
    train.env(adrl_common::protocol::remote::CREDENTIALS_ENV, creds("learner"));
    for s in &o {
        train.args(["--set", s]);
    }
    let run = LiveRun::start(train);
    run.wait_for(&format!("listening on {LEARNER_ENDPOINT}"), 0, MINUTE)
        .unwrap_or_else(|| panic!("the learner does not listen:\n{}", run.text()));
    // Authenticated: an actor with a wrong password is not admitted at all.
    let mut wrong = hosts.exec(
        &hosts.remote,
        &["actor", "--connect", endpoint, "--run-id", run_id, "--view", "2", "--connect-timeout", "3"],
    );
    wrong.arg("--credentials").arg(creds("wrong"));
    let o = wrong.output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("credentials"), "a wrong password was admitted:\n{err}");
    let r2 = remote_actor(&hosts, endpoint, run_id, 2, &creds("actor2"));
    let r3 = remote_actor(&hosts, endpoint, run_id, 3, &creds("actor3"));
    let (_, pid2) = r2.actor_pid(2, 0, MINUTE).unwrap_or_else(|| panic!("remote actor 2 never up:\n{}", r2.text()));
    let (at, _) = run
        .wait_for("live 4/4", 0, MINUTE)
        .unwrap_or_else(|| panic!("never four views:\n{}\nactor 2:\n{}", run.text(), r2.text()));
    run.wait_for("/100000 (tick", at + 1, MINUTE).expect("progress with four views");
    // Views are granted, not claimed: a network peer claiming local view 0, and a second
    // claimant of remote view 3 while its actor is alive, are refused (and counted).
    let mut claim0 = hosts
        .exec(&hosts.remote, &["claim", "--connect", endpoint, "--run-id", run_id, "--view", "0", "--seconds", "5"]);
    claim0.env(adrl_common::protocol::remote::CREDENTIALS_ENV, creds("probe"));
    let rogue0 = LiveRun::start(claim0);
    let rogue3 = remote_actor(&hosts, endpoint, run_id, 3, &creds("probe"));
    for what in ["refused view 0's messages", "refused a second claimant of view 3"] {
        run.wait_for(what, at, MINUTE).unwrap_or_else(|| panic!("not refused ({what}):\n{}", run.text()));
    }
    let (_, _) = (rogue0.stop(), rogue3.stop());
    sigkill(pid2);
    let _ = r2.stop();
    let (i, died) = run
        .wait_for_any(&["actor 2 silent for", "actor 2 restarted"], at, MINUTE)
        .unwrap_or_else(|| panic!("the remote actor's death was not detected:\n{}", run.text()));
    let r2 = remote_actor(&hosts, endpoint, run_id, 2, &creds("actor2"));
    let (k, back) = run
        .wait_for("actor 2 rejoined", i, MINUTE)
        .unwrap_or_else(|| panic!("not rejoined:\n{}\n{}", run.text(), r2.text()));
    println!("{died}\n{back}");
    run.wait_for("/100000 (tick", k, MINUTE).expect("progress after the rejoin");
    let run_dir = out.join(run_id);
    let (status, text) = run.stop();
    assert!(status.success(), "{text}");
    // The learner's shutdown reaches the remote actors, which exit by themselves.
    for (w, r) in [(2, r2), (3, r3)] {
        let (status, log) = r.wait_exit(Duration::from_secs(20));
        let status = status.unwrap_or_else(|| panic!("remote actor {w} did not exit after the shutdown:\n{log}"));
        assert!(status.success(), "remote actor {w} ended with {status}:\n{log}");
    }
    let s = summary(&run_dir);
    let a2 = &s["actors"][2];
    assert!(a2["deaths"].as_u64().unwrap() >= 1 && a2["joins"].as_u64().unwrap() >= 2, "{a2}");
    for w in 0..4 {
        let a = &s["actors"][w];
        assert!(a["received"].as_u64().unwrap() > 0, "actor {w} sent nothing: {a}");
        assert_eq!(a["stored"], a["received"], "actor {w}: a received step was not stored: {a}");
        assert_eq!(a["episode_breaks"], 0, "actor {w}: {a}");
    }
    for w in [0, 1, 3] {
        assert_eq!(s["actors"][w]["deaths"], 0, "actor {w} was taken for dead: {}", s["actors"][w]);
    }
    for k in ["wrong_version", "unknown_actor", "wrong_size", "malformed"] {
        assert_eq!(s["rejected"][k], 0, "{k}: {}", s["rejected"]);
    }
    for k in ["not_granted", "view_taken"] {
        assert!(s["rejected"][k].as_u64().unwrap() >= 1, "{k}: {}", s["rejected"]);
    }
    assert_eq!(s["lockstep_divergences"], 0);
    // Nothing left: no namespace, no process of the run, no shared-memory file.
    remove_and_check_nothing_left(hosts, run_id);
}

/// Remove the namespaces, then check nothing of the run is left: no namespace, no process
/// of the run, no shared-memory file.
fn remove_and_check_nothing_left(hosts: Hosts, run_id: &str) {
    let names = [hosts.learner.clone(), hosts.remote.clone()];
    drop(hosts);
    let list = ip(&["netns", "list"]).map(|o| String::from_utf8_lossy(&o.stdout).to_string()).unwrap_or_default();
    assert!(!list.lines().any(|l| names.iter().any(|n| l.starts_with(n.as_str()))), "a namespace is left: {list}");
    // The whole id: "run-id multihost" alone would match the other tests' "multihost-faults"
    // processes, which run beside this one.
    let left = Command::new("pgrep").args(["-f", &format!("run-id {run_id}( |$)")]).output().unwrap();
    assert!(left.stdout.is_empty(), "processes left: {}", String::from_utf8_lossy(&left.stdout));
    assert!(shm_left(run_id).is_empty(), "shared memory left: {:?}", shm_left(run_id));
}

/// A short keypoint ADRL run's settings for the two hosts: the learner listening on
/// `LEARNER_ENDPOINT` for `remote_views`, tiny networks, `iterations` over `total_steps`.
fn keypoint_overrides(
    out: &std::path::Path,
    remote_views: &[usize],
    iterations: usize,
    total_steps: u64,
) -> Vec<String> {
    let mut o = tiny_overrides(out);
    o.extend([
        format!("runtime.listen=\"{LEARNER_ENDPOINT}\""),
        format!("runtime.remote_views={remote_views:?}"),
        "env.observation=\"keypoints\"".into(),
        "net.vector_encoder=[32]".into(),
        format!("adrl.iterations={iterations}"),
        "adrl.stage_ratio_first=1.0".into(),
        format!("run.total_steps={total_steps}"),
        "run.log_every=50".into(),
    ]);
    o
}

/// `adrl train` with 4 views and `overrides` in the learner's namespace, admitting the
/// credentials in `learner_credentials`; returned once it listens.
fn launch_learner(hosts: &Hosts, run_id: &str, learner_credentials: &std::path::Path, overrides: &[String]) -> LiveRun {
    let mut train = hosts.exec(&hosts.learner, &["train", "--actors", "4", "--run-id", run_id]);
    train.env(adrl_common::protocol::remote::CREDENTIALS_ENV, learner_credentials);
    for s in overrides {
        train.args(["--set", s]);
    }
    let run = LiveRun::start(train);
    run.wait_for("listening on", 0, MINUTE).unwrap_or_else(|| panic!("the learner does not listen:\n{}", run.text()));
    run
}

/// The fault runs' learner (with actors 0-1) in the learner's namespace, listening for
/// remote views 2 and 3: keypoints, a 1.5 s deadline, a checkpoint every 200 ticks;
/// returned once it listens.
fn start_keypoint_run(
    hosts: &Hosts,
    out: &std::path::Path,
    run_id: &str,
    learner_credentials: &std::path::Path,
    iterations: usize,
    total_steps: u64,
) -> LiveRun {
    let mut o = keypoint_overrides(out, &[2, 3], iterations, total_steps);
    o.extend(["runtime.actor_deadline_ms=1500".to_string(), "runtime.checkpoint_every_ticks=200".into()]);
    launch_learner(hosts, run_id, learner_credentials, &o)
}

/// The pid of the learner process of `run_id` inside the namespaces (the supervisor's child).
fn learner_pid(run_id: &str) -> Option<u32> {
    let o = Command::new("pgrep").args(["-f", &format!("learner --run-dir .*{run_id}")]).output().ok()?;
    String::from_utf8_lossy(&o.stdout).lines().next()?.trim().parse().ok()
}

/// Faults across hosts, each masked like a local one and healed by itself: the link goes
/// down for longer than the deadline and comes back (the remote views are masked, the local
/// ones go on, the remote actors rejoin with the newest parameters); a remote actor is
/// SIGSTOPped and continued; the learner is killed and restarted from its checkpoint by the
/// supervisor while the remote actors wait. Every step the learner stored is counted once,
/// no episode is joined to another, no lockstep world diverges, and the run finishes.
#[test]
fn a_partition_a_hung_remote_actor_and_a_learner_restart_are_survived_and_healed() {
    let run_id = "multihost-faults";
    let Some(hosts) = hosts_or_skip("mf") else { return };
    let out = scratch(run_id);
    let creds = credentials(&out);
    let endpoint = LEARNER_ENDPOINT;
    let run = start_keypoint_run(&hosts, &out, run_id, &creds("learner"), 12, 12000);
    let r2 = remote_actor(&hosts, endpoint, run_id, 2, &creds("actor2"));
    let r3 = remote_actor(&hosts, endpoint, run_id, 3, &creds("actor3"));
    let (_, pid3) = r3.actor_pid(3, 0, MINUTE).unwrap_or_else(|| panic!("remote actor 3 never up:\n{}", r3.text()));
    let (at, _) = run.wait_for("live 4/4", 0, MINUTE).unwrap_or_else(|| panic!("never four views:\n{}", run.text()));

    // 1. A partition: the remote host's link down for 4 s (the deadline is 1.5 s).
    let link = |state: &str| {
        let out = ip(&["-n", &hosts.remote, "link", "set", "vb-mf", state]).unwrap();
        assert!(out.status.success(), "ip link set {state}: {}", String::from_utf8_lossy(&out.stderr));
    };
    link("down");
    for w in [2, 3] {
        run.wait_for(&format!("actor {w} silent for"), at, MINUTE)
            .unwrap_or_else(|| panic!("the partition was not noticed for actor {w}:\n{}", run.text()));
    }
    let (i, _) = run.wait_for("live 2/4", at, MINUTE).expect("the local views go on alone");
    std::thread::sleep(Duration::from_secs(2));
    link("up");
    for w in [2, 3] {
        run.wait_for(&format!("actor {w} rejoined"), i, 2 * MINUTE).unwrap_or_else(|| {
            panic!("actor {w} did not rejoin after the partition:\n{}\nactor:\n{}", run.text(), r2.text())
        });
    }
    let (j, _) = run.wait_for("live 4/4", i, MINUTE).expect("four views again");

    // 2. A hung remote actor: stopped for 4 s, then continued.
    let _ = Command::new("kill").args(["-STOP", &pid3.to_string()]).status();
    run.wait_for("actor 3 silent for", j, MINUTE)
        .unwrap_or_else(|| panic!("the hang was not noticed:\n{}", run.text()));
    std::thread::sleep(Duration::from_secs(3));
    let _ = Command::new("kill").args(["-CONT", &pid3.to_string()]).status();
    let (k, _) = run
        .wait_for("actor 3 rejoined", j, MINUTE)
        .unwrap_or_else(|| panic!("actor 3 did not rejoin after SIGCONT:\n{}\n{}", run.text(), r3.text()));

    // 3. The learner killed: the supervisor restarts it from its checkpoint, the remote
    // actors wait for it and say hello to the new one.
    let pid = learner_pid(run_id).expect("the learner's pid");
    sigkill(pid);
    let (m, _) = run
        .wait_for("restarting it from the last checkpoint", k, MINUTE)
        .unwrap_or_else(|| panic!("the learner was not restarted:\n{}", run.text()));
    run.wait_for("live 4/4", m, 2 * MINUTE).unwrap_or_else(|| {
        panic!("the remote actors did not come back to the new learner:\n{}\n{}", run.text(), r2.text())
    });
    let (status, text) = run.wait_exit(5 * MINUTE);
    let status = status.unwrap_or_else(|| panic!("the run did not finish:\n{text}"));
    assert!(status.success(), "{text}");
    let s = summary(&out.join(run_id));
    assert_eq!(s["finished"], true, "{s}");
    for w in 0..4 {
        let a = &s["actors"][w];
        assert_eq!(a["stored"], a["received"], "actor {w}: a received step was not stored once: {a}");
        assert_eq!(a["episode_breaks"], 0, "actor {w}: {a}");
    }
    assert_eq!(s["lockstep_divergences"], 0);
    for (w, r) in [(2, r2), (3, r3)] {
        let (status, log) = r.wait_exit(Duration::from_secs(30));
        assert!(status.is_some_and(|s| s.success()), "remote actor {w} did not end with the run:\n{log}");
    }
    drop(hosts);
    assert!(shm_left(run_id).is_empty(), "shared memory left: {:?}", shm_left(run_id));
}

/// An impaired link between the hosts: what was applied, the endpoint the remote actors
/// connect to (the relay's, where the delay is the relay's), and the relay, stopped on drop.
struct ImpairedLink {
    what: String,
    endpoint: String,
    relay: Option<std::process::Child>,
}

impl ImpairedLink {
    /// A link the remote actors cross straight to the learner, no relay.
    fn direct(what: String) -> ImpairedLink {
        ImpairedLink { what, endpoint: LEARNER_ENDPOINT.into(), relay: None }
    }
}

impl Drop for ImpairedLink {
    fn drop(&mut self) {
        if let Some(mut r) = self.relay.take() {
            let _ = r.kill();
            let _ = r.wait();
        }
    }
}

/// Every packet between the hosts, either way, delayed by `delay_ms` and lost with
/// probability `loss_percent`: netem on both ends of the veth pair where the kernel has it.
/// Where it does not (CONFIG_NET_SCH_NETEM unset, as on this project's VMs): the loss as an
/// nftables rule dropping that share of the packets each namespace receives on its end
/// (dropped on arrival: the sender sees a loss, not a local error), and the delay by
/// `adrl-delay-relay` in the remote namespace, between the remote actors and the veth
/// pair (it delays the bytes each way, not the packets: see delay_relay.rs). Returns what
/// it applied, or why it could apply nothing.
fn impair_link(hosts: &Hosts, tag: &str, delay_ms: u32, loss_percent: u32) -> Result<ImpairedLink, String> {
    let ends = [(&hosts.learner, format!("va-{tag}")), (&hosts.remote, format!("vb-{tag}"))];
    let run = |args: &[&str]| -> Result<(), String> {
        let out =
            Command::new(args[0]).args(&args[1..]).output().map_err(|e| format!("cannot run {} ({e})", args[0]))?;
        match out.status.success() {
            true => Ok(()),
            false => Err(format!("{}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim())),
        }
    };
    let (delay, loss) = (format!("{delay_ms}ms"), format!("{loss_percent}%"));
    let netem = ends.iter().try_for_each(|(ns, dev)| {
        run(&["tc", "-n", ns, "qdisc", "add", "dev", dev, "root", "netem", "delay", &delay, "loss", &loss])
    });
    let Err(no_netem) = netem else {
        return Ok(ImpairedLink::direct(format!("netem: {delay} each way, {loss} loss")));
    };
    let mut what = vec![format!("no netem in this kernel ({no_netem})")];
    if loss_percent > 0 {
        let rule = format!("numgen random mod 100 < {loss_percent} drop");
        for (ns, dev) in &ends {
            let nft = |cmd: &str| run(&["ip", "netns", "exec", ns, "nft", cmd]);
            nft("add table inet adrl-impair")
                .and_then(|_| nft("add chain inet adrl-impair in { type filter hook input priority 0; }"))
                .and_then(|_| nft(&format!("add rule inet adrl-impair in iifname \"{dev}\" {rule}")))
                .map_err(|e| format!("no netem ({no_netem}) and no nftables ({e})"))?;
        }
        what.push(format!("{loss} loss each way by nftables"));
    }
    if delay_ms == 0 {
        return Ok(ImpairedLink::direct(what.join("; ")));
    }
    // The relay listens on the remote host's loopback, where its actors connect.
    const RELAY: &str = "127.0.0.1:17447";
    let relay = Command::new("ip")
        .args(["netns", "exec", &hosts.remote, env!("CARGO_BIN_EXE_adrl-delay-relay")])
        .args([RELAY, LEARNER_ENDPOINT.trim_start_matches("tcp/"), &delay_ms.to_string()])
        .spawn()
        .map_err(|e| format!("no netem ({no_netem}) and the delay relay does not start ({e})"))?;
    what.push(format!("{delay} each way by adrl-delay-relay"));
    Ok(ImpairedLink { what: what.join("; "), endpoint: format!("tcp/{RELAY}"), relay: Some(relay) })
}

/// A slow, lossy link between the hosts (10 ms each way, 1% of the packets lost; by netem,
/// or by nftables and the delay relay where the kernel has no netem, see `impair_link`):
/// training with two remote actors runs to the end through both stages, every step the
/// learner received is stored once, no view is taken for dead, no episode breaks and no
/// lockstep world diverges.
#[test]
fn a_delayed_lossy_link_trains_to_the_end_with_two_remote_actors() {
    let run_id = "multihost-netem";
    let Some(hosts) = hosts_or_skip("nl") else { return };
    let link = match impair_link(&hosts, "nl", 10, 1) {
        Ok(link) => link,
        Err(why) => return println!("skipped: the link cannot be impaired here ({why})"),
    };
    println!("the link between the hosts: {}", link.what);
    let out = scratch(run_id);
    let creds = credentials(&out);
    let endpoint = link.endpoint.as_str();
    let run = start_keypoint_run(&hosts, &out, run_id, &creds("learner"), 4, 2000);
    let r2 = remote_actor(&hosts, endpoint, run_id, 2, &creds("actor2"));
    let r3 = remote_actor(&hosts, endpoint, run_id, 3, &creds("actor3"));
    let (status, text) = run.wait_exit(5 * MINUTE);
    let status = status.unwrap_or_else(|| panic!("the run did not finish over the slow link:\n{text}"));
    assert!(status.success(), "{text}");
    assert!(text.contains("live 4/4"), "the remote views never joined over the slow link:\n{text}");
    let s = summary(&out.join(run_id));
    assert_eq!(s["finished"], true, "{s}");
    assert!(s["lockstep_steps"].as_u64().unwrap() > 0, "no lockstep stage: {s}");
    for w in 0..4 {
        let a = &s["actors"][w];
        assert!(a["received"].as_u64().unwrap() > 0, "actor {w} sent nothing: {a}");
        assert_eq!(a["stored"], a["received"], "actor {w}: a received step was not stored once: {a}");
        assert_eq!(a["episode_breaks"], 0, "actor {w}: {a}");
        assert_eq!(a["deaths"], 0, "actor {w} was taken for dead on a 1%-lossy link: {a}");
    }
    assert_eq!(s["lockstep_divergences"], 0);
    for (w, r) in [(2, r2), (3, r3)] {
        let (status, log) = r.wait_exit(Duration::from_secs(30));
        assert!(status.is_some_and(|s| s.success()), "remote actor {w} did not end with the run:\n{log}");
    }
    drop(link);
    remove_and_check_nothing_left(hosts, run_id);
}

/// Ticks per second of a run (train.jsonl's windows, the first of each stage left out as
/// start-up): (median over the workers' stage, median over the global stage).
fn stage_tick_rates(run_dir: &std::path::Path) -> (f64, f64) {
    let lines: Vec<ProgressLine> = read_lines(&run_dir.join("metrics/train.jsonl")).expect("train.jsonl");
    let median = |lockstep: bool| {
        let mut v: Vec<f64> =
            lines.iter().filter(|l| l.lockstep == Some(lockstep)).skip(1).map(|l| l.ticks_per_s).collect();
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    (median(false), median(true))
}

/// The remote actors' cost in training throughput: the same short keypoint run (4 views,
/// 6,000 environment steps, both stages) with 0, 2 and 4 of its views on the other host,
/// over a clean link, links delayed 2 ms and 10 ms each way, and one losing 1% of the
/// packets (`impair_link`), all in one bench run. Prints a table of ticks/s per stage;
/// `ADRL_BENCH_OUT=FILE` also writes its rows as JSON (a relative FILE is the workspace
/// root's). Minutes of CPU: not in the suite;
/// `cargo test --release -p adrl-system-tests --test multihost -- --ignored --nocapture remote_throughput`.
#[test]
#[ignore]
fn remote_throughput_bench() {
    let mut rows = Vec::new();
    for (tag, delay_ms, loss_percent) in [("bc", 0, 0), ("b2", 2, 0), ("bt", 10, 0), ("bl", 0, 1)] {
        let Some(hosts) = hosts_or_skip(tag) else { return };
        let link = match (delay_ms, loss_percent) {
            (0, 0) => ImpairedLink::direct("clean".into()),
            _ => impair_link(&hosts, tag, delay_ms, loss_percent)
                .unwrap_or_else(|why| panic!("cannot impair the link: {why}")),
        };
        let label = match (delay_ms, loss_percent) {
            (0, 0) => "clean".to_string(),
            (d, 0) => format!("{d} ms each way"),
            (0, l) => format!("{l}% loss"),
            (d, l) => format!("{d} ms each way, {l}% loss"),
        };
        println!("bench  link {label}: {}", link.what);
        for remote in [0usize, 2, 4] {
            let run_id = format!("multihost-bench-{tag}-{remote}");
            let out = scratch(&run_id);
            let creds = credentials(&out);
            let views: Vec<usize> = (4 - remote..4).collect();
            let o = keypoint_overrides(&out, &views, 2, 6000);
            let run = launch_learner(&hosts, &run_id, &creds("learner"), &o);
            let actors: Vec<LiveRun> = views
                .iter()
                .map(|&w| {
                    let who = match w {
                        2 => "actor2",
                        3 => "actor3",
                        _ => "probe",
                    };
                    remote_actor(&hosts, &link.endpoint, &run_id, w, &creds(who))
                })
                .collect();
            let (status, text) = run.wait_exit(10 * MINUTE);
            assert!(status.is_some_and(|s| s.success()), "{text}");
            for a in actors {
                let _ = a.wait_exit(Duration::from_secs(30));
            }
            let (workers, global) = stage_tick_rates(&out.join(&run_id));
            println!(
                "bench  remote actors {remote}/4, link {label}: {workers:.1} ticks/s (workers' stage), {global:.1} (global stage)"
            );
            rows.push(serde_json::json!({"link": label, "impairment": link.what, "remote_actors": remote,
                "views": 4, "ticks_per_s_workers_stage": workers, "ticks_per_s_global_stage": global}));
        }
    }
    println!("| link | remote actors | ticks/s, workers' stage | ticks/s, global stage |\n|---|---:|---:|---:|");
    for r in &rows {
        println!(
            "| {} | {}/4 | {:.1} | {:.1} |",
            r["link"].as_str().unwrap(),
            r["remote_actors"],
            r["ticks_per_s_workers_stage"].as_f64().unwrap(),
            r["ticks_per_s_global_stage"].as_f64().unwrap()
        );
    }
    if let Ok(path) = std::env::var("ADRL_BENCH_OUT") {
        // cargo runs a test in its package's folder; a relative path is the workspace's.
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path);
        let json = serde_json::to_string_pretty(&rows).unwrap();
        if let Err(e) = std::fs::write(&path, &json) {
            panic!("cannot write ADRL_BENCH_OUT={} ({e}); the rows:\n{json}", path.display());
        }
    }
}

/// One fault of the chaos soak.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Chaos {
    KillLocalActor,
    StopLocalActor,
    KillRemoteActor,
    StopRemoteActor,
    Partition,
    KillLearner,
}

const CHAOS: [Chaos; 6] = [
    Chaos::KillLocalActor,
    Chaos::StopLocalActor,
    Chaos::KillRemoteActor,
    Chaos::StopRemoteActor,
    Chaos::Partition,
    Chaos::KillLearner,
];

fn signal(pid: u32, sig: &str) {
    let _ = Command::new("kill").args([sig, &pid.to_string()]).status();
}

/// A chaos soak across hosts: for `ADRL_SOAK_SECONDS` (default 600) it kills, stops and
/// partitions local and remote actors and the learner at random moments (seed
/// `ADRL_SOAK_SEED`, default 1; the learner at most once a minute, below the supervisor's
/// crash-loop limit), one fault at a time, each followed by the run healing
/// back to four live views (a remote actor that is killed is started again, as its host's
/// service manager would). Then the run is stopped: every received step was stored once,
/// no episode breaks, no lockstep divergence, nothing left behind. It prints what it did.
/// Ten minutes: not in the suite;
/// `cargo test --release -p adrl-system-tests --test multihost -- --ignored --nocapture chaos`.
#[test]
#[ignore]
fn chaos_soak_across_hosts() {
    use rand::{RngExt, SeedableRng};
    let env = |k: &str, d: u64| std::env::var(k).ok().and_then(|v| v.parse().ok()).unwrap_or(d);
    let (seconds, seed) = (env("ADRL_SOAK_SECONDS", 600), env("ADRL_SOAK_SEED", 1));
    let run_id = "multihost-chaos";
    let Some(hosts) = hosts_or_skip("cs") else { return };
    let out = scratch(run_id);
    let creds = credentials(&out);
    let endpoint = LEARNER_ENDPOINT;
    let run = start_keypoint_run(&hosts, &out, run_id, &creds("learner"), 10000, 100000000);
    let start_remote = |w: usize| remote_actor(&hosts, endpoint, run_id, w, &creds(&format!("actor{w}")));
    let mut remote = vec![(2, start_remote(2)), (3, start_remote(3))];
    run.wait_for("live 4/4", 0, MINUTE).unwrap_or_else(|| panic!("never four views:\n{}", run.text()));
    let link = |state: &str| {
        let out = ip(&["-n", &hosts.remote, "link", "set", "vb-cs", state]).unwrap();
        assert!(out.status.success(), "ip link set {state}: {}", String::from_utf8_lossy(&out.stderr));
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut done: Vec<(f64, Chaos)> = Vec::new();
    let mut last_learner_kill = None;
    let t0 = std::time::Instant::now();
    while t0.elapsed().as_secs() < seconds {
        std::thread::sleep(Duration::from_secs_f64(rng.random_range(3.0..10.0)));
        let mut fault = CHAOS[rng.random_range(0..CHAOS.len())];
        // Four learner kills within a minute are a crash loop the supervisor gives up on
        // (by design): the soak kills the learner at most once a minute.
        if fault == Chaos::KillLearner
            && last_learner_kill.is_some_and(|t: std::time::Instant| t.elapsed().as_secs() < 65)
        {
            fault = Chaos::Partition;
        }
        if fault == Chaos::KillLearner {
            last_learner_kill = Some(std::time::Instant::now());
        }
        let (w_local, w_remote) = (rng.random_range(0..2usize), rng.random_range(0..2usize));
        let from = run.len();
        // Each fault waits until the run has noticed it; the healing is looked for after that.
        let noticed_any = |what: &[&str]| {
            run.wait_for_any(what, from, MINUTE)
                .unwrap_or_else(|| panic!("{fault:?} not noticed ({what:?}):\n{}", run.text()))
                .0
        };
        let noticed = |what: &str| noticed_any(&[what]);
        let seen = match fault {
            Chaos::KillLocalActor | Chaos::StopLocalActor => {
                let (_, pid) = run.actor_pid_newest(w_local).expect("a local actor's pid");
                if fault == Chaos::KillLocalActor {
                    signal(pid, "-KILL");
                    // The supervisor may start it again before its deadline passes.
                    noticed_any(&[&format!("actor {w_local} silent for"), &format!("actor {w_local} restarted")])
                } else {
                    signal(pid, "-STOP");
                    let i = noticed(&format!("actor {w_local} silent for"));
                    signal(pid, "-CONT");
                    i
                }
            }
            Chaos::KillRemoteActor | Chaos::StopRemoteActor => {
                let (w, r) = &remote[w_remote];
                let (w, (_, pid)) = (*w, r.actor_pid_newest(*w).expect("a remote actor's pid"));
                signal(pid, if fault == Chaos::KillRemoteActor { "-KILL" } else { "-STOP" });
                let i = noticed(&format!("actor {w} silent for"));
                if fault == Chaos::KillRemoteActor {
                    // Started again once the learner has masked the dead one (a second
                    // claimant of a live view is refused).
                    let _ = std::mem::replace(&mut remote[w_remote], (w, start_remote(w))).1.stop();
                } else {
                    signal(pid, "-CONT");
                }
                i
            }
            Chaos::Partition => {
                link("down");
                let i = noticed("live 2/4");
                std::thread::sleep(Duration::from_secs(2));
                link("up");
                i
            }
            Chaos::KillLearner => {
                sigkill(learner_pid(run_id).expect("the learner's pid"));
                noticed("restarting it from")
            }
        };
        done.push((t0.elapsed().as_secs_f64(), fault));
        // A remote actor that gave up is started again (its host's service manager).
        for (w, r) in remote.iter_mut() {
            if let Ok(Some(_)) = r.child.try_wait() {
                let w = *w;
                let _ = std::mem::replace(r, start_remote(w)).stop();
            }
        }
        run.wait_for("live 4/4", seen, 2 * MINUTE).unwrap_or_else(|| {
            panic!("not healed after {fault:?} at {:.0} s:\n{}", t0.elapsed().as_secs_f64(), run.text())
        });
    }
    let (status, text) = run.stop();
    assert!(status.success(), "{text}");
    for (w, r) in remote {
        let (status, log) = r.wait_exit(Duration::from_secs(30));
        assert!(status.is_some(), "remote actor {w} did not exit after the run:\n{log}");
    }
    let s = summary(&out.join(run_id));
    for w in 0..4 {
        let a = &s["actors"][w];
        assert_eq!(a["stored"], a["received"], "actor {w}: a received step was not stored once: {a}");
        assert_eq!(a["episode_breaks"], 0, "actor {w}: {a}");
    }
    assert_eq!(s["lockstep_divergences"], 0, "{s}");
    remove_and_check_nothing_left(hosts, run_id);
    let mut counts = std::collections::BTreeMap::new();
    for (_, f) in &done {
        *counts.entry(format!("{f:?}")).or_insert(0) += 1;
    }
    println!(
        "chaos soak, seed {seed}, {:.0} s: {} faults {counts:?}; every one healed to 4 live views; env steps {}, ticks {}, updates {}; per actor stored = received {:?}; episode breaks 0; lockstep divergences 0; nothing left behind",
        t0.elapsed().as_secs_f64(),
        done.len(),
        s["env_steps"],
        s["tick"],
        s["updates"],
        (0..4).map(|w| s["actors"][w]["stored"].as_u64().unwrap_or(0)).collect::<Vec<_>>()
    );
}
