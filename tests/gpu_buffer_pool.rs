//! The device's buffer pool (src/gpu/buffer_pool.rs, issue 17): dropped tensors' buffers are
//! handed to new tensors of the same size, never while a recording that reads them is still
//! unsubmitted, a reused output buffer reads as zeros like a new one, and the pool keeps no
//! more than its cap. Each test opens its own device so the counts are its own.
mod common;

use std::sync::Arc;

use navagent_gpu::gpu::kernels::elementwise::add;
use navagent_gpu::gpu::{DType, DeviceConfig, Gpu, Recorder, Tensor};

const N: usize = 1024;

fn own_gpu() -> Arc<Gpu> {
    let gpu = common::open_gpu(&DeviceConfig::default()).unwrap_or_else(|e| panic!("{e}"));
    gpu.set_buffer_pool_bytes(64 << 20);
    gpu
}

fn values(seed: u64) -> Vec<f32> {
    common::random(seed, N)
}

fn host_sum(a: &[f32], b: &[f32]) -> Vec<f32> {
    a.iter().zip(b).map(|(x, y)| x + y).collect()
}

/// One step of uploads, a kernel and a readback, as a decode step has.
fn step(gpu: &Gpu, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let (xs, ys) = (values(seed), values(seed + 1));
    let a = Tensor::from_f32(gpu, &[N], &xs).unwrap();
    let b = Tensor::from_f32(gpu, &[N], &ys).unwrap();
    let c = gpu.record(|rec| add(rec, &a, &b)).unwrap();
    (c.read_f32(gpu).unwrap(), host_sum(&xs, &ys))
}

#[test]
fn repeated_steps_reuse_buffers_instead_of_creating_them() {
    let gpu = own_gpu();
    let first = gpu.allocation_stats();
    let (got, want) = step(&gpu, 1);
    assert_eq!(got, want);
    let after_first = gpu.allocation_stats();
    let per_first_step = after_first.since(&first).buffers_created;
    // Two uploads, the output, the dispatch parameters, the readback staging.
    assert!(per_first_step >= 5, "{per_first_step} buffers created");
    for seed in 2..6 {
        let (got, want) = step(&gpu, seed * 10);
        assert_eq!(got, want, "step with seed {seed}");
    }
    let later = gpu.allocation_stats().since(&after_first);
    assert_eq!(later.buffers_created, 0, "{later:?}");
    assert_eq!(later.buffers_reused, 4 * per_first_step, "{later:?}");

    // With the pool off every step creates them all again.
    gpu.set_buffer_pool_bytes(0);
    assert_eq!(gpu.allocation_stats().pooled_bytes, 0);
    let before = gpu.allocation_stats();
    let (got, want) = step(&gpu, 99);
    assert_eq!(got, want);
    let unpooled = gpu.allocation_stats().since(&before);
    assert_eq!(unpooled.buffers_created, per_first_step, "{unpooled:?}");
    assert_eq!(unpooled.buffers_reused, 0);
}

#[test]
fn a_buffer_dropped_while_recorded_is_not_overwritten_before_its_submission() {
    let gpu = own_gpu();
    let (xs, ys) = (values(3), values(4));
    let a = Tensor::from_f32(&gpu, &[N], &xs).unwrap();
    let b = Tensor::from_f32(&gpu, &[N], &ys).unwrap();
    let mut rec = Recorder::new(&gpu);
    let c = add(&mut rec, &a, &b).unwrap();
    // The recorded add still reads a and b: their buffers must not take these writes, which
    // the queue would run before the recorded add.
    drop((a, b));
    let reused_before = gpu.allocation_stats().buffers_reused;
    let d = Tensor::from_f32(&gpu, &[N], &vec![7.0; N]).unwrap();
    let e = Tensor::empty(&gpu, &[N], DType::F32).unwrap();
    e.write_f32(&gpu, 0, &vec![-3.0; N]).unwrap();
    assert_eq!(gpu.allocation_stats().buffers_reused, reused_before);
    rec.submit();
    assert_eq!(c.read_f32(&gpu).unwrap(), host_sum(&xs, &ys));
    assert_eq!(d.read_f32(&gpu).unwrap(), vec![7.0; N]);
    assert_eq!(e.read_f32(&gpu).unwrap(), vec![-3.0; N]);
    // Submitted: the same upload now takes a freed buffer.
    let reused = gpu.allocation_stats().buffers_reused;
    let f = Tensor::from_f32(&gpu, &[N], &vec![5.0; N]).unwrap();
    assert_eq!(gpu.allocation_stats().buffers_reused, reused + 1);
    assert_eq!(f.read_f32(&gpu).unwrap(), vec![5.0; N]);
}

