//! The CUDA build (`. launch/setup.sh --cuda`, which sets ADRL_CUDA=1): link libtorch_cuda
//! into the adrl binary for real. torch-sys asks for it, but nothing calls into it, so the
//! linker's --as-needed drops it and every build would be CPU-only; its CUDA kernels and
//! device hooks register themselves when the library loads. torch-sys's link-search path
//! (the CUDA libtorch's lib/) reaches this link too.
//!
//! Every build: the commit it is built from (`ADRL_COMMIT`), and export `mkl_serv_intel_cpu_true` from the binary, so that libtorch's MKL
//! calls adrl's answer instead of its own (launch/src/mkl_dispatch.rs says why).
fn main() {
    // The commit a run archive names as the build that archived it (launch/src/archive.rs).
    let commit = std::process::Command::new("git")
        .args(["rev-parse", "--short=12", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=ADRL_COMMIT={commit}");
    for git in ["../.git/HEAD", "../.git/refs/heads"] {
        println!("cargo:rerun-if-changed={git}");
    }
    println!("cargo:rustc-link-arg-bins=-Wl,--export-dynamic-symbol=mkl_serv_intel_cpu_true");
    println!("cargo:rerun-if-env-changed=ADRL_CUDA");
    if std::env::var("ADRL_CUDA").as_deref() == Ok("1") {
        for arg in ["-Wl,--no-as-needed", "-ltorch_cuda", "-Wl,--as-needed"] {
            println!("cargo:rustc-link-arg-bins={arg}");
        }
    }
}
