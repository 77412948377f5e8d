//! Device layer: adapter choice, limits, errors for missing adapters and oversized tensors,
//! NaN poisoning, f16 packing, and the `info` command.
mod common;

use navagent_gpu::gpu::{AdapterChoice, DType, Gpu, GpuError, Tensor, Variant};

#[test]
fn unknown_adapter_name_is_a_clear_error_naming_the_fix() {
    let choice = AdapterChoice {
        backend: None,
        adapter_name: Some("no-such-adapter-xyz".into()),
    };
    let err = Gpu::new(&choice).unwrap_err();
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
    let gpu = Gpu::new(&AdapterChoice::default()).unwrap();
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
