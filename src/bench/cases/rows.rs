//! Row-wise kernels' cases: softmax, RMSNorm, LayerNorm, RoPE.
use super::{data, host};
use crate::bench::{BenchCase, DeviceWork, HostWork};
use crate::gpu::kernels::norm::{layer_norm, rms_norm};
use crate::gpu::kernels::rope::{rope, RopeOptions};
use crate::gpu::kernels::softmax::{softmax, SoftmaxOptions};
use crate::gpu::{Gpu, GpuResult, Tensor};

pub(super) fn row_case(
    kernel: &'static str,
    rows: usize,
    cols: usize,
    device: fn(&Gpu) -> GpuResult<DeviceWork>,
    baseline: fn() -> HostWork,
    flops_per_elem: f64,
) -> BenchCase {
    BenchCase {
        kernel,
        shape: format!("{rows}x{cols}"),
        flops: flops_per_elem * (rows * cols) as f64,
        bytes: 8.0 * (rows * cols) as f64,
        device,
        baseline_name: "rust-scalar",
        baseline,
    }
}

const ROWS: usize = 4096;
const SOFTMAX_COLS: usize = 512;
const NORM_D: usize = 576;
const ROPE_TOKENS: usize = 512;
const ROPE_HEADS: usize = 9;
pub(super) const HEAD_DIM: usize = 64;

pub(super) fn softmax_case() -> BenchCase {
    row_case(
        "softmax",
        ROWS,
        SOFTMAX_COLS,
        |gpu| {
            let x = Tensor::from_f32(gpu, &[ROWS, SOFTMAX_COLS], &data(3, ROWS * SOFTMAX_COLS))?;
            Ok(Box::new(move |rec| {
                softmax(rec, &x, SoftmaxOptions::default()).map(drop)
            }))
        },
        || {
            let x = data(3, ROWS * SOFTMAX_COLS);
            let mut out = vec![0f32; x.len()];
            Box::new(move || host::softmax(&x, &mut out, SOFTMAX_COLS))
        },
        4.0,
    )
}

pub(super) fn rms_norm_case() -> BenchCase {
    row_case(
        "rms_norm",
        ROWS,
        NORM_D,
        |gpu| {
            let x = Tensor::from_f32(gpu, &[ROWS, NORM_D], &data(4, ROWS * NORM_D))?;
            let w = Tensor::from_f32(gpu, &[NORM_D], &data(5, NORM_D))?;
            Ok(Box::new(move |rec| rms_norm(rec, &x, &w, 1e-5).map(drop)))
        },
        || {
            let (x, w) = (data(4, ROWS * NORM_D), data(5, NORM_D));
            let mut out = vec![0f32; x.len()];
            Box::new(move || host::rms_norm(&x, &w, &mut out, NORM_D))
        },
        4.0,
    )
}

pub(super) fn layer_norm_case() -> BenchCase {
    row_case(
        "layer_norm",
        ROWS,
        NORM_D,
        |gpu| {
            let x = Tensor::from_f32(gpu, &[ROWS, NORM_D], &data(4, ROWS * NORM_D))?;
            let w = Tensor::from_f32(gpu, &[NORM_D], &data(5, NORM_D))?;
            let b = Tensor::from_f32(gpu, &[NORM_D], &data(6, NORM_D))?;
            Ok(Box::new(move |rec| {
                layer_norm(rec, &x, &w, &b, 1e-12).map(drop)
            }))
        },
        || {
            let (x, w, b) = (data(4, ROWS * NORM_D), data(5, NORM_D), data(6, NORM_D));
            let mut out = vec![0f32; x.len()];
            Box::new(move || host::layer_norm(&x, &w, &b, &mut out, NORM_D))
        },
        7.0,
    )
}

pub(super) fn rope_case() -> BenchCase {
    let n = ROPE_TOKENS * ROPE_HEADS * HEAD_DIM;
    BenchCase {
        kernel: "rope",
        shape: format!("{ROPE_TOKENS}x{ROPE_HEADS}x{HEAD_DIM}"),
        flops: 6.0 * n as f64 / 2.0,
        bytes: 8.0 * n as f64,
        device: |gpu| {
            let n = ROPE_TOKENS * ROPE_HEADS * HEAD_DIM;
            let x = Tensor::from_f32(gpu, &[ROPE_TOKENS, ROPE_HEADS, HEAD_DIM], &data(7, n))?;
            let pos: Vec<u32> = (0..ROPE_TOKENS as u32).collect();
            let pos = Tensor::from_u32(gpu, &[ROPE_TOKENS], &pos)?;
            Ok(Box::new(move |rec| {
                rope(
                    rec,
                    &x,
                    &pos,
                    RopeOptions {
                        theta: 100000.0,
                        ..Default::default()
                    },
                )
                .map(drop)
            }))
        },
        baseline_name: "rust-scalar",
        baseline: || {
            let mut x = data(7, ROPE_TOKENS * ROPE_HEADS * HEAD_DIM);
            Box::new(move || host::rope(&mut x, ROPE_HEADS, HEAD_DIM, 100000.0))
        },
    }
}
