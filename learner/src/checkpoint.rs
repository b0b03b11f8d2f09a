//! Checkpoints: every network, target network and Adam state as one tensor file, plus the
//! learner's position (tick, updates, schedule, exploration levels, counters) as JSON, and
//! optionally the replay memories. Written to a temporary folder and renamed into place, so
//! a crash mid-write never leaves a half checkpoint behind the name `checkpoint`.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::algorithms::Method;
use crate::replay::Replay;

/// What must match between the run that wrote a checkpoint and the one that loads it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Compatibility {
    pub algo: String,
    pub task: String,
    pub views: usize,
    pub action_dim: usize,
    pub frame_size: usize,
    pub frame_stack: usize,
    pub net: String,
    /// The observation kind and, for ADRL, the routing of its global stage (both change
    /// the networks' shapes).
    #[serde(default)]
    pub observation: String,
}

impl Compatibility {
    pub fn of(cfg: &adrl_common::config::Config, action_dim: usize) -> Compatibility {
        let n = &cfg.net;
        Compatibility {
            algo: cfg.run.algo.name().to_string(),
            task: cfg.env.task.name().to_string(),
            views: cfg.run.actors,
            action_dim,
            frame_size: cfg.env.frame_size,
            frame_stack: cfg.env.frame_stack,
            net: format!(
                "strides {:?} filters {} kernel {} bottleneck {} vector encoder {:?} fc {:?} global stage {:?}",
                n.conv_strides,
                n.conv_filters,
                n.conv_kernel,
                n.bottleneck,
                n.vector_encoder,
                n.fc,
                cfg.adrl.global_stage
            ),
            observation: cfg.env.observation.name().to_string(),
        }
    }
}

/// A folder of saved networks in a run folder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Snapshot {
    /// `checkpoint/`: the whole learner at its last checkpoint (resume; the final policy).
    Latest,
    /// `best/`: the policy of the best in-training evaluation so far ([`BestPolicy`]), for
    /// `adrl eval --best`: a DDPG-family policy swings by hundreds between evaluations, so
    /// the final one may have lost what an earlier one could do. No replay.
    Best,
}

impl Snapshot {
    pub fn name(self) -> &'static str {
        match self {
            Snapshot::Latest => "checkpoint",
            Snapshot::Best => "best",
        }
    }

    pub fn dir(self, run_dir: &Path) -> PathBuf {
        run_dir.join(self.name())
    }

    /// Where a save writes before it renames, and where the one it replaces waits.
    fn tmp_and_old(self, run_dir: &Path) -> (PathBuf, PathBuf) {
        (run_dir.join(format!("{}.tmp", self.name())), run_dir.join(format!("{}.old", self.name())))
    }
}

/// `best/state.json`: the in-training evaluation the saved policy scored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BestPolicy {
    pub env_steps: u64,
    pub episodes: usize,
    pub mean_return: f64,
    pub mean_distance: f64,
}

/// The best in-training evaluation saved so far, if a complete `best/` holds one.
pub fn best_so_far(run_dir: &Path) -> Option<BestPolicy> {
    recover_swap(Snapshot::Best, run_dir);
    let dir = Snapshot::Best.dir(run_dir);
    if !dir.join("COMPLETE").exists() {
        return None;
    }
    serde_json::from_slice(&std::fs::read(dir.join("state.json")).ok()?).ok()
}

/// Check, before any process starts, that `run_dir` holds a complete checkpoint that this
/// config can load: marker, compatibility, state and a readable tensor file.
pub fn validate(run_dir: &Path, compat: &Compatibility) -> Result<()> {
    validate_meta(Snapshot::Latest, run_dir, compat)?;
    load_tensors(run_dir).map(|_| ())
}

const FIX: &str = "delete the run folder's checkpoint/ to start over, or resume another run";

pub fn load_tensors(run_dir: &Path) -> Result<HashMap<String, Tensor>> {
    load_tensors_of(Snapshot::Latest, run_dir)
}

fn load_tensors_of(snapshot: Snapshot, run_dir: &Path) -> Result<HashMap<String, Tensor>> {
    let dir = snapshot.dir(run_dir);
    let t = Tensor::load_multi(dir.join("tensors.ot")).map_err(|e| {
        let first = e.to_string().lines().next().unwrap_or("").to_string();
        anyhow::anyhow!("checkpoint {} is corrupt (tensors.ot: {first}); {FIX}", dir.display())
    })?;
    Ok(t.into_iter().collect())
}

