//! The kernel pairs of the training benchmark (`bench::train`): each backward kernel beside its
//! forward on the shapes a LoRA step of SmolLM2 dispatches (T = 384), timed in the same run.
//! `ratio` = backward seconds ÷ forward seconds (the inverse of the kernel table's speed-up
//! ratio); each side's GFLOP/s counts only the work it does.
use super::{time_device, BenchOptions, BenchResult, DeviceWork};
use crate::gpu::kernels::attention::{attention_with_lse, AttentionOptions};
use crate::gpu::kernels::attention_backward::attention_backward;
use crate::gpu::kernels::elementwise::{swiglu, swiglu_backward};
use crate::gpu::kernels::matmul::{matmul, MatmulOptions};
use crate::gpu::kernels::matmul_backward::{linear_input_grad, matmul_product, ProductOptions};
use crate::gpu::kernels::norm::{rms_norm, rms_norm_backward};
use crate::gpu::kernels::qmatmul::{qmatmul, QMatmulOptions};
use crate::gpu::kernels::softmax::{cross_entropy, softmax, SoftmaxOptions};
use crate::gpu::{DType, Gpu, GpuResult, Recorder, Tensor};
use crate::rng::SplitMix64;

/// Sequence length of both the step and the prefill baseline (a long teacher-forced episode).
pub const SEQ_LEN: usize = 384;
/// Rows that carry loss: the action words at the end of an episode's prompt.
pub const LOSS_ROWS: usize = 32;
/// The adapters' rank.
pub const RANK: usize = 8;

/// Attention flops over the causal (query, key) pairs, forward (QKᵀ and PV: 4 per pair and
/// dim) and backward (the flash backward recomputes QKᵀ, then dV, dP, dQ, dK: 10).
pub fn attention_flops(t: usize, heads: usize, head_dim: usize) -> (f64, f64) {
    let per_dim = (t * (t + 1) / 2 * heads * head_dim) as f64;
    (4.0 * per_dim, 10.0 * per_dim)
}

/// One side of a pair: the launcher's name and the work of one call.
#[derive(Clone, Copy, Debug)]
pub struct Side {
    pub name: &'static str,
    pub flops: f64,
    pub bytes: f64,
}

fn side(name: &'static str, flops: f64, bytes: f64) -> Side {
    Side { name, flops, bytes }
}

/// Uploads a pair's operands once and returns its (forward, backward) work.
pub type PairBuild = Box<dyn Fn(&Gpu) -> GpuResult<(DeviceWork, DeviceWork)>>;

/// A forward launcher and its backward on one shape.
pub struct PairCase {
    pub forward: Side,
    pub backward: Side,
    pub shape: String,
    pub build: PairBuild,
}

/// Both sides' work, boxed.
fn works(
    f: impl FnMut(&mut Recorder) -> GpuResult<()> + 'static,
    b: impl FnMut(&mut Recorder) -> GpuResult<()> + 'static,
) -> GpuResult<(DeviceWork, DeviceWork)> {
    Ok((Box::new(f), Box::new(b)))
}

/// Times both sides of `case` on the device, forward first.
pub fn time_pair(gpu: &Gpu, case: &PairCase, opts: &BenchOptions) -> GpuResult<BenchResult> {
    let (mut fwd, mut bwd) = (case.build)(gpu)?;
    let f = time_device(gpu, &mut fwd, opts)?;
    let b = time_device(gpu, &mut bwd, opts)?;
    let (fw, bw) = (case.forward, case.backward);
    Ok(BenchResult {
        kernel: bw.name,
        shape: case.shape.clone(),
        adapter: gpu.info.name.clone(),
        seconds: b,
        gflops: bw.flops / b / 1e9,
        gbps: bw.bytes / b / 1e9,
        baseline: fw.name,
        baseline_seconds: f,
        baseline_gflops: fw.flops / f / 1e9,
        ratio: b / f,
    })
}

fn f32_tensor(gpu: &Gpu, seed: u64, shape: &[usize]) -> GpuResult<Tensor> {
    let n = shape.iter().product();
    Tensor::from_f32(gpu, shape, &SplitMix64::new(seed).vec_f32(n))
}

