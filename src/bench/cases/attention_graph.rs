//! Attention, GCN and elementwise cases.
use super::rows::HEAD_DIM;
use super::{data, host};
use crate::bench::{BenchCase, DeviceWork, HostWork};
use crate::gpu::kernels::attention::{attention, seq_info, AttentionOptions};
use crate::gpu::kernels::elementwise::add;
use crate::gpu::kernels::gcn::{gcn_layer, Adjacency, GcnOptions};
use crate::gpu::kernels::Activation;
use crate::gpu::{Gpu, GpuResult, Tensor, TexelTensor};

/// (q_len, kv_len): a 128-token causal prefill and one decode row over 512 cached keys.
pub(super) fn attention_case(q_len: usize, kv_len: usize) -> BenchCase {
    let (h, kvh, d) = (9usize, 3usize, HEAD_DIM);
    let visible: usize = (0..q_len)
        .map(|i| (kv_len - q_len + i + 1).min(kv_len))
        .sum();
    BenchCase {
        kernel: "attention",
        shape: format!("q{q_len} kv{kv_len} h{h}/{kvh} d{d}"),
        flops: 4.0 * (visible * h * d) as f64,
        bytes: 4.0 * (2 * kv_len * kvh * d + 2 * q_len * h * d) as f64,
        device: if q_len == 1 {
            |gpu| attention_device(gpu, 1, 512)
        } else {
            |gpu| attention_device(gpu, 128, 128)
        },
        baseline_name: "rust-scalar",
        baseline: if q_len == 1 {
            || attention_host(1, 512)
        } else {
            || attention_host(128, 128)
        },
    }
}

fn attention_device(gpu: &Gpu, q_len: usize, kv_len: usize) -> GpuResult<DeviceWork> {
    let (h, kvh, d) = (9, 3, HEAD_DIM);
    let q = Tensor::activation_from_f32(gpu, &[1, q_len, h, d], &data(8, q_len * h * d))?;
    let shape = [1, kv_len, kvh, d];
    let (k, v) = (data(9, kv_len * kvh * d), data(10, kv_len * kvh * d));
    let seq = seq_info(gpu, &[kv_len], &[kv_len - q_len])?;
    let opts = AttentionOptions {
        causal: true,
        scale: None,
        max_keys: None,
    };
    // The cache where the LLM keeps it: texel tensors on CPU adapters (model::llama).
    let textures = gpu.registry.texture_weights();
    if let (true, Some(k), Some(v)) = (
        textures,
        TexelTensor::from_f32(gpu, &shape, &k).ok(),
        TexelTensor::from_f32(gpu, &shape, &v).ok(),
    ) {
        return Ok(Box::new(move |rec| {
            attention(rec, &q, &k, &v, Some(&seq), opts).map(drop)
        }));
    }
    let k = Tensor::from_f32(gpu, &shape, &k)?;
    let v = Tensor::from_f32(gpu, &shape, &v)?;
    Ok(Box::new(move |rec| {
        attention(rec, &q, &k, &v, Some(&seq), opts).map(drop)
    }))
}

fn attention_host(q_len: usize, kv_len: usize) -> HostWork {
    let (h, kvh, d) = (9, 3, HEAD_DIM);
    let q = data(8, q_len * h * d);
    let k = data(9, kv_len * kvh * d);
    let v = data(10, kv_len * kvh * d);
    let mut out = vec![0f32; q.len()];
    Box::new(move || {
        host::attention(
            &q,
            &k,
            &v,
            &mut out,
            q_len,
            kv_len,
            h,
            kvh,
            d,
            kv_len - q_len,
        )
    })
}

const GCN_NODES: usize = 256;
const GCN_F: usize = 128;