#[test]
fn a_buffer_waits_for_every_recorder_open_when_it_was_dropped() {
    let gpu = own_gpu();
    let (xs, ys) = (values(5), values(6));
    let a = Tensor::from_f32(&gpu, &[N], &xs).unwrap();
    let b = Tensor::from_f32(&gpu, &[N], &ys).unwrap();
    let mut outer = Recorder::new(&gpu);
    let c = add(&mut outer, &a, &b).unwrap();
    let inner = Recorder::new(&gpu);
    drop((a, b));
    inner.submit();
    // The outer recording is still open and reads a and b.
    let reused = gpu.allocation_stats().buffers_reused;
    let d = Tensor::from_f32(&gpu, &[N], &vec![1.0; N]).unwrap();
    assert_eq!(gpu.allocation_stats().buffers_reused, reused);
    outer.submit();
    assert_eq!(c.read_f32(&gpu).unwrap(), host_sum(&xs, &ys));
    assert_eq!(d.read_f32(&gpu).unwrap(), vec![1.0; N]);
}

#[test]
fn a_reused_output_buffer_reads_as_zeros_like_a_new_one() {
    let gpu = own_gpu();
    let old = Tensor::from_f32(&gpu, &[N], &values(7)).unwrap();
    old.read_f32(&gpu).unwrap();
    drop(old);

    // Read back untouched: all zeros, from a reused buffer.
    let reused = gpu.allocation_stats().buffers_reused;
    let fresh = Tensor::empty(&gpu, &[N], DType::F32).unwrap();
    assert_eq!(gpu.allocation_stats().buffers_reused, reused + 1);
    assert_eq!(fresh.read_f32(&gpu).unwrap(), vec![0.0; N]);
    drop(fresh);

    // Part written from the host: the rest is still zero.
    let part = Tensor::empty(&gpu, &[N], DType::F32).unwrap();
    part.write_f32(&gpu, 2, &[5.0, 6.0]).unwrap();
    let mut want = vec![0.0; N];
    want[2..4].copy_from_slice(&[5.0, 6.0]);
    assert_eq!(part.read_f32(&gpu).unwrap(), want);
    drop(part);

    // Part written by a recorded copy (as a KV cache's rows are): the rest is zero.
    let src = Tensor::from_f32(&gpu, &[4], &[1.0, 2.0, 3.0, 4.0]).unwrap();
    let rows = Tensor::empty(&gpu, &[N], DType::F32).unwrap();
    gpu.record(|rec| {
        rec.copy(&src, 0, &rows, 16, 16);
        Ok(())
    })
    .unwrap();
    let mut want = vec![0.0; N];
    want[4..8].copy_from_slice(&[1.0, 2.0, 3.0, 4.0]);
    assert_eq!(rows.read_f32(&gpu).unwrap(), want);
    drop(rows);

    // An output dropped before its clear was submitted, then taken by an upload: the
    // cancelled clear must not wipe the upload.
    let unused = Tensor::empty(&gpu, &[N], DType::F32).unwrap();
    drop(unused);
    let xs = values(8);
    let upload = Tensor::from_f32(&gpu, &[N], &xs).unwrap();
    assert_eq!(upload.read_f32(&gpu).unwrap(), xs);

    // A poisoning device poisons a reused buffer too.
    drop(upload);
    gpu.set_poison_new_tensors(true);
    let poisoned = Tensor::empty(&gpu, &[N], DType::F32).unwrap();
    assert!(poisoned.read_f32(&gpu).unwrap().iter().all(|v| v.is_nan()));
}

#[test]
fn the_pool_keeps_no_more_than_its_cap() {
    let gpu = own_gpu();
    let bytes = (N * 4) as u64;
    gpu.set_buffer_pool_bytes(3 * bytes);
    let tensors: Vec<Tensor> = (0..6)
        .map(|_| Tensor::empty(&gpu, &[N], DType::F32).unwrap())
        .collect();
    drop(tensors);
    let stats = gpu.allocation_stats();
    assert_eq!((stats.pooled_buffers, stats.pooled_bytes), (3, 3 * bytes));
    // A buffer larger than the cap is freed, not kept.
    drop(Tensor::empty(&gpu, &[4 * N], DType::F32).unwrap());
    assert_eq!(gpu.allocation_stats().pooled_bytes, 3 * bytes);
    // A smaller cap frees what no longer fits.
    gpu.set_buffer_pool_bytes(bytes);
    let stats = gpu.allocation_stats();
    assert_eq!((stats.pooled_buffers, stats.pooled_bytes), (1, bytes));
}