/// Random GGUF blocks (Q4_1, Q8_0: SmolLM2's projections and its tied LM head; Q4_0), or
/// random f16 / f32 values, uploaded as the model loader does.
fn ggml_weight(gpu: &Gpu, dtype: DType, out: usize, inp: usize) -> GpuResult<Tensor> {
    let mut rng = SplitMix64::new(3);
    if !dtype.is_quantized() {
        // Dense weights (the other dtypes linear_input_grad takes): values don't set the time.
        let v = rng.vec_f32(out * inp);
        let t = match dtype {
            DType::F16 => Tensor::from_f32_as_f16(gpu, &[out, inp], &v)?,
            _ => Tensor::from_f32(gpu, &[out, inp], &v)?,
        };
        return Ok(t.into_weight(gpu));
    }
    let mut bytes = Vec::new();
    for _ in 0..out * inp / 32 {
        let d = half::f16::from_f32(rng.uniform(0.001, 0.05) as f32);
        bytes.extend_from_slice(&d.to_le_bytes());
        if dtype == DType::Q4_1 {
            let min = half::f16::from_f32(rng.uniform(-0.2, 0.2) as f32);
            bytes.extend_from_slice(&min.to_le_bytes());
        }
        let quants = if dtype == DType::Q8_0 { 32 } else { 16 };
        bytes.extend((0..quants).map(|_| (rng.next_u64() & 0xff) as u8));
    }
    Ok(Tensor::from_ggml_blocks(gpu, &[out, inp], dtype, &bytes)?.into_weight(gpu))
}

/// qmatmul x·Wᵀ vs linear_input_grad dY·W (dX only: the base weights are frozen, so the
/// backward does as many flops as the forward).
pub fn linear_pair(name: &str, dtype: DType, rows: usize, out: usize, inp: usize) -> PairCase {
    let flops = 2.0 * (rows * out * inp) as f64;
    let w_bytes = match dtype.is_quantized() {
        true => out * inp / 32 * dtype.ggml_block_bytes(),
        false => dtype.storage_bytes(out * inp) as usize,
    };
    let bytes = (w_bytes + 4 * rows * (out + inp)) as f64;
    PairCase {
        forward: side("qmatmul", flops, bytes),
        backward: side("linear_input_grad", flops, bytes),
        shape: format!("{name} {rows}x{inp}->{out} {}", dtype.name()),
        build: Box::new(move |gpu| {
            let w = ggml_weight(gpu, dtype, out, inp)?;
            let x = f32_tensor(gpu, 1, &[rows, inp])?;
            let dy = f32_tensor(gpu, 2, &[rows, out])?;
            let w2 = w.clone();
            works(
                move |rec| qmatmul(rec, &x, &w, QMatmulOptions::default()).map(drop),
                move |rec| linear_input_grad(rec, &dy, &w2, None).map(drop),
            )
        }),
    }
}

/// A LoRA product: forward `matmul` a [m, k] · b [n, k]ᵀ vs a weight gradient
/// `matmul_product` with transpose_a, accumulated in place as the trainer does
/// (dA += duᵀ·x: [r, in] from [T, r] and [T, in]; dB += dYᵀ·u: [out, r]).
fn lora_pair(name: &str, m: usize, k: usize, n: usize, grad: (usize, usize, usize)) -> PairCase {
    let (gm, gk, gn) = grad;
    let fwd = (2 * m * k * n, 4 * (m * k + n * k + m * n));
    // The accumulated gradient is read and written.
    let bwd = (2 * gm * gk * gn, 4 * (gk * gm + gk * gn + 2 * gm * gn));
    PairCase {
        forward: side("matmul", fwd.0 as f64, fwd.1 as f64),
        backward: side("matmul_product", bwd.0 as f64, bwd.1 as f64),
        shape: format!("{name} {m}x{k}x{n} / Ta {gm}x{gk}x{gn}"),
        build: Box::new(move |gpu| {
            let (a, b) = (f32_tensor(gpu, 1, &[m, k])?, f32_tensor(gpu, 2, &[n, k])?);
            let (ga, gb) = (
                f32_tensor(gpu, 3, &[gk, gm])?,
                f32_tensor(gpu, 4, &[gk, gn])?,
            );
            let acc = Tensor::from_f32(gpu, &[gm, gn], &vec![0.0; gm * gn])?;
            let bt = MatmulOptions {
                transpose_b: true,
                ..Default::default()
            };
            let ta = ProductOptions {
                transpose_a: true,
                transpose_b: false,
            };
            works(
                move |rec| matmul(rec, &a, &b, None, bt).map(drop),
                move |rec| matmul_product(rec, &ga, &gb, ta, Some(&acc)).map(drop),
            )
        }),
    }
}

