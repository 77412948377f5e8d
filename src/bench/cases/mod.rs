//! The benchmark case table: one entry per kernel and shape, each with its host baseline.
use super::{BenchCase, DeviceWork, HostWork};
use crate::gpu::kernels::gemv::gemv;
use crate::gpu::kernels::matmul::{matmul, MatmulOptions};
use crate::gpu::kernels::qmatmul::{qmatmul, QMatmulOptions};
use crate::gpu::{Gpu, GpuResult, Tensor};
use crate::rng::SplitMix64;

mod attention_graph;
mod rows;

use attention_graph::{add_case, attention_case, gcn_case};
use rows::{layer_norm_case, rms_norm_case, rope_case, softmax_case};

pub(super) fn data(seed: u64, n: usize) -> Vec<f32> {
    SplitMix64::new(seed).vec_f32(n)
}

/// matrixmultiply's sgemm (row-major, B [k,n] or transposed), the CPU baseline for products.
fn sgemm_work(m: usize, k: usize, n: usize, transpose_b: bool) -> HostWork {
    let a = data(1, m * k);
    let b = data(2, k * n);
    let mut c = vec![0f32; m * n];
    let (rsb, csb) = if transpose_b {
        (1, k as isize)
    } else {
        (n as isize, 1)
    };
    Box::new(move || unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.as_ptr(),
            k as isize,
            1,
            b.as_ptr(),
            rsb,
            csb,
            0.0,
            c.as_mut_ptr(),
            n as isize,
            1,
        );
        std::hint::black_box(&c);
    })
}

/// A product's B operand, stored as f16 (packed) or f32.
/// A weight as the models upload it (with a texture copy where the registry wants one).
fn weight(gpu: &Gpu, shape: &[usize], values: &[f32], f16: bool) -> GpuResult<Tensor> {
    let t = if f16 {
        Tensor::from_f32_as_f16(gpu, shape, values)?
    } else {
        Tensor::from_f32(gpu, shape, values)?
    };
    Ok(t.into_weight(gpu))
}

fn matmul_device(
    gpu: &Gpu,
    m: usize,
    k: usize,
    n: usize,
    transpose_b: bool,
    f16: bool,
) -> GpuResult<DeviceWork> {
    let a = Tensor::from_f32(gpu, &[m, k], &data(1, m * k))?;
    let shape = if transpose_b { [n, k] } else { [k, n] };
    let b = weight(gpu, &shape, &data(2, k * n), f16)?;
    let opts = MatmulOptions {
        transpose_b,
        ..Default::default()
    };
    Ok(Box::new(move |rec| {
        if m == 1 {
            gemv(rec, &a, &b, None, opts)?;
        } else {
            matmul(rec, &a, &b, None, opts)?;
        }
        Ok(())
    }))
}

/// qmatmul with plain f32/f16 weights W `[n, k]` (the LLM's linear layers when not quantized).
fn qmatmul_device(
    gpu: &Gpu,
    m: usize,
    k: usize,
    n: usize,
    _transpose_b: bool,
    f16: bool,
) -> GpuResult<DeviceWork> {
    let x = Tensor::from_f32(gpu, &[m, k], &data(1, m * k))?;
    let w = weight(gpu, &[n, k], &data(2, k * n), f16)?;
    Ok(Box::new(move |rec| {
        qmatmul(rec, &x, &w, QMatmulOptions::default()).map(drop)
    }))
}

/// Random GGUF blocks of `dtype` (Q4_1 or Q8_0) for `blocks` blocks of 32 weights.
fn random_ggml_blocks(dtype: crate::gpu::DType, blocks: usize) -> Vec<u8> {
    let mut rng = SplitMix64::new(3);
    let mut bytes = Vec::with_capacity(blocks * 34);
    for _ in 0..blocks {
        let d = half::f16::from_f32(rng.uniform(0.001, 0.05) as f32);
        bytes.extend_from_slice(&d.to_le_bytes());
        let quants = if dtype == crate::gpu::DType::Q4_1 {
            let min = half::f16::from_f32(rng.uniform(-0.2, 0.2) as f32);
            bytes.extend_from_slice(&min.to_le_bytes());
            16
        } else {
            32
        };
        bytes.extend((0..quants).map(|_| (rng.next_u64() & 0xff) as u8));
    }
    bytes
}

