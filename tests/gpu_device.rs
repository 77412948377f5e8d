//! Device layer: adapter choice, limits, errors for missing adapters and oversized tensors,
//! NaN poisoning, f16 packing, texel tensors (upload, read-back, copies that wrap texture
//! rows, copies of buffers), per-kernel profiling, and the `info` command.
mod common;

use navagent_gpu::gpu::{
    AdapterChoice, DType, DeviceConfig, GpuError, Recorder, Tensor, TexelTensor, Variant,
};

#[test]
fn unknown_adapter_name_is_a_clear_error_naming_the_fix() {
    let config = DeviceConfig::for_adapter(AdapterChoice {
        backend: None,
        adapter_name: Some("no-such-adapter-xyz".into()),
    });
    let err = common::open_gpu(&config).unwrap_err();
    assert!(matches!(err, GpuError::NoAdapter { .. }), "{err:?}");
    let msg = err.to_string();
    assert!(msg.contains("no-such-adapter-xyz"), "{msg}");
    assert!(msg.contains("mesa-vulkan-drivers"), "{msg}");
    assert!(
        msg.contains("seen:"),
        "should list the adapters it saw: {msg}"
    );
}

#[test]
fn device_uses_the_adapters_real_limits() {
    let gpu = common::gpu_with(Variant::Register);
    let summaries = navagent_gpu::gpu::list_adapters(&AdapterChoice::default());
    let same = summaries
        .iter()
        .find(|s| s.info.name == gpu.info.name)
        .expect("chosen adapter is listed");
    assert_eq!(
        gpu.limits.max_storage_buffer_binding_size,
        same.limits.max_storage_buffer_binding_size
    );
    assert_eq!(
        gpu.limits.max_compute_workgroups_per_dimension,
        same.limits.max_compute_workgroups_per_dimension
    );
    // The defaults cap bindings at 128 MiB; a real adapter's limit is what we must use.
    assert_eq!(
        gpu.max_binding_bytes(),
        (same.limits.max_storage_buffer_binding_size as u64).min(same.limits.max_buffer_size)
    );
}

#[test]
fn tensor_over_the_binding_limit_is_refused_with_sizes() {
    let gpu = common::gpu_with(Variant::Register);
    let limit = gpu.max_binding_bytes();
    let elems = (limit / 4 + 1) as usize;
    let err = Tensor::empty(&gpu, &[elems], DType::F32).unwrap_err();
    match &err {
        GpuError::TensorTooLarge {
            bytes, limit: l, ..
        } => {
            assert_eq!(*bytes, elems as u64 * 4);
            assert_eq!(*l, limit);
        }
        other => panic!("expected TensorTooLarge, got {other:?}"),
    }
    let msg = err.to_string();
    assert!(
        msg.contains(&limit.to_string()) && msg.contains("max_storage_buffer_binding_size"),
        "{msg}"
    );
}

#[test]
fn new_tensors_are_poisoned_under_test_and_f16_round_trips() {
    let gpu = common::gpu_with(Variant::Register);
    let t = Tensor::empty(&gpu, &[5], DType::F32).unwrap();
    assert!(t.read_f32(&gpu).unwrap().iter().all(|x| x.is_nan()));
    let h = Tensor::empty(&gpu, &[3], DType::F16).unwrap();
    assert!(h.read_f32(&gpu).unwrap().iter().all(|x| x.is_nan()));
    // Odd length: the last word carries one value and a zero pad.
    let vals = [1.0f32, -2.5, 0.099975586, 65504.0, -0.0];
    let f = Tensor::from_f32_as_f16(&gpu, &[5], &vals).unwrap();
    assert_eq!(f.read_f32(&gpu).unwrap(), vals.to_vec());
}

#[test]
fn info_lists_adapters_and_limits() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_navagent-gpu"))
        .arg("info")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let gpu = common::gpu_with(Variant::Register);
    assert!(
        text.contains(&format!("chosen: {}", gpu.info.name)),
        "{text}"
    );
    assert!(
        text.contains(&format!(
            "max_storage_buffer_binding_size: {}",
            gpu.limits.max_storage_buffer_binding_size
        )),
        "{text}"
    );
    assert!(text.contains("matmul:"), "{text}");
}

