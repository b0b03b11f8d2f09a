//! The two builds and `net.device = "cuda"`. The CPU build (target/) refuses CUDA in one line
//! naming the cause and the fix; the CUDA build (`. launch/setup.sh --cuda && adrl_build`,
//! target/cuda/) has libtorch_cuda loaded and counts the devices it sees, and with none
//! refuses CUDA for that reason instead. The CUDA build's test runs only where that build
//! exists (it is a 4.7 GB install and a second full build): skipped with a message otherwise.

use std::path::Path;
use std::process::Command;

use adrl_system_tests::*;

fn doctor(bin: &Path) -> String {
    let o = Command::new(bin).arg("doctor").output().unwrap();
    assert!(o.status.success(), "adrl doctor failed: {}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// `adrl train` with net.device = "cuda" fails before anything starts: its one-line error.
fn cuda_refusal(bin: &Path, out: &Path) -> String {
    let o = Command::new(bin)
        .args(["train", "--set", &format!("run.out_dir=\"{}\"", out.display()), "--set", "net.device=\"cuda\""])
        .output()
        .unwrap();
    assert!(!o.status.success(), "net.device = \"cuda\" trained on a machine without a GPU");
    let err = String::from_utf8_lossy(&o.stderr).trim().to_string();
    assert_eq!(err.lines().count(), 1, "not one line: {err}");
    assert!(!err.contains("panicked"), "{err}");
    let written: Vec<_> = std::fs::read_dir(out).unwrap().flatten().map(|e| e.file_name()).collect();
    assert!(written.is_empty(), "a refused start wrote {written:?}");
    err
}

/// "CUDA build, N devices" from doctor's torch line, or None for a CPU-only build.
fn cuda_devices(doctor: &str) -> Option<u64> {
    let line = doctor.lines().find(|l| l.starts_with("torch")).expect("doctor prints a torch line");
    let (_, rest) = line.split_once("CUDA build, ")?;
    rest.split_whitespace().next()?.parse().ok()
}

#[test]
fn this_build_refuses_cuda_in_one_line_naming_the_cause() {
    let bin = adrl_bin();
    let report = doctor(&bin);
    match cuda_devices(&report) {
        None => {
            assert!(report.contains("CPU-only build") && report.contains("setup.sh --cuda"), "{report}");
            let err = cuda_refusal(&bin, &scratch("cuda-refused"));
            assert!(err.contains("CPU-only build") && err.contains("setup.sh --cuda"), "{err}");
        }
        Some(0) => {
            let err = cuda_refusal(&bin, &scratch("cuda-refused"));
            assert!(err.contains("sees no CUDA device"), "{err}");
        }
        Some(n) => println!("skipped: this build sees {n} CUDA devices, so it does not refuse CUDA"),
    }
}

#[test]
fn the_cuda_build_links_libtorch_cuda_and_counts_its_devices() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let bin = root.join("target/cuda/release/adrl");
    if !bin.exists() {
        println!("skipped: no CUDA build at {} (. launch/setup.sh --cuda && adrl_build makes it)", bin.display());
        return;
    }
    let report = doctor(&bin);
    let devices =
        cuda_devices(&report).unwrap_or_else(|| panic!("the CUDA build has no libtorch_cuda loaded:\n{report}"));
    assert!(report.contains("libtorch-2.13.0-cuda"), "the CUDA build loads another libtorch:\n{report}");
    println!("the CUDA build sees {devices} devices");
    if devices == 0 {
        let err = cuda_refusal(&bin, &scratch("cuda-build-refused"));
        assert!(err.contains("sees no CUDA device") && !err.contains("CPU-only"), "{err}");
    }
}
