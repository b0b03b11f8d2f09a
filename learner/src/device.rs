//! Where the learner trains, and what the linked libtorch can do.
//!
//! The torch wheel ships `libtorch_cuda.so` beside `libtorch_cpu.so`, but the CPU build
//! (`launch/setup.sh`) installs none of the CUDA libraries it needs and the linker drops it
//! (`--as-needed`): CUDA exists in a process only when the binary was built against the full
//! wheel with `libtorch_cuda` linked for real (`. launch/setup.sh --cuda`, target/cuda/).
//! So "no CUDA" has two causes that need different fixes, and the errors name the one that
//! holds: a CPU-only build, or a CUDA build that sees no device.

use anyhow::{Result, bail};
use tch::Device;

use adrl_common::config::{Config, TrainingDevice};

/// How to get a CUDA build (the README's two commands for a GPU machine).
pub const CUDA_BUILD_HINT: &str =
    "build with CUDA on a GPU host: . launch/setup.sh --cuda && adrl_build (binaries in target/cuda/release/)";

/// The libtorch this process runs on.
#[derive(Debug, Clone)]
pub struct TorchBuild {
    /// The torch wheel's version (`torch/version.py` beside the loaded library), if found.
    pub version: Option<String>,
    /// The folder of the `libtorch_cpu.so` this process loaded.
    pub lib_dir: Option<String>,
    /// `libtorch_cuda.so` is loaded: the CUDA kernels are registered.
    pub cuda_linked: bool,
    /// CUDA devices libtorch sees (0 without a CUDA build).
    pub devices: i64,
}

impl TorchBuild {
    pub fn detect() -> TorchBuild {
        let maps = std::fs::read_to_string("/proc/self/maps").unwrap_or_default();
        let loaded = |name: &str| maps.lines().filter_map(|l| l.split_whitespace().nth(5)).find(|p| p.ends_with(name));
        // at::hasCUDA: libtorch_cuda loaded and registered its hooks (or the maps show it).
        let cuda_linked = tch::utils::has_cuda();
        let cpu_lib = loaded("/libtorch_cpu.so").map(str::to_owned);
        let lib_dir = cpu_lib.as_deref().and_then(|p| p.rsplit_once('/')).map(|(d, _)| d.to_owned());
        let version = lib_dir.as_deref().and_then(|d| wheel_version(&format!("{d}/../version.py")));
        let cuda_linked = cuda_linked || loaded("/libtorch_cuda.so").is_some();
        let devices = if cuda_linked { tch::Cuda::device_count() } else { 0 };
        TorchBuild { version, lib_dir, cuda_linked, devices }
    }

    /// One line: "libtorch 2.13.0+cu130, CUDA build, 0 devices" or "..., CPU-only build".
    pub fn summary(&self) -> String {
        let version = self.version.as_deref().unwrap_or("(version unknown)");
        if self.cuda_linked {
            format!(
                "libtorch {version}, CUDA build, {} device{}",
                self.devices,
                if self.devices == 1 { "" } else { "s" }
            )
        } else {
            format!("libtorch {version}, CPU-only build")
        }
    }
}

/// `__version__ = '2.13.0+cu130'` from the wheel's version.py.
fn wheel_version(path: &str) -> Option<String> {
    let text = std::fs::read_to_string(path).ok()?;
    let line = text.lines().find(|l| l.starts_with("__version__"))?;
    Some(line.split_once('=')?.1.trim().trim_matches(|c| c == '\'' || c == '"').to_owned())
}

/// The training device of `net.device`, or why it cannot be had, in one line.
pub fn device_of(cfg: &Config) -> Result<Device> {
    match cfg.net.device {
        TrainingDevice::Cpu => Ok(Device::Cpu),
        TrainingDevice::Cuda => cuda_device(&TorchBuild::detect()),
    }
}

fn cuda_device(build: &TorchBuild) -> Result<Device> {
    if !build.cuda_linked {
        bail!(
            "net.device = \"cuda\" but this is a CPU-only build (libtorch_cuda is not linked): {CUDA_BUILD_HINT}; or set net.device = \"cpu\""
        );
    }
    if build.devices == 0 {
        bail!(
            "net.device = \"cuda\": this CUDA build sees no CUDA device (is the NVIDIA driver loaded? `nvidia-smi` lists the GPUs); set net.device = \"cpu\" on a machine without one"
        );
    }
    Ok(Device::Cuda(0))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn build(cuda_linked: bool, devices: i64) -> TorchBuild {
        TorchBuild { version: Some("2.13.0+cu130".into()), lib_dir: None, cuda_linked, devices }
    }

    #[test]
    fn cuda_is_refused_with_the_cause_that_holds() {
        let cpu_only = cuda_device(&build(false, 0)).unwrap_err().to_string();
        assert!(cpu_only.contains("CPU-only build") && cpu_only.contains("setup.sh --cuda"), "{cpu_only}");
        let no_gpu = cuda_device(&build(true, 0)).unwrap_err().to_string();
        assert!(no_gpu.contains("sees no CUDA device") && !no_gpu.contains("CPU-only"), "{no_gpu}");
        assert_eq!(cuda_device(&build(true, 2)).unwrap(), Device::Cuda(0));
        for e in [cpu_only, no_gpu] {
            assert!(!e.contains('\n'), "one line: {e}");
        }
    }

    #[test]
    fn this_process_finds_its_libtorch() {
        let b = TorchBuild::detect();
        assert!(b.lib_dir.is_some(), "libtorch_cpu.so is not in /proc/self/maps: {b:?}");
        assert!(
            b.version.as_deref().is_some_and(|v| v.starts_with("2.")),
            "no torch version beside the library: {b:?}"
        );
        // The test binaries are built like the CPU build (or the CUDA one in target/cuda).
        assert_eq!(b.summary().contains("CUDA build"), b.cuda_linked);
    }

    #[test]
    fn the_summary_names_the_build_and_its_devices() {
        assert_eq!(build(false, 0).summary(), "libtorch 2.13.0+cu130, CPU-only build");
        assert_eq!(build(true, 0).summary(), "libtorch 2.13.0+cu130, CUDA build, 0 devices");
        assert_eq!(build(true, 1).summary(), "libtorch 2.13.0+cu130, CUDA build, 1 device");
    }
}