#[test]
fn pipelines_are_compiled_once_per_kernel_variant() {
    use navagent_gpu::gpu::kernels::matmul::{matmul, MatmulOptions};
    // A device of its own, so other tests' pipelines do not change the count.
    let gpu = common::open_gpu(&DeviceConfig::default()).unwrap();
    let a = Tensor::from_f32(&gpu, &[3, 8], &[0.5; 24]).unwrap();
    let b = Tensor::from_f32(&gpu, &[8, 5], &[0.25; 40]).unwrap();
    let before = gpu.pipeline_count();
    let first = gpu
        .record(|rec| matmul(rec, &a, &b, None, MatmulOptions::default()))
        .unwrap();
    let compiled = gpu.pipeline_count();
    assert!(compiled > before);
    for _ in 0..3 {
        gpu.record(|rec| matmul(rec, &a, &b, None, MatmulOptions::default()))
            .unwrap();
    }
    assert_eq!(
        gpu.pipeline_count(),
        compiled,
        "repeated dispatches must reuse the cached pipelines"
    );
    assert_eq!(first.read_f32(&gpu).unwrap(), vec![1.0; 15]);
}

#[test]
fn generated_kernel_code_is_built_only_when_its_pipeline_is_missing() {
    use navagent_gpu::gpu::{Bindings, Defines, KernelSpec, Slot};
    use std::cell::Cell;
    const SOURCE: &str = "@group(0) @binding(0) var<uniform> p: vec4<u32>;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@compute @workgroup_size(8)
fn main(@builtin(global_invocation_id) id: vec3<u32>) {
    if (id.x < p.x) { y[id.x] = {{BODY}}; }
}";
    let gpu = common::open_gpu(&DeviceConfig::default()).unwrap();
    let x = Tensor::from_f32(&gpu, &[5], &[1.0, -2.0, 3.0, 0.5, 4.0]).unwrap();
    let builds = Cell::new(0);
    let run = |key: &str, factor: f32| {
        let build = || {
            builds.set(builds.get() + 1);
            vec![("BODY", format!("x[id.x] * {factor:?}"))]
        };
        let spec = KernelSpec {
            family: "test",
            source: SOURCE,
            entry: "main",
            defines: Defines::Generated {
                key: key.to_string(),
                build: &build,
            },
            bindings: Bindings(&[Slot::read("x"), Slot::read_write("y")]),
        };
        let y = Tensor::empty(&gpu, &[5], DType::F32).unwrap();
        gpu.record(|rec| rec.dispatch(&spec, &[5u32, 0, 0, 0], &[&x, &y], [1, 1, 1]))
            .unwrap();
        y.read_f32(&gpu).unwrap()
    };
    assert_eq!(run("times 2", 2.0), vec![2.0, -4.0, 6.0, 1.0, 8.0]);
    assert_eq!(run("times 2", 2.0), vec![2.0, -4.0, 6.0, 1.0, 8.0]);
    assert_eq!(
        builds.get(),
        1,
        "a cache hit must not generate the code again"
    );
    // Another key is another pipeline, with its own code.
    assert_eq!(run("times 3", 3.0), vec![3.0, -6.0, 9.0, 1.5, 12.0]);
    assert_eq!(builds.get(), 2);
}

#[test]
fn a_flushed_recorder_keeps_the_order_of_dependent_dispatches() {
    use navagent_gpu::gpu::kernels::elementwise::add;
    use navagent_gpu::gpu::Recorder;
    let gpu = common::gpu_with(Variant::Register);
    // Two chains of sums, 1000 and 600 long, interleaved: each sum reads the one before it,
    // flushes fall between them, neighbouring dispatches have different parameters, and the
    // 1500 dispatches fill more than one of the recorder's parameter buffers.
    let chains: Vec<(Vec<f32>, Vec<f32>)> = [1000, 600]
        .iter()
        .enumerate()
        .map(|(i, &n)| {
            (
                common::random(11 + i as u64, n),
                common::random(21 + i as u64, n),
            )
        })
        .collect();
    let tensors: Vec<(Tensor, Tensor)> = chains
        .iter()
        .map(|(a, b)| {
            let n = a.len();
            (
                Tensor::from_f32(&gpu, &[n], a).unwrap(),
                Tensor::from_f32(&gpu, &[n], b).unwrap(),
            )
        })
        .collect();
    let mut rec = Recorder::new(&gpu);
    let mut sums: Vec<Tensor> = tensors
        .iter()
        .map(|(a, b)| add(&mut rec, a, b).unwrap())
        .collect();
    let steps = 749;
    for i in 0..steps {
        if i % 200 == 0 {
            rec.flush();
        }
        for (sum, (_, b)) in sums.iter_mut().zip(&tensors) {
            *sum = add(&mut rec, sum, b).unwrap();
        }
    }
    assert_eq!(rec.dispatch_count(), 2 * (steps + 1));
    rec.submit();
    for ((a, b), sum) in chains.iter().zip(&sums) {
        // The same f32 additions in order on the host (each correctly rounded, as on the device).
        let want: Vec<f64> = a
            .iter()
            .zip(b)
            .map(|(&x, &y)| (0..=steps).fold(x, |acc, _| acc + y) as f64)
            .collect();
        let what = format!("{} sums of {} values over flushes", steps + 1, a.len());
        common::assert_close(&what, &sum.read_f32(&gpu).unwrap(), &want, 1e-7);
    }
}