/// qmatmul with quantized weights W `[n, k]` (SmolLM2's projections in Q4_1, its tied LM head
/// in Q8_0): random GGUF blocks, uploaded as the model loader does. `fused`: with the RMSNorm
/// and SwiGLU the LLM's MLP folds in.
fn qmatmul_quant_device(
    gpu: &Gpu,
    dtype: crate::gpu::DType,
    m: usize,
    k: usize,
    n: usize,
    fused: bool,
) -> GpuResult<DeviceWork> {
    let bytes = random_ggml_blocks(dtype, n * k / 32);
    // x and the norm weights as the LLM has them: x with a texel copy where the device keeps
    // texel activations, the norm weights uploaded as a weight.
    let x = Tensor::activation_from_f32(gpu, &[m, k], &data(1, m * k))?;
    let w = Tensor::from_ggml_blocks(gpu, &[n, k], dtype, &bytes)?.into_weight(gpu);
    let norm = Tensor::from_f32(gpu, &[k], &data(4, k))?.into_weight(gpu);
    Ok(Box::new(move |rec| {
        let opts = QMatmulOptions {
            norm: fused.then_some((&norm, 1e-5)),
            swiglu: fused,
            ..Default::default()
        };
        qmatmul(rec, &x, &w, opts).map(drop)
    }))
}

macro_rules! quant_case {
    ($dtype:ident, $m:expr, $k:expr, $n:expr) => {
        quant_case!($dtype, $m, $k, $n, false)
    };
    ($dtype:ident, $m:expr, $k:expr, $n:expr, $fused:expr) => {
        BenchCase {
            kernel: "qmatmul",
            shape: format!(
                "{}x{}x{} Bt {}{}",
                $m,
                $k,
                $n,
                stringify!($dtype).to_lowercase(),
                if $fused { " norm+swiglu" } else { "" }
            ),
            flops: 2.0 * ($m * $k * $n) as f64,
            bytes: 4.0 * ($m * $k + $m * $n) as f64
                + crate::gpu::DType::$dtype.ggml_block_bytes() as f64 / 32.0 * ($k * $n) as f64,
            device: |gpu| qmatmul_quant_device(gpu, crate::gpu::DType::$dtype, $m, $k, $n, $fused),
            baseline_name: "matrixmultiply-sgemm",
            baseline: || sgemm_work($m, $k, $n, true),
        }
    };
}

macro_rules! product_case {
    ($kernel:expr, $m:expr, $k:expr, $n:expr, $tb:expr, $f16:expr) => {
        product_case!($kernel, $m, $k, $n, $tb, $f16, matmul_device)
    };
    ($kernel:expr, $m:expr, $k:expr, $n:expr, $tb:expr, $f16:expr, $device:ident) => {
        BenchCase {
            kernel: $kernel,
            shape: format!(
                "{}x{}x{}{}{}",
                $m,
                $k,
                $n,
                if $tb { " Bt" } else { "" },
                if $f16 { " f16" } else { " f32" }
            ),
            flops: 2.0 * ($m * $k * $n) as f64,
            bytes: 4.0 * ($m * $k + $m * $n) as f64
                + if $f16 { 2.0 } else { 4.0 } * ($k * $n) as f64,
            device: |gpu| $device(gpu, $m, $k, $n, $tb, $f16),
            baseline_name: "matrixmultiply-sgemm",
            baseline: || sgemm_work($m, $k, $n, $tb),
        }
    };
}

/// Plain single-threaded Rust versions of the row kernels: the host baselines.
mod host {
    pub fn softmax(x: &[f32], out: &mut [f32], cols: usize) {
        for (row, o) in x.chunks(cols).zip(out.chunks_mut(cols)) {
            let max = row.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
            let mut sum = 0.0;
            for (v, &xi) in o.iter_mut().zip(row) {
                *v = (xi - max).exp();
                sum += *v;
            }
            o.iter_mut().for_each(|v| *v /= sum);
        }
    }

    pub fn rms_norm(x: &[f32], w: &[f32], out: &mut [f32], d: usize) {
        for (row, o) in x.chunks(d).zip(out.chunks_mut(d)) {
            let ms = row.iter().map(|v| v * v).sum::<f32>() / d as f32;
            let r = 1.0 / (ms + 1e-5).sqrt();
            for ((v, &xi), &wi) in o.iter_mut().zip(row).zip(w) {
                *v = xi * r * wi;
            }
        }
    }

