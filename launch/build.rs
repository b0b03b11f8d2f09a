//! The CUDA build (`. launch/setup.sh --cuda`, which sets ADRL_CUDA=1): link libtorch_cuda
//! into the adrl binary for real. torch-sys asks for it, but nothing calls into it, so the
//! linker's --as-needed drops it and every build would be CPU-only; its CUDA kernels and
//! device hooks register themselves when the library loads. torch-sys's link-search path
//! (the CUDA libtorch's lib/) reaches this link too.
//!
//! Every build: export `mkl_serv_intel_cpu_true` from the binary, so that libtorch's MKL
//! calls adrl's answer instead of its own (launch/src/mkl_dispatch.rs says why).
fn main() {
    println!("cargo:rustc-link-arg-bins=-Wl,--export-dynamic-symbol=mkl_serv_intel_cpu_true");
    println!("cargo:rerun-if-env-changed=ADRL_CUDA");
    if std::env::var("ADRL_CUDA").as_deref() == Ok("1") {
        for arg in ["-Wl,--no-as-needed", "-ltorch_cuda", "-Wl,--as-needed"] {
            println!("cargo:rustc-link-arg-bins={arg}");
        }
    }
}
