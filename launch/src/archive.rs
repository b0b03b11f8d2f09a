//! Run archives: the results of finished runs, kept apart from their networks and replay,
//! small enough to commit. What `adrl report` and `adrl plot` read of a run, with its
//! metrics zstd-compressed (`metrics/*.jsonl.zst`, read transparently by
//! `records::read_lines`) and a `manifest.json` naming each file's size and sha256 and the
//! build that archived it. `adrl archive DIR...` compacts archives written before.

use std::path::{Path, PathBuf};

use adrl_learner::records::compressed_name;
use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// What a report reads of a run (`report::load_run`), and the progress lines (attention,
/// saturation and Q against return over training, for `adrl plot`).
const FILES: [&str; 5] =
    ["config.toml", "summary.json", "metrics/episodes.jsonl", "metrics/eval.jsonl", "metrics/train.jsonl"];

/// The folders of evaluation results (`eval::result_path_of`): every file in them is kept.
const EVAL_FOLDERS: [&str; 2] = ["eval", "eval-best"];

/// The version of the archive layout `manifest.json` describes.
const FORMAT: u32 = 1;

/// zstd level: ~10x on these files, a second or two for a 100k-step run's metrics.
const LEVEL: i32 = 12;

/// `manifest.json` of an archived run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: u32,
    /// The commit of the adrl build that archived the run (not necessarily the one that
    /// trained it: the run's own `config.toml` and `summary.json` say how it was made).
    pub archived_by: String,
    pub files: Vec<ArchivedFile>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArchivedFile {
    /// Relative to the run's archive folder.
    pub path: String,
    pub bytes: u64,
    pub sha256: String,
}

/// `adrl archive`: compact run archives written before archives were compressed.
#[derive(clap::Args, Debug)]
pub struct ArchiveArgs {
    /// Archived run folders, or folders holding them (e.g. results/ladder/runs)
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
}

pub fn run(args: ArchiveArgs) -> Result<()> {
    let runs = crate::report::find_runs(&args.dirs)?;
    let (mut before, mut after) = (0u64, 0u64);
    for r in &runs {
        before += tree_bytes(r)?;
        compact(r)?;
        after += tree_bytes(r)?;
    }
    println!(
        "[archive] {} run folders: {:.1} MB -> {:.1} MB, each with manifest.json",
        runs.len(),
        before as f64 / 1e6,
        after as f64 / 1e6
    );
    Ok(())
}

