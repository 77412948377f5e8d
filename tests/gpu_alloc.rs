//! A device allocation that fails is an error naming the tensor and its size, never wgpu's
//! default panic ("wgpu error: Out of Memory") (issue 18, item 1). A child process of this
//! test binary limits its own address space (RLIMIT_AS) a little above what it uses after
//! opening the device, then allocates 128 MB tensors until one fails; on a software adapter
//! (lavapipe) device memory is host memory, so the limit makes the driver's allocation fail.
#![cfg(target_os = "linux")]

mod common;

use std::process::Command;

use navagent_gpu::gpu::{AdapterChoice, DType, Gpu, GpuError, Tensor};

const CHILD: &str = "NAVAGENT_ALLOC_CHILD";
const TENSOR_BYTES: usize = 128 << 20;

fn vm_size_bytes() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap();
    let line = status.lines().find(|l| l.starts_with("VmSize:")).unwrap();
    let kb: u64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    kb * 1024
}

/// Runs only as the child (the parent test below starts it): prints one line saying how
/// the allocations ended.
#[test]
fn allocation_child() {
    if std::env::var(CHILD).is_err() {
        return;
    }
    let gpu = Gpu::new(&AdapterChoice::default()).unwrap_or_else(|e| panic!("{e}"));
    if gpu.info.device_type != wgpu::DeviceType::Cpu {
        println!("RESULT skipped: {} is not a CPU adapter", gpu.info.name);
        return;
    }
    // Warm the allocator and the driver so the limit leaves room only for tensors.
    let warm = Tensor::empty(&gpu, &[1024], DType::F32).unwrap();
    gpu.wait_idle().unwrap();
    drop(warm);
    let limit = vm_size_bytes() + (1 << 30);
    let rl = libc::rlimit {
        rlim_cur: limit,
        rlim_max: libc::RLIM_INFINITY,
    };
    // SAFETY: setrlimit with a valid pointer to an initialised struct.
    assert_eq!(unsafe { libc::setrlimit(libc::RLIMIT_AS, &rl) }, 0);
    let mut kept = Vec::new();
    for i in 0..64 {
        match Tensor::empty(&gpu, &[TENSOR_BYTES / 4], DType::F32) {
            Ok(t) => kept.push(t),
            Err(e) => {
                let kind = match e {
                    GpuError::OutOfMemory { .. } => "out-of-memory",
                    _ => "other",
                };
                println!("RESULT error {kind} after {i}: {e}");
                return;
            }
        }
    }
    println!("RESULT no failure in 64 allocations");
}

#[test]
fn a_failed_device_allocation_is_an_error() {
    let out = Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "allocation_child",
            "--nocapture",
            "--test-threads",
            "1",
        ])
        .env(CHILD, "1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    // The harness prints "test allocation_child ... " before the child's own line.
    let result = stdout
        .lines()
        .find_map(|l| l.find("RESULT").map(|i| &l[i..]))
        .unwrap_or_else(|| {
            panic!(
                "the child printed no result ({}):\n{stdout}\n{stderr}",
                out.status
            )
        });
    if result.starts_with("RESULT skipped") {
        eprintln!("{result}");
        return;
    }
    assert!(
        out.status.success(),
        "the child failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
    assert!(
        result.starts_with("RESULT error out-of-memory"),
        "{result}\n{stderr}"
    );
    assert!(
        result.contains("134217728"),
        "the error names the size: {result}"
    );
}