pub(super) fn gcn_case() -> BenchCase {
    BenchCase {
        kernel: "gcn",
        shape: format!("dense n{GCN_NODES} f{GCN_F}->{GCN_F}"),
        flops: 2.0 * (GCN_NODES * GCN_NODES * GCN_F + GCN_NODES * GCN_F * GCN_F) as f64,
        bytes: 4.0 * (GCN_NODES * GCN_NODES + 2 * GCN_NODES * GCN_F + GCN_F * GCN_F) as f64,
        device: |gpu| {
            let adj: Vec<f32> = data(11, GCN_NODES * GCN_NODES)
                .iter()
                .map(|&x| (x > 0.9) as u32 as f32)
                .collect();
            let a = Tensor::from_f32(gpu, &[GCN_NODES, GCN_NODES], &adj)?;
            let h = Tensor::from_f32(gpu, &[GCN_NODES, GCN_F], &data(12, GCN_NODES * GCN_F))?;
            let w = Tensor::from_f32(gpu, &[GCN_F, GCN_F], &data(13, GCN_F * GCN_F))?;
            let opts = GcnOptions {
                add_self_loops: true,
                activation: Activation::Relu,
                transpose_w: false,
            };
            Ok(Box::new(move |rec| {
                gcn_layer(rec, &Adjacency::Dense(&a), &h, &w, None, opts).map(drop)
            }))
        },
        baseline_name: "matrixmultiply-sgemm",
        baseline: || {
            // Same work on the host: normalise, then two sgemm calls.
            let adj: Vec<f32> = data(11, GCN_NODES * GCN_NODES)
                .iter()
                .map(|&x| (x > 0.9) as u32 as f32)
                .collect();
            let (h, w) = (data(12, GCN_NODES * GCN_F), data(13, GCN_F * GCN_F));
            let n = GCN_NODES;
            let mut norm = vec![0f32; n * n];
            let mut hw = vec![0f32; n * GCN_F];
            let mut out = vec![0f32; n * GCN_F];
            Box::new(move || {
                let deg: Vec<f32> = (0..n)
                    .map(|i| 1.0 + adj[i * n..][..n].iter().sum::<f32>())
                    .collect();
                for i in 0..n {
                    for j in 0..n {
                        let a = adj[i * n + j] + (i == j) as u32 as f32;
                        norm[i * n + j] = a / (deg[i] * deg[j]).sqrt();
                    }
                }
                unsafe {
                    matrixmultiply::sgemm(
                        n,
                        GCN_F,
                        GCN_F,
                        1.0,
                        h.as_ptr(),
                        GCN_F as isize,
                        1,
                        w.as_ptr(),
                        GCN_F as isize,
                        1,
                        0.0,
                        hw.as_mut_ptr(),
                        GCN_F as isize,
                        1,
                    );
                    matrixmultiply::sgemm(
                        n,
                        n,
                        GCN_F,
                        1.0,
                        norm.as_ptr(),
                        n as isize,
                        1,
                        hw.as_ptr(),
                        GCN_F as isize,
                        1,
                        0.0,
                        out.as_mut_ptr(),
                        GCN_F as isize,
                        1,
                    );
                }
                out.iter_mut().for_each(|x| *x = x.max(0.0));
                std::hint::black_box(&out);
            })
        },
    }
}

const ADD_N: usize = 1 << 20;

pub(super) fn add_case() -> BenchCase {
    BenchCase {
        kernel: "add",
        shape: format!("{ADD_N}"),
        flops: ADD_N as f64,
        bytes: 12.0 * ADD_N as f64,
        device: |gpu| {
            let a = Tensor::from_f32(gpu, &[ADD_N], &data(14, ADD_N))?;
            let b = Tensor::from_f32(gpu, &[ADD_N], &data(15, ADD_N))?;
            Ok(Box::new(move |rec| add(rec, &a, &b).map(drop)))
        },
        baseline_name: "rust-scalar",
        baseline: || {
            let (a, b) = (data(14, ADD_N), data(15, ADD_N));
            let mut out = vec![0f32; ADD_N];
            Box::new(move || {
                out.iter_mut()
                    .zip(a.iter().zip(&b))
                    .for_each(|(o, (x, y))| *o = x + y);
                std::hint::black_box(&out);
            })
        },
    }
}
