//! CPU wake-up latency: a Linux PM QoS request on `/dev/cpu_dma_latency`.
//!
//! A subscriber blocked on its wait set costs nothing while it waits, but the message
//! that wakes it also has to wake the CPU it sleeps on. An idle CPU in a deep idle state
//! (or, in a virtual machine, a vCPU the hypervisor has descheduled on `HLT`) takes tens
//! to hundreds of microseconds to come back, and on such machines that, not the
//! transport, is most of an iceoryx2 message's latency. Writing a latency bound to
//! `/dev/cpu_dma_latency` asks the kernel's cpuidle governor to use only idle states that
//! wake within it (0: the polling state), for as long as the file stays open; closing it
//! withdraws the request. This is the kernel's interface for real-time work: `cyclictest`
//! holds a 0 µs request by default, and `tuned`'s latency-performance profile sets one.
//!
//! The cost is power and, with 0 µs, idle cores that spin instead of halting (on a shared
//! host, CPU time taken from other guests). The subscribers themselves still block: no
//! node polls its topics. The request is system-wide and needs write access to the
//! device (root, or a udev rule granting it).

use std::io::Write;
use std::path::{Path, PathBuf};

/// The PM QoS device for the CPU wake-up latency bound.
pub const CPU_DMA_LATENCY: &str = "/dev/cpu_dma_latency";

/// Why a latency request could not be made.
#[derive(Debug, thiserror::Error)]
#[error("cannot request a {max_us} µs CPU wake-up latency through {}: {why}", path.display())]
pub struct LatencyError {
    pub path: PathBuf,
    pub max_us: u32,
    pub why: String,
}

/// A held PM QoS request: idle CPUs wake within `max_us` microseconds until it drops.
#[derive(Debug)]
pub struct CpuLatencyRequest {
    // Held open: the kernel keeps the request while the file is open.
    _file: std::fs::File,
    max_us: u32,
}

impl CpuLatencyRequest {
    /// Ask for idle CPUs that wake within `max_us` µs (0: never leave the polling state).
    pub fn new(max_us: u32) -> Result<Self, LatencyError> {
        Self::at(Path::new(CPU_DMA_LATENCY), max_us)
    }

    /// The same request through another path (tests).
    pub fn at(path: &Path, max_us: u32) -> Result<Self, LatencyError> {
        let fail = |why: String| LatencyError { path: path.to_path_buf(), max_us, why };
        let value = i32::try_from(max_us).map_err(|_| fail(format!("{max_us} µs is beyond the device's range")))?;
        let mut file = std::fs::OpenOptions::new().write(true).open(path).map_err(|e| {
            let hint = match e.kind() {
                std::io::ErrorKind::PermissionDenied => " (it needs root, or a udev rule that grants write access)",
                std::io::ErrorKind::NotFound => " (the kernel has no PM QoS device: not Linux, or no cpuidle)",
                _ => "",
            };
            fail(format!("{e}{hint}"))
        })?;
        // The device takes the bound as a binary 32-bit integer in native byte order.
        file.write_all(&value.to_ne_bytes()).map_err(|e| fail(format!("writing the bound: {e}")))?;
        Ok(Self { _file: file, max_us })
    }

    pub fn max_us(&self) -> u32 {
        self.max_us
    }
}

/// The kernel's cpuidle driver (`haltpoll`, `intel_idle`, `acpi_idle`, ...), `None` where
/// there is none. Without one, idle CPUs halt whatever is requested: the request binds
/// nothing.
pub fn cpuidle_driver() -> Option<String> {
    let d = std::fs::read_to_string("/sys/devices/system/cpu/cpuidle/current_driver").ok()?;
    let d = d.trim();
    (!d.is_empty() && d != "none").then(|| d.to_string())
}

/// A request for `max_us` if one is asked for, or `None` with a warning that names what
/// failed: callers run on without it (slower wake-ups, nothing else).
pub fn request_or_warn(max_us: Option<u32>, who: &str) -> Option<CpuLatencyRequest> {
    let us = max_us?;
    match CpuLatencyRequest::new(us) {
        Ok(r) => {
            tracing::info!(who, max_us = us, "holding a CPU wake-up latency request ({CPU_DMA_LATENCY})");
            if cpuidle_driver().is_none() {
                tracing::warn!(
                    who,
                    "this kernel has no cpuidle driver: idle CPUs halt whatever the request says, so it \
                     cannot shorten wake-ups here; pinning a subscriber to its publisher's CPU can \
                     (launch files: `cpus`; `tjy bench transport --cpus`)"
                );
            }
            Some(r)
        }
        Err(e) => {
            tracing::warn!(who, "{e}; running without it");
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The bound the kernel applies now (the strictest request held by any process), µs.
    fn current_bound_us() -> Option<i32> {
        let mut b = [0u8; 4];
        let mut f = std::fs::File::open(CPU_DMA_LATENCY).ok()?;
        std::io::Read::read_exact(&mut f, &mut b).ok()?;
        Some(i32::from_ne_bytes(b))
    }

    #[test]
    fn a_request_writes_the_bound_and_holds_the_file() {
        let dir = std::env::temp_dir().join(format!("tjy_latency_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("cpu_dma_latency");
        std::fs::write(&path, b"").unwrap();
        let r = CpuLatencyRequest::at(&path, 7).unwrap();
        assert_eq!(r.max_us(), 7);
        assert_eq!(std::fs::read(&path).unwrap(), 7i32.to_ne_bytes());
        drop(r);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_kernel_applies_the_request_while_it_is_held() {
        match CpuLatencyRequest::new(3) {
            Ok(r) => {
                let now = current_bound_us().expect("the device reads back");
                assert!(now <= 3, "the kernel's bound is {now} µs with a 3 µs request held");
                drop(r);
            }
            // Without write access (not root) the error names the device.
            Err(e) => assert!(e.to_string().contains(CPU_DMA_LATENCY), "{e}"),
        }
    }

    #[test]
    fn a_missing_device_is_named() {
        let e = CpuLatencyRequest::at(Path::new("/nonexistent/cpu_dma_latency"), 0).unwrap_err();
        let s = e.to_string();
        assert!(s.contains("/nonexistent/cpu_dma_latency") && s.contains("0 µs"), "{s}");
        let e = CpuLatencyRequest::at(Path::new("/nonexistent"), u32::MAX).unwrap_err();
        assert!(e.to_string().contains("range"), "{e}");
    }
}