/// Texel tensors hold elements in buffer order; copies of vec4 ranges that start mid-row and
/// wrap texture rows (4096 texels a row), between textures of different widths, land where a
/// copy of the same elements between host arrays puts them.
#[test]
fn texel_tensor_copies_match_host_copies() {
    let gpu = common::gpu_with(Variant::Register);
    let big_shape = [3, 4000, 2, 4]; // 24000 texels: 6 rows of 4096, the last partial
    let small_shape = [1, 100, 2, 4]; // 200 texels: one row of 208 (16-texel aligned)
    let big_data = common::random(501, big_shape.iter().product());
    let big = TexelTensor::from_f32(&gpu, &big_shape, &big_data).unwrap();
    assert_eq!(
        big.read_f32(&gpu).unwrap(),
        big_data,
        "upload and read-back"
    );
    let mut want_big = vec![0f32; big_data.len()];
    let mut want_small = vec![0f32; small_shape.iter().product()];
    let dst_big = TexelTensor::zeros(&gpu, &big_shape).unwrap();
    let small = TexelTensor::zeros(&gpu, &small_shape).unwrap();
    let mut rec = Recorder::new(&gpu);
    // (src vec4, dst vec4, count): mid-row to mid-row across two row ends, whole aligned rows,
    // and a wide source row into the narrow texture.
    for (s, d, n) in [(4000usize, 100usize, 9000usize), (8192, 12288, 8192)] {
        rec.copy_texels(&big, s, &dst_big, d, n).unwrap();
        want_big[4 * d..4 * (d + n)].copy_from_slice(&big_data[4 * s..4 * (s + n)]);
    }
    rec.copy_texels(&big, 4090, &small, 3, 150).unwrap();
    want_small[12..612].copy_from_slice(&big_data[4 * 4090..4 * 4240]);
    rec.submit();
    assert_eq!(dst_big.read_f32(&gpu).unwrap(), want_big);
    assert_eq!(small.read_f32(&gpu).unwrap(), want_small);
    // Out of range: an error naming both tensors, nothing recorded.
    let mut rec = Recorder::new(&gpu);
    let err = rec.copy_texels(&big, 0, &small, 100, 150).unwrap_err();
    assert!(err.to_string().contains("do not fit"), "{err}");
    // Uploads that cannot be held say why.
    let err = TexelTensor::from_f32(&gpu, &[2, 4], &[0.0; 7]).unwrap_err();
    assert!(
        err.to_string().contains("7 values for shape [2, 4]"),
        "{err}"
    );
    let err = TexelTensor::from_f32(&gpu, &[3], &[0.0; 3]).unwrap_err();
    assert!(err.to_string().contains("multiple of 4"), "{err}");
}

/// A buffer's texel copy (what attention reads keys and values from on CPU adapters) holds its
/// elements: several whole rows and a partial one, exactly whole rows, one narrow row; a tensor
/// the layout cannot hold (not whole texels) or that is not f32 gets none.
#[test]
fn texel_copies_of_buffers_hold_their_elements() {
    let gpu = common::gpu_with(Variant::Register);
    for (seed, shape) in [
        (7u64, [3, 4000, 2, 4]),
        (8, [2, 4096, 1, 8]),
        (9, [1, 13, 3, 4]),
    ] {
        let data = common::random(seed, shape.iter().product());
        let t = Tensor::from_f32(&gpu, &shape, &data).unwrap();
        let mut rec = Recorder::new(&gpu);
        let copy = rec.texel_copy(&t).expect("whole texels fit");
        rec.submit();
        assert_eq!(copy.shape(), &shape[..]);
        assert_eq!(copy.read_f32(&gpu).unwrap(), data, "shape {shape:?}");
    }
    let mut rec = Recorder::new(&gpu);
    let odd = Tensor::from_f32(&gpu, &[3, 5], &[1.0; 15]).unwrap();
    assert!(
        rec.texel_copy(&odd).is_none(),
        "15 elements are no whole texels"
    );
    let words = Tensor::from_u32(&gpu, &[8], &[1; 8]).unwrap();
    assert!(rec.texel_copy(&words).is_none(), "u32 is not f32");
}