/// The pairs, on SmolLM2's shapes at T = 384 as the training dispatches them (fused q|k|v and
/// gate|up projections, the LM head on the loss rows only). Flops of the row kernels count
/// exp and divide as one each.
pub fn pair_cases() -> Vec<PairCase> {
    let (t, h, inter, vocab, rows) = (SEQ_LEN, 576, 1536, 49152, LOSS_ROWS);
    let (heads, kv_heads, hd) = (9, 3, 64);
    let (q, kv) = (heads * hd, kv_heads * hd);
    let (att_f, att_b) = attention_flops(t, heads, hd);
    let (qb, kvb) = (4.0 * (t * q) as f64, 4.0 * (t * kv) as f64);
    let attention = PairCase {
        // Forward: q, k, v in, out out; backward: q, k, v, out, d_out in, dq, dk, dv out.
        forward: side("attention_with_lse", att_f, 2.0 * qb + 2.0 * kvb),
        backward: side("attention_backward", att_b, 4.0 * qb + 4.0 * kvb),
        shape: format!("T{t} h{heads}/{kv_heads} d{hd} causal"),
        build: Box::new(move |gpu| {
            let qt = f32_tensor(gpu, 1, &[1, t, heads, hd])?;
            let kt = f32_tensor(gpu, 2, &[1, t, kv_heads, hd])?;
            let vt = f32_tensor(gpu, 3, &[1, t, kv_heads, hd])?;
            let d_out = f32_tensor(gpu, 4, &[1, t, heads, hd])?;
            let opts = AttentionOptions {
                causal: true,
                ..Default::default()
            };
            let mut rec = Recorder::new(gpu);
            let (out, lse) = attention_with_lse(&mut rec, &qt, &kt, &vt, None, opts)?;
            rec.submit();
            let (q2, k2, v2) = (qt.clone(), kt.clone(), vt.clone());
            works(
                move |rec| attention_with_lse(rec, &qt, &kt, &vt, None, opts).map(drop),
                move |rec| {
                    attention_backward(rec, &q2, &k2, &v2, &out, &lse, &d_out, None, opts).map(drop)
                },
            )
        }),
    };
    let n = (t * h) as f64;
    let norm = PairCase {
        // Forward: x², sum, ·r, ·w; backward: r again, w·dy, its dot with x, the correction.
        forward: side("rms_norm", 4.0 * n, 8.0 * n),
        backward: side("rms_norm_backward", 9.0 * n, 12.0 * n),
        shape: format!("{t}x{h}"),
        build: Box::new(move |gpu| {
            let (x, w) = (f32_tensor(gpu, 1, &[t, h])?, f32_tensor(gpu, 2, &[h])?);
            let dy = f32_tensor(gpu, 3, &[t, h])?;
            let (x2, w2) = (x.clone(), w.clone());
            works(
                move |rec| rms_norm(rec, &x, &w, 1e-5).map(drop),
                move |rec| rms_norm_backward(rec, &x2, &w2, &dy, 1e-5).map(drop),
            )
        }),
    };
    let n = (t * inter) as f64;
    let mlp = PairCase {
        // Sigmoid 3 (exp, add, divide) and two products; the backward's chain rule adds six.
        forward: side("swiglu", 5.0 * n, 12.0 * n),
        backward: side("swiglu_backward", 11.0 * n, 20.0 * n),
        shape: format!("{t}x{inter}"),
        build: Box::new(move |gpu| {
            let (g, u) = (
                f32_tensor(gpu, 1, &[t, inter])?,
                f32_tensor(gpu, 2, &[t, inter])?,
            );
            let dy = f32_tensor(gpu, 3, &[t, inter])?;
            let (g2, u2) = (g.clone(), u.clone());
            works(
                move |rec| swiglu(rec, &g, &u).map(drop),
                move |rec| swiglu_backward(rec, &g2, &u2, &dy).map(drop),
            )
        }),
    };
    let n = (rows * vocab) as f64;
    let loss = PairCase {
        // Max, subtract, exp, sum, divide; cross-entropy adds the one-hot and the row weight.
        forward: side("softmax", 5.0 * n, 8.0 * n),
        backward: side("cross_entropy", 7.0 * n, 8.0 * n),
        shape: format!("{rows}x{vocab}"),
        build: Box::new(move |gpu| {
            let x = f32_tensor(gpu, 1, &[rows, vocab])?;
            let targets: Vec<u32> = (0..rows as u32).map(|i| i * 1531 % vocab as u32).collect();
            let tok = Tensor::from_u32(gpu, &[rows], &targets)?;
            let wt = Tensor::from_f32(gpu, &[rows], &vec![1.0 / rows as f32; rows])?;
            let x2 = x.clone();
            works(
                move |rec| softmax(rec, &x, SoftmaxOptions::default()).map(drop),
                move |rec| cross_entropy(rec, &x2, &tok, &wt).map(drop),
            )
        }),
    };
    vec![
        attention,
        linear_pair("q|k|v", DType::Q4_1, t, q + 2 * kv, h),
        linear_pair("o (q_proj shape)", DType::Q4_1, t, h, q),
        linear_pair("gate|up", DType::Q4_1, t, 2 * inter, h),
        linear_pair("down", DType::Q4_1, t, h, inter),
        // SmolLM2's tied LM head is Q8_0 in its Q4_1 file.
        linear_pair("lm_head", DType::Q8_0, rows, vocab, h),
        lora_pair("lora q dA", t, h, RANK, (RANK, t, h)),
        lora_pair("lora q dB", t, RANK, q, (q, t, RANK)),
        norm,
        mlp,
        loss,
    ]
}
