//! MKL's code paths on AMD processors.
//!
//! libtorch's CPU matrix products are MKL's sgemm, linked into libtorch_cpu.so. MKL picks
//! its kernels by asking `mkl_serv_intel_cpu_true()` whether the processor is Intel's; on
//! an AMD one (this project's machine is an AVX-512 EPYC) the answer is no and it takes its
//! generic "def" kernels, which pack both operands before multiplying. The AVX-512 kernels
//! it would take on an Intel processor run on any CPU with the instructions, and do not
//! pack at this project's sizes: measured here, a 256x256 by 256x100 product 158 -> 135 us,
//! 256x315 by 315x100 207 -> 170 us on one thread (`docs/bench.md`).
//!
//! The adrl binary defines the symbol itself and exports it (`launch/build.rs`), so the
//! dynamic linker binds libtorch's call to this one: MKL takes the Intel dispatch on every
//! processor with the instructions it needs (it still checks AVX2 / AVX-512 itself). On an
//! Intel processor nothing changes. `ADRL_MKL_OWN_DISPATCH=1` gives MKL's own answer back
//! (for an A/B, or a processor where the Intel paths misbehave).

use std::ffi::c_int;
use std::sync::OnceLock;

/// The variable that restores MKL's own vendor check.
pub const OWN_DISPATCH_VAR: &str = "ADRL_MKL_OWN_DISPATCH";

/// Whether this process lets MKL's vendor check stand (`ADRL_MKL_OWN_DISPATCH=1`).
pub fn own_dispatch() -> bool {
    static OWN: OnceLock<bool> = OnceLock::new();
    *OWN.get_or_init(|| std::env::var(OWN_DISPATCH_VAR).as_deref() == Ok("1"))
}

/// MKL's "is this an Intel processor" (1 yes, 0 no), answered for MKL: yes, unless
/// `ADRL_MKL_OWN_DISPATCH=1`, where the answer is the CPUID vendor string's.
///
/// SAFETY of the export: MKL calls it with no arguments and reads an int, as declared in
/// its own service layer; it touches no state MKL owns.
#[unsafe(no_mangle)]
pub extern "C" fn mkl_serv_intel_cpu_true() -> c_int {
    if own_dispatch() { c_int::from(vendor_is_intel()) } else { 1 }
}

fn vendor_is_intel() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        // CPUID leaf 0 (the vendor string) exists on every x86_64 processor.
        let r = std::arch::x86_64::__cpuid(0);
        let vendor: Vec<u8> = [r.ebx, r.edx, r.ecx].iter().flat_map(|x| x.to_le_bytes()).collect();
        vendor == b"GenuineIntel"
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// One line for `adrl doctor`: which dispatch MKL gets, and the sgemm rate it gives on one
/// thread at a size the networks use.
pub fn summary() -> String {
    let who = if own_dispatch() {
        format!("MKL's own vendor check ({OWN_DISPATCH_VAR}=1)")
    } else if vendor_is_intel() {
        "an Intel processor: MKL's own dispatch".to_string()
    } else {
        format!("MKL takes its Intel code paths on this processor (answered by adrl; {OWN_DISPATCH_VAR}=1 to undo)")
    };
    format!("{who}; {:.0} GFLOP/s on one thread (256x256 by 256x100)", sgemm_rate())
}

/// Single-thread GFLOP/s of a 256x256 by 256x100 product through libtorch.
fn sgemm_rate() -> f64 {
    let outer = tch::get_num_threads();
    tch::set_num_threads(1);
    let a = tch::Tensor::ones([256, 256], (tch::Kind::Float, tch::Device::Cpu));
    let b = tch::Tensor::ones([256, 100], (tch::Kind::Float, tch::Device::Cpu));
    let mut c = a.matmul(&b);
    let n = 2000;
    let t0 = std::time::Instant::now();
    for _ in 0..n {
        c = a.matmul(&b);
    }
    let s = t0.elapsed().as_secs_f64();
    let _ = std::hint::black_box(c);
    tch::set_num_threads(outer);
    2.0 * 256.0 * 256.0 * 100.0 * n as f64 / s / 1e9
}
