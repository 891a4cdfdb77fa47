//! Process-wide settings a front end applies before any network runs: MKL's pinned code path
//! (so a score does not depend on which x86-64 CPU computed it) and the device from a
//! `cpu` / `cuda[:N]` / `auto` string.

use crate::{AlgoError, Result};

/// MKL's code path for libtorch's matrix products, pinned for evaluation and data collection.
pub const MKL_CBWR: &str = "COMPATIBLE";

/// Sets `MKL_CBWR` to `COMPATIBLE` unless the caller set it (what runs is then read back from
/// the environment: [`mkl_cbwr`]).
///
/// MKL picks its code path by CPU, so the same network gives results that differ in their
/// last bits from one kind of x86-64 CPU to another, and the episodes of a rollout part from
/// there on; `COMPATIBLE` is the path MKL documents as giving the same results on all of them
/// (Intel's "conditional numerical reproducibility"). Training is not pinned: it costs a DT
/// training step about 1.6× (the notes in docs/notes/ have the measurements). MKL reads the
/// variable once, at its first call: call this before any libtorch operation and before other
/// threads start (it changes the process environment).
pub fn pin_mkl_path() {
    if mkl_cbwr().is_none() {
        std::env::set_var("MKL_CBWR", MKL_CBWR);
    }
}

/// The `MKL_CBWR` in force (None: unset or blank), as datasets and results record it.
pub fn mkl_cbwr() -> Option<String> {
    std::env::var("MKL_CBWR")
        .ok()
        .filter(|v| !v.trim().is_empty())
}

/// The number of cores this process may use (1 if unknown): the default thread count of
/// data collection and the default number of a sweep's cells at once.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Parses a device: `cpu`, `auto` (CUDA when available), `cuda` or `cuda:N`; a CUDA device
/// this machine does not have is an error here, not a libtorch panic later. Messages name
/// `--device`, the flag every front end calls it.
pub fn parse_device(s: &str) -> Result<tch::Device> {
    let n = match s {
        "cpu" => return Ok(tch::Device::Cpu),
        "auto" => return Ok(tch::Device::cuda_if_available()),
        "cuda" => 0,
        other => match other.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(n)) => n,
            _ => {
                return Err(AlgoError::input(format!(
                    "--device: expected auto, cpu, cuda or cuda:N, got `{s}`"
                )))
            }
        },
    };
    let count = if tch::Cuda::is_available() {
        tch::Cuda::device_count().max(0) as usize
    } else {
        0
    };
    crate::ensure!(
        n < count,
        "--device {s}: {}; use --device cpu or auto (`make build-cuda` builds d3d with CUDA)",
        if count == 0 {
            "no CUDA device here (a CPU-only build of d3d, or no NVIDIA GPU/driver)".to_string()
        } else {
            format!(
                "only {count} CUDA device(s) here (cuda:0 to cuda:{})",
                count - 1
            )
        }
    );
    Ok(tch::Device::Cuda(n))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_and_bad_ones_name_the_flag() {
        assert_eq!(parse_device("cpu").ok(), Some(tch::Device::Cpu));
        for bad in ["gpu", "cuda:x", "cuda:-1", ""] {
            let e = parse_device(bad)
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(e.starts_with("--device"), "{bad}: {e}");
        }
        if !tch::Cuda::is_available() {
            let e = parse_device("cuda:0")
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(e.contains("no CUDA device here"), "{e}");
        }
    }
}