/// With profiling on, every dispatch is timed once under its kernel and grid, results are the
/// same as without it, and a reset starts the totals afresh.
#[test]
fn profiling_times_each_dispatch_under_its_kernel_and_grid() {
    use navagent_gpu::gpu::kernels::elementwise::add;
    // A device of its own: profiling is device-wide and would time the other tests' dispatches.
    let gpu = common::open_gpu(&DeviceConfig::default()).unwrap();
    if !gpu.features.contains(wgpu::Features::TIMESTAMP_QUERY) {
        let err = gpu.set_profiling(true).unwrap_err().to_string();
        assert!(err.contains("TIMESTAMP_QUERY"), "{err}");
        return;
    }
    let (small, large) = (common::random(31, 1000), common::random(32, 100_000));
    let a = Tensor::from_f32(&gpu, &[small.len()], &small).unwrap();
    let b = Tensor::from_f32(&gpu, &[large.len()], &large).unwrap();
    // Not timed: profiling is off.
    gpu.record(|rec| add(rec, &a, &a).map(|_| ())).unwrap();
    gpu.set_profiling(true).unwrap();
    let mut rec = Recorder::new(&gpu);
    let mut s = add(&mut rec, &a, &a).unwrap();
    for _ in 0..2 {
        s = add(&mut rec, &s, &a).unwrap();
    }
    rec.flush();
    let t = add(&mut rec, &b, &b).unwrap();
    let t = add(&mut rec, &t, &b).unwrap();
    rec.submit();
    gpu.set_profiling(false).unwrap();
    let rows = gpu.kernel_times(true);
    let mut counts: Vec<u64> = rows.iter().map(|r| r.dispatches).collect();
    counts.sort();
    assert_eq!(counts, [2, 3], "{rows:?}");
    for r in &rows {
        assert!(r.kernel.starts_with("elementwise/"), "{rows:?}");
        assert!(r.seconds > 0.0 && r.seconds < 10.0, "{rows:?}");
    }
    assert!(gpu.kernel_times(false).is_empty(), "reset keeps totals");
    // The same f32 additions in order on the host.
    let want = |v: &[f32], terms: usize| -> Vec<f64> {
        v.iter()
            .map(|&x| (1..terms).fold(x, |acc, _| acc + x) as f64)
            .collect()
    };
    common::assert_close(
        "timed chain",
        &s.read_f32(&gpu).unwrap(),
        &want(&small, 4),
        1e-7,
    );
    common::assert_close(
        "timed pair",
        &t.read_f32(&gpu).unwrap(),
        &want(&large, 3),
        1e-7,
    );
}

/// This binary rerun on a machine without a display or runtime directory (a batch node, CI):
/// a test that opens a device prints no "XDG_RUNTIME_DIR is invalid" line (issue 18, item 5).
/// tests/common quiets the probe before `main`, as the CLI does first in its own.
#[test]
fn a_test_that_opens_a_device_prints_no_display_probe_line() {
    const CHILD: &str = "NAVAGENT_HEADLESS_CHILD";
    if std::env::var_os(CHILD).is_some() {
        return;
    }
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "device_uses_the_adapters_real_limits",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(CHILD, "1")
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("WAYLAND_DISPLAY")
        .env_remove("DISPLAY")
        .env_remove("NODEVICE_SELECT")
        .output()
        .expect("the test binary reruns");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && stdout.contains("1 passed"),
        "the device test failed headless:\n{stdout}\n{stderr}"
    );
    assert!(
        !stderr.contains("XDG_RUNTIME_DIR") && !stdout.contains("XDG_RUNTIME_DIR"),
        "a display probe printed:\n{stderr}"
    );
}