fn validate_meta(snapshot: Snapshot, run_dir: &Path, compat: &Compatibility) -> Result<()> {
    recover_swap(snapshot, run_dir);
    let dir = snapshot.dir(run_dir);
    let fix = FIX;
    if !dir.join("COMPLETE").exists() {
        match snapshot {
            Snapshot::Latest => {
                bail!("no complete checkpoint in {} (nothing to resume); start without --resume", dir.display())
            }
            Snapshot::Best => bail!(
                "no best policy in {} (it is saved at the in-training evaluations, eval.every_steps); evaluate the final one without --best",
                dir.display()
            ),
        }
    }
    let saved: Compatibility = serde_json::from_slice(&std::fs::read(dir.join("compat.json"))?)
        .map_err(|e| anyhow::anyhow!("checkpoint {} is corrupt (compat.json: {e}); {fix}", dir.display()))?;
    if &saved != compat {
        bail!(
            "checkpoint {} comes from an incompatible config (saved {saved:?}, now {compat:?}); resume with the run's own config.toml",
            dir.display()
        );
    }
    serde_json::from_slice::<serde_json::Value>(&std::fs::read(dir.join("state.json"))?)
        .map_err(|e| anyhow::anyhow!("checkpoint {} is corrupt (state.json: {e}); {fix}", dir.display()))?;
    Ok(())
}

pub fn checkpoint_dir(run_dir: &Path) -> PathBuf {
    Snapshot::Latest.dir(run_dir)
}

/// Finish a swap that a kill interrupted: `save` renames `checkpoint` to `checkpoint.old`
/// before it renames the new one into place, so between the two only the old one exists.
/// Called before anything looks for a checkpoint.
pub fn recover_interrupted_swap(run_dir: &Path) {
    recover_swap(Snapshot::Latest, run_dir);
}

fn recover_swap(snapshot: Snapshot, run_dir: &Path) {
    let (dir, (tmp, old)) = (snapshot.dir(run_dir), snapshot.tmp_and_old(run_dir));
    if !dir.exists() && old.join("COMPLETE").exists() {
        // The new one, if it was complete, is the newer; else the old one.
        let newest = if tmp.join("COMPLETE").exists() { tmp } else { old };
        let _ = std::fs::rename(newest, &dir);
    }
}

/// Save the method's tensors and `state` atomically under `run_dir/<snapshot>`, with
/// `with_replays` its replay memories too.
pub fn save<S: Serialize>(
    snapshot: Snapshot,
    run_dir: &Path,
    compat: &Compatibility,
    state: &S,
    method: &dyn Method,
    with_replays: bool,
    beat: &dyn Fn(),
) -> Result<()> {
    recover_swap(snapshot, run_dir);
    let (dir, (tmp, old)) = (snapshot.dir(run_dir), snapshot.tmp_and_old(run_dir));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    let named = method.checkpoint_tensors();
    let refs: Vec<(&str, &Tensor)> = named.iter().map(|(n, t)| (n.as_str(), t)).collect();
    Tensor::save_multi(&refs, tmp.join("tensors.ot")).context("writing checkpoint tensors")?;
    std::fs::write(tmp.join("compat.json"), serde_json::to_vec_pretty(compat)?)?;
    std::fs::write(tmp.join("state.json"), serde_json::to_vec_pretty(state)?)?;
    if with_replays {
        let f = std::fs::File::create(tmp.join("replay.bin"))?;
        let mut w = std::io::BufWriter::new(Beating { inner: f, beat });
        bincode::serde::encode_into_std_write(method.replays(), &mut w, bincode::config::standard())
            .context("writing the replay memories")?;
        // Dropping a BufWriter would swallow the last write's error (a full disk): the
        // marker below must not vouch for a short file.
        w.flush().context("writing the replay memories")?;
    }
    // Marker written last: a folder without it is not a checkpoint.
    std::fs::write(tmp.join("COMPLETE"), b"ok")?;
    let _ = std::fs::remove_dir_all(&old);
    if dir.exists() {
        std::fs::rename(&dir, &old)?;
    }
    std::fs::rename(&tmp, &dir)?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// Save the method as `run_dir/best`, the policy that scored `best` (no replay).
pub fn save_best(run_dir: &Path, compat: &Compatibility, best: &BestPolicy, method: &dyn Method) -> Result<()> {
    save(Snapshot::Best, run_dir, compat, best, method, false, &|| {})
}

/// A writer (or reader) that calls `beat` before each write (read) it passes on: the
/// replay memories can take longer to write or read than an actor waits in silence, and
/// `beat` sends it a keep-alive.
struct Beating<'a, T> {
    inner: T,
    beat: &'a dyn Fn(),
}