/// Copy a finished run's results (and all its evaluations) to `to`, replacing what was
/// there; written beside it first, so an interrupted copy leaves the old one whole. A file
/// the archive has and the run lacks is kept (a run folder from an older build, or one
/// pruned by hand, must not thin the committed archive out).
pub fn store(run: &Path, to: &Path) -> Result<()> {
    // (Run ids hold dots, "noise0.01": no with_extension.)
    let tmp = to.with_file_name(format!("{}.tmp", to.file_name().context("an archive folder")?.to_string_lossy()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir_all(tmp.join("metrics"))?;
    std::fs::create_dir_all(tmp.join("eval"))?;
    for f in FILES {
        if run.join(f).exists() {
            std::fs::copy(run.join(f), tmp.join(f)).with_context(|| format!("archiving {}", run.join(f).display()))?;
        }
    }
    for folder in EVAL_FOLDERS {
        for e in std::fs::read_dir(run.join(folder)).into_iter().flatten().flatten() {
            let path = e.path();
            if path.extension().is_some_and(|x| x == "json") {
                std::fs::create_dir_all(tmp.join(folder))?;
                std::fs::copy(&path, tmp.join(folder).join(e.file_name()))?;
            }
        }
    }
    if to.exists() {
        keep_what_only_the_archive_has(to, &tmp)?;
        std::fs::remove_dir_all(to)?;
    }
    compact(&tmp)?;
    std::fs::rename(&tmp, to).with_context(|| format!("archiving {} in {}", run.display(), to.display()))?;
    Ok(())
}

/// Copy into `tmp` each file of the archive `to` (plain or compressed) that `tmp` lacks.
fn keep_what_only_the_archive_has(to: &Path, tmp: &Path) -> Result<()> {
    let archived_evals = EVAL_FOLDERS.iter().flat_map(|folder| {
        let files = std::fs::read_dir(to.join(folder)).into_iter().flatten().flatten();
        files.map(move |e| Path::new(folder).join(e.file_name()))
    });
    let kept = FILES.iter().map(PathBuf::from).chain(archived_evals);
    for f in kept {
        let (plain, zst) = (tmp.join(&f), compressed_name(&tmp.join(&f)));
        if plain.exists() || zst.exists() {
            continue;
        }
        if let Some(folder) = plain.parent() {
            std::fs::create_dir_all(folder)?;
        }
        for (from, into) in [(to.join(&f), plain), (compressed_name(&to.join(&f)), zst)] {
            if from.is_file() {
                std::fs::copy(&from, &into).with_context(|| format!("keeping {} in the archive", from.display()))?;
            }
        }
    }
    Ok(())
}

/// Compress an archived run's metrics in place (each written and read back before the
/// plain file goes) and write its manifest.
pub fn compact(dir: &Path) -> Result<()> {
    for f in FILES.iter().filter(|f| f.ends_with(".jsonl")) {
        let plain = dir.join(f);
        if !plain.exists() {
            continue;
        }
        let text = std::fs::read(&plain)?;
        let packed = zstd::encode_all(text.as_slice(), LEVEL).with_context(|| format!("compressing {f}"))?;
        if zstd::decode_all(packed.as_slice()).ok().as_deref() != Some(text.as_slice()) {
            bail!("compressing {} did not read back; the plain file is kept", plain.display());
        }
        std::fs::write(compressed_name(&plain), packed)?;
        std::fs::remove_file(&plain)?;
    }
    let manifest = Manifest { format: FORMAT, archived_by: env!("ADRL_COMMIT").to_string(), files: listed(dir)? };
    std::fs::write(dir.join("manifest.json"), serde_json::to_string_pretty(&manifest)? + "\n")?;
    Ok(())
}

/// Every file of an archived run but the manifest, sorted, with its size and sha256.
fn listed(dir: &Path) -> Result<Vec<ArchivedFile>> {
    let mut files = Vec::new();
    for sub in ["", "metrics"].into_iter().chain(EVAL_FOLDERS) {
        for e in std::fs::read_dir(dir.join(sub)).into_iter().flatten().flatten() {
            let path = e.path();
            if !path.is_file() || e.file_name() == "manifest.json" {
                continue;
            }
            let bytes = std::fs::read(&path)?;
            let rel = Path::new(sub).join(e.file_name()).to_string_lossy().into_owned();
            let sha256 = Sha256::digest(&bytes).iter().map(|b| format!("{b:02x}")).collect();
            files.push(ArchivedFile { path: rel, bytes: bytes.len() as u64, sha256 });
        }
    }
    files.sort_by(|a, b| a.path.cmp(&b.path));
    Ok(files)
}

/// Bytes of the files in a folder and its subfolders.
fn tree_bytes(dir: &Path) -> Result<u64> {
    let mut n = 0;
    for e in std::fs::read_dir(dir)?.flatten() {
        let m = e.metadata()?;
        n += if m.is_dir() { tree_bytes(&e.path())? } else { m.len() };
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(p: PathBuf, text: &str) {
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, text).unwrap();
    }

    #[test]
    fn storing_a_run_again_replaces_its_files_and_keeps_what_only_the_archive_has() {
        let root = std::env::temp_dir().join(format!("adrl-archive-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let (run, to) = (root.join("run"), root.join("archive").join("r-noise0.01"));
        for f in ["config.toml", "summary.json", "metrics/episodes.jsonl", "metrics/train.jsonl"] {
            write(run.join(f), "first\n");
        }
        write(run.join("eval/noise0.01.json"), "first");
        write(run.join("eval-best/noise0.01-seed1000.json"), "best");
        store(&run, &to).unwrap();
        let lines = |f: &str| adrl_learner::records::read_metrics_text(&to.join(f)).unwrap();
        assert_eq!(lines("metrics/train.jsonl"), "first\n");
        assert!(!to.join("metrics/train.jsonl").exists(), "archived compressed");

        // The run folder of an older build: no train.jsonl, one evaluation fewer, new summary.
        std::fs::remove_file(run.join("metrics/train.jsonl")).unwrap();
        std::fs::remove_file(run.join("eval/noise0.01.json")).unwrap();
        std::fs::remove_dir_all(run.join("eval-best")).unwrap();
        write(run.join("summary.json"), "second");
        write(run.join("eval/noise0.05.json"), "second");
        store(&run, &to).unwrap();
        let read = |f: &str| std::fs::read_to_string(to.join(f)).unwrap();
        assert_eq!(read("summary.json"), "second", "the run's own files replace the archived ones");
        assert_eq!(lines("metrics/train.jsonl"), "first\n", "a file only the archive has is kept");
        assert_eq!(read("eval/noise0.01.json"), "first");
        assert_eq!(read("eval/noise0.05.json"), "second");
        assert_eq!(read("eval-best/noise0.01-seed1000.json"), "best", "the best policy's results are kept too");
        let m: Manifest = serde_json::from_slice(&std::fs::read(to.join("manifest.json")).unwrap()).unwrap();
        assert!(m.files.iter().any(|f| f.path == "eval-best/noise0.01-seed1000.json"), "listed in the manifest");
        assert!(!to.with_file_name("r-noise0.01.tmp").exists());
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn the_manifest_names_every_file_with_its_hash_and_compacting_twice_changes_nothing() {
        let dir = std::env::temp_dir().join(format!("adrl-compact-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        write(dir.join("config.toml"), "[run]\n");
        write(dir.join("metrics/eval.jsonl"), &"{\"step\":5000,\"mean_return\":1.5}\n".repeat(200));
        compact(&dir).unwrap();
        let m: Manifest = serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
        let paths: Vec<&str> = m.files.iter().map(|f| f.path.as_str()).collect();
        assert_eq!(paths, ["config.toml", "metrics/eval.jsonl.zst"]);
        let zst = std::fs::read(dir.join("metrics/eval.jsonl.zst")).unwrap();
        assert_eq!(m.files[1].bytes, zst.len() as u64);
        assert!(zst.len() < 200, "{} bytes", zst.len());
        assert_eq!(m.files[1].sha256, Sha256::digest(&zst).iter().map(|b| format!("{b:02x}")).collect::<String>());
        compact(&dir).unwrap();
        let again: Manifest = serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
        assert_eq!(again, m);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