    pub fn layer_norm(x: &[f32], w: &[f32], b: &[f32], out: &mut [f32], d: usize) {
        for (row, o) in x.chunks(d).zip(out.chunks_mut(d)) {
            let mean = row.iter().sum::<f32>() / d as f32;
            let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
            let r = 1.0 / (var + 1e-12).sqrt();
            for (j, v) in o.iter_mut().enumerate() {
                *v = (row[j] - mean) * r * w[j] + b[j];
            }
        }
    }

    /// Interleaved-pair rotation of [tokens, heads, head_dim] at positions 0..tokens.
    pub fn rope(x: &mut [f32], heads: usize, head_dim: usize, theta: f32) {
        for (t, tok) in x.chunks_mut(heads * head_dim).enumerate() {
            for head in tok.chunks_mut(head_dim) {
                for i in 0..head_dim / 2 {
                    let angle = t as f32 * theta.powf(-2.0 * i as f32 / head_dim as f32);
                    let (s, c) = angle.sin_cos();
                    let (a, b) = (head[2 * i], head[2 * i + 1]);
                    head[2 * i] = a * c - b * s;
                    head[2 * i + 1] = a * s + b * c;
                }
            }
        }
    }

    /// Causal grouped-query attention over one sequence: q [t, h, d], k/v [t, kvh, d].
    pub fn attention(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        out: &mut [f32],
        t_q: usize,
        t_k: usize,
        h: usize,
        kvh: usize,
        d: usize,
        offset: usize,
    ) {
        let scale = 1.0 / (d as f32).sqrt();
        let mut scores = vec![0f32; t_k];
        for i in 0..t_q {
            for head in 0..h {
                let kh = head / (h / kvh);
                let qrow = &q[(i * h + head) * d..][..d];
                let visible = (offset + i + 1).min(t_k);
                let mut max = f32::NEG_INFINITY;
                for j in 0..visible {
                    let krow = &k[(j * kvh + kh) * d..][..d];
                    scores[j] = qrow.iter().zip(krow).map(|(a, b)| a * b).sum::<f32>() * scale;
                    max = max.max(scores[j]);
                }
                let o = &mut out[(i * h + head) * d..][..d];
                o.iter_mut().for_each(|x| *x = 0.0);
                let mut sum = 0.0;
                for j in 0..visible {
                    let p = (scores[j] - max).exp();
                    sum += p;
                    let vrow = &v[(j * kvh + kh) * d..][..d];
                    o.iter_mut().zip(vrow).for_each(|(x, &vv)| *x += p * vv);
                }
                o.iter_mut().for_each(|x| *x /= sum);
            }
        }
    }
}

pub fn all_cases() -> Vec<BenchCase> {
    vec![
        softmax_case(),
        rms_norm_case(),
        layer_norm_case(),
        rope_case(),
        attention_case(128, 128),
        attention_case(1, 512),
        gcn_case(),
        add_case(),
        product_case!("matmul", 1024, 1024, 1024, false, false),
        product_case!("matmul", 1024, 1024, 1024, true, false),
        product_case!("matmul", 1024, 1024, 1024, true, true),
        product_case!("matmul", 128, 576, 1536, true, false),
        product_case!("qmatmul", 1024, 1024, 1024, true, false, qmatmul_device),
        product_case!("qmatmul", 128, 576, 1536, true, false, qmatmul_device),
        product_case!("qmatmul", 128, 576, 1536, true, true, qmatmul_device),
        product_case!("qmatmul", 1, 576, 1536, true, false, qmatmul_device),
        quant_case!(Q4_1, 1, 32, 64),
        quant_case!(Q4_1, 1, 576, 1536),
        quant_case!(Q4_1, 1, 576, 3072),
        quant_case!(Q4_1, 1, 576, 3072, true),
        quant_case!(Q4_1, 8, 576, 1536),
        quant_case!(Q4_1, 128, 576, 1536),
        quant_case!(Q8_0, 1, 576, 49152),
        // Past the last-level cache, as a decode step's 98 MB of weights are.
        quant_case!(Q4_1, 1, 576, 49152),
        product_case!("gemv", 1, 576, 1536, true, false),
        product_case!("gemv", 1, 576, 1536, true, true),
        product_case!("gemv", 1, 1536, 576, false, false),
    ]
}