impl<W: Write> Write for Beating<'_, W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        (self.beat)();
        self.inner.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl<R: std::io::Read> std::io::Read for Beating<'_, R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        (self.beat)();
        self.inner.read(buf)
    }
}

/// Load `run_dir/<snapshot>`'s networks into the given (freshly built) method and return
/// the saved state; every error says what to do. The replay memories, if saved, come back
/// with `load_replays` (a resumed learner reads them once its ports are open).
pub fn load<S: for<'de> Deserialize<'de>>(
    snapshot: Snapshot,
    run_dir: &Path,
    compat: &Compatibility,
    method: &mut dyn Method,
) -> Result<S> {
    validate_meta(snapshot, run_dir, compat)?;
    let dir = snapshot.dir(run_dir);
    let fix = FIX;
    let state: S = serde_json::from_slice(&std::fs::read(dir.join("state.json"))?)
        .map_err(|e| anyhow::anyhow!("checkpoint {} is corrupt (state.json: {e}); {fix}", dir.display()))?;
    let tensors = load_tensors_of(snapshot, run_dir)?;
    method
        .load_checkpoint_tensors(&tensors)
        .map_err(|e| anyhow::anyhow!("checkpoint {}: {e:#}; {fix}", dir.display()))?;
    Ok(state)
}

/// Load the replay memories saved in `run_dir/<snapshot>` (after `load`), calling `beat`
/// as it reads: a large replay takes longer to decode than an actor waits in silence.
/// False when the snapshot holds none (`runtime.checkpoint_replay = false`).
pub fn load_replays(snapshot: Snapshot, run_dir: &Path, method: &mut dyn Method, beat: &dyn Fn()) -> Result<bool> {
    let dir = snapshot.dir(run_dir);
    if !dir.join("replay.bin").exists() {
        return Ok(false);
    }
    let fix = FIX;
    let f = std::fs::File::open(dir.join("replay.bin"))?;
    let mut r = std::io::BufReader::new(Beating { inner: f, beat });
    let replays: Vec<Replay> = bincode::serde::decode_from_std_read(&mut r, bincode::config::standard())
        .map_err(|e| anyhow::anyhow!("checkpoint {} is corrupt (replay.bin: {e}); {fix}", dir.display()))?;
    method.restore_replays(replays).map_err(|e| anyhow::anyhow!("checkpoint {}: {e:#}; {fix}", dir.display()))?;
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;
    use adrl_common::config::{Algo, Config};

    fn all_params(m: &dyn Method) -> Vec<f32> {
        m.checkpoint_tensors()
            .iter()
            .filter(|(k, _)| !k.contains(".steps"))
            .flat_map(|(_, t)| adrl_common::nets::to_vec(t))
            .collect()
    }

    /// `algo` on 16-pixel frames with tiny networks (3 views; DDPG 1), three actions.
    fn tiny(algo: Algo) -> Config {
        let mut cfg = Config::default();
        cfg.run.algo = algo;
        cfg.run.actors = if algo == Algo::Ddpg { 1 } else { 3 };
        cfg.env.frame_size = 16;
        cfg.net.conv_strides = vec![2, 2];
        cfg.net.conv_filters = 4;
        cfg.net.bottleneck = 8;
        cfg.net.fc = vec![8];
        cfg.ddpg.replay_capacity = 64;
        cfg
    }

    fn build(cfg: &Config) -> Box<dyn Method> {
        let obs = adrl_common::envs::ObsShape::Pixels { side: cfg.env.frame_size };
        crate::algorithms::build(cfg, adrl_common::envs::TaskShape { action_dim: 3, obs }, tch::Device::Cpu).unwrap()
    }

    #[test]
    fn every_algorithms_networks_and_optimisers_survive_a_checkpoint() {
        for algo in Algo::ALL {
            let cfg = tiny(algo);
            let compat = Compatibility::of(&cfg, 3);
            let saved = build(&cfg);
            // Non-zero Adam moments, so that loading them is seen (the named tensors share
            // storage with the optimisers' buffers).
            tch::no_grad(|| {
                for (k, mut t) in saved.checkpoint_tensors() {
                    if k.contains("opt.m.") || k.contains("opt.v.") {
                        t.copy_(&t.rand_like());
                    }
                }
            });
            let dir = std::env::temp_dir().join(format!("adrl-ckpt-test-{}-{}", algo.name(), std::process::id()));
            let _ = std::fs::remove_dir_all(&dir);
            std::fs::create_dir_all(&dir).unwrap();
            let beats = std::cell::Cell::new(0);
            let beat = || beats.set(beats.get() + 1);
            save(Snapshot::Latest, &dir, &compat, &serde_json::json!({"tick": 7}), saved.as_ref(), true, &beat)
                .unwrap();
            assert!(beats.get() > 0, "{algo:?}: writing the replays sent no keep-alive");
            // Fresh networks start from other random weights; loading must make them equal.
            let mut loaded = build(&cfg);
            assert_ne!(all_params(saved.as_ref()), all_params(loaded.as_ref()), "{algo:?}");
            let state: serde_json::Value = load(Snapshot::Latest, &dir, &compat, loaded.as_mut()).unwrap();
            assert_eq!(state["tick"], 7);
            beats.set(0);
            assert!(load_replays(Snapshot::Latest, &dir, loaded.as_mut(), &beat).unwrap(), "{algo:?}");
            assert!(beats.get() > 0, "{algo:?}: reading the replays sent no keep-alive");
            assert_eq!(
                all_params(saved.as_ref()),
                all_params(loaded.as_ref()),
                "{algo:?}: weights or optimiser moments differ"
            );
            assert_eq!(saved.replays().len(), loaded.replays().len(), "{algo:?}: replay memories");
            // Another algorithm's checkpoint is refused by name.
            let mut other = cfg.clone();
            other.run.algo = if algo == Algo::Adrl { Algo::FtComb } else { Algo::Adrl };
            other.run.actors = 3;
            let err = load::<serde_json::Value>(
                Snapshot::Latest,
                &dir,
                &Compatibility::of(&other, 3),
                build(&other).as_mut(),
            );
            assert!(err.is_err_and(|e| e.to_string().contains("incompatible config")), "{algo:?}");
            // A kill between the two renames of a save leaves only checkpoint.old: it is
            // found again, not reported as missing.
            std::fs::rename(checkpoint_dir(&dir), dir.join("checkpoint.old")).unwrap();
            let mut again = build(&cfg);
            let state: serde_json::Value = load(Snapshot::Latest, &dir, &compat, again.as_mut()).unwrap();
            assert_eq!(state["tick"], 7, "{algo:?}: the interrupted swap lost the checkpoint");
            assert!(load_replays(Snapshot::Latest, &dir, again.as_mut(), &|| {}).unwrap(), "{algo:?}");
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    #[test]
    fn the_best_policy_is_saved_beside_the_checkpoint_and_loads_alone() {
        let cfg = tiny(Algo::Ddpg);
        let compat = Compatibility::of(&cfg, 3);
        let dir = std::env::temp_dir().join(format!("adrl-best-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        assert_eq!(best_so_far(&dir), None);
        let err = load::<BestPolicy>(Snapshot::Best, &dir, &compat, build(&cfg).as_mut());
        assert!(err.is_err_and(|e| e.to_string().contains("no best policy")));
        let (best_net, last_net) = (build(&cfg), build(&cfg));
        let best = BestPolicy { env_steps: 5000, episodes: 10, mean_return: 42.0, mean_distance: 3.0 };
        save_best(&dir, &compat, &best, best_net.as_ref()).unwrap();
        save(Snapshot::Latest, &dir, &compat, &serde_json::json!({"tick": 9}), last_net.as_ref(), false, &|| {})
            .unwrap();
        assert_eq!(best_so_far(&dir), Some(best.clone()));
        // Each snapshot loads its own networks.
        let mut loaded = build(&cfg);
        let state: BestPolicy = load(Snapshot::Best, &dir, &compat, loaded.as_mut()).unwrap();
        assert_eq!(state, best);
        assert_eq!(all_params(loaded.as_ref()), all_params(best_net.as_ref()));
        assert_ne!(all_params(loaded.as_ref()), all_params(last_net.as_ref()));
        // A better one replaces it; a kill between the renames leaves best.old, found again.
        let better = BestPolicy { mean_return: 50.0, ..best };
        save_best(&dir, &compat, &better, last_net.as_ref()).unwrap();
        std::fs::rename(Snapshot::Best.dir(&dir), dir.join("best.old")).unwrap();
        assert_eq!(best_so_far(&dir), Some(better));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
