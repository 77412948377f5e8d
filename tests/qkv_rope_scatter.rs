//! The fused QKV projection + RoPE + KV-cache scatter (`qkv_rope_scatter`) against an f64
//! reference: the Q4_1 weight dequantized on the host (tests/common/quant.rs), RoPE and the
//! cache rows written out here, for sequences with and without cached rows.
mod common;

use common::quant::{assert_texels_match, random_blocks};
use common::{assert_close, gpu_with, random, VARIANTS};
use navagent_gpu::gpu::kernels::attention::{seq_info, KvRef};
use navagent_gpu::gpu::kernels::qmatmul::{
    fused_rope_fits, qkv_rope_scatter, qmatmul, QMatmulOptions, QkvRope,
};
use navagent_gpu::gpu::{DType, Tensor, TexelTensor};

#[test]
fn fused_qkv_rope_and_scatter_match_f64_reference() {
    let (heads, kv, d, k, max_len, theta, eps) = (4, 2, 8, 64, 12, 1e4f64, 1e-5f64);
    let n = (heads + 2 * kv) * d;
    let (bytes, wv) = random_blocks(DType::Q4_1, n, k, 31);
    // Sequence 0 had 3 cached rows and gets 2 new ones; sequence 1 had 0 and gets 3.
    let (old, new) = ([3usize, 0], [2usize, 3]);
    let rows = new.iter().sum::<usize>();
    let x = random(32, rows * k);
    let g = random(33, k);
    let cache_len = 2 * max_len * kv * d;
    let (k0, v0) = (random(40, cache_len), random(41, cache_len));
    let owners: Vec<(usize, usize)> = (0..2)
        .flat_map(|b| (0..new[b]).map(move |i| (b, i)))
        .collect();

    // Host reference.
    let mut xn = vec![0.0f64; rows * k];
    for r in 0..rows {
        let row = &x[r * k..(r + 1) * k];
        let ms = row.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / k as f64;
        let inv = 1.0 / (ms + eps).sqrt();
        for i in 0..k {
            xn[r * k + i] = row[i] as f64 * inv * g[i] as f64;
        }
    }
    let mut want_q = vec![0.0f64; rows * heads * d];
    let mut want_k: Vec<f64> = k0.iter().map(|&v| v as f64).collect();
    let mut want_v: Vec<f64> = v0.iter().map(|&v| v as f64).collect();
    for (r, &(b, i)) in owners.iter().enumerate() {
        let qkv: Vec<f64> = (0..n)
            .map(|c| (0..k).map(|t| xn[r * k + t] * wv[c * k + t]).sum())
            .collect();
        let pos = (old[b] + i) as f64;
        let cache_row = b * max_len + old[b] + i;
        for head in 0..heads + 2 * kv {
            for pair in 0..d / 2 {
                let (xa, xb) = (qkv[head * d + 2 * pair], qkv[head * d + 2 * pair + 1]);
                let angle = pos * theta.powf(-((2 * pair) as f64) / d as f64);
                let (ra, rb) = (
                    xa * angle.cos() - xb * angle.sin(),
                    xb * angle.cos() + xa * angle.sin(),
                );
                let (dst, a, bv) = if head < heads {
                    (&mut want_q, (r * heads + head) * d, (ra, rb))
                } else if head < heads + kv {
                    (&mut want_k, (cache_row * kv + head - heads) * d, (ra, rb))
                } else {
                    (
                        &mut want_v,
                        (cache_row * kv + head - heads - kv) * d,
                        (xa, xb),
                    )
                };
                dst[a + 2 * pair] = bv.0;
                dst[a + 2 * pair + 1] = bv.1;
            }
        }
    }

    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        let w = Tensor::from_ggml_blocks(&gpu, &[n, k], DType::Q4_1, &bytes)
            .unwrap()
            .into_weight(&gpu);
        let xt = Tensor::from_f32(&gpu, &[rows, k], &x).unwrap();
        let gt = Tensor::from_f32(&gpu, &[k], &g).unwrap();
        let lens: Vec<usize> = old.iter().zip(&new).map(|(a, b)| a + b).collect();
        let seq = seq_info(&gpu, &lens, &old).unwrap();
        let row_seq: Vec<u32> = owners
            .iter()
            .flat_map(|&(b, i)| [b as u32, i as u32])
            .collect();
        let row_seq = Tensor::from_u32(&gpu, &[rows, 2], &row_seq).unwrap();
        let norm = Some((&gt, eps as f32));
        let mut paths = vec![false];
        if fused_rope_fits(&gpu) {
            paths.push(true);
        }
        // Caches in storage buffers and in texel tensors (CPU adapters), fused and not.
        let combos = paths.iter().flat_map(|&f| [(f, false), (f, true)]);
        for (fused, textures) in combos {
            let shape = [2, max_len, kv, d];
            let (kb, vb, kt, vt);
            let (kc, vc): (KvRef, KvRef) = if textures {
                kt = TexelTensor::from_f32(&gpu, &shape, &k0).unwrap();
                vt = TexelTensor::from_f32(&gpu, &shape, &v0).unwrap();
                ((&kt).into(), (&vt).into())
            } else {
                kb = Tensor::from_f32(&gpu, &shape, &k0).unwrap();
                vb = Tensor::from_f32(&gpu, &shape, &v0).unwrap();
                ((&kb).into(), (&vb).into())
            };
            let q = gpu
                .record(|rec| {
                    if !fused {
                        let qkv = qmatmul(
                            rec,
                            &xt,
                            &w,
                            QMatmulOptions {
                                norm,
                                ..Default::default()
                            },
                        )?;
                        return qkv_rope_scatter(
                            rec,
                            &qkv,
                            &seq,
                            &row_seq,
                            kc,
                            vc,
                            heads,
                            theta as f32,
                            false,
                        );
                    }
                    let rope = QkvRope {
                        seq: &seq,
                        row_seq: &row_seq,
                        k_cache: kc,
                        v_cache: vc,
                        n_heads: heads,
                        theta: theta as f32,
                    };
                    qmatmul(
                        rec,
                        &xt,
                        &w,
                        QMatmulOptions {
                            norm,
                            rope: Some(rope),
                            ..Default::default()
                        },
                    )
                })
                .unwrap();
            assert_eq!(q.shape(), [rows, heads, d]);
            // The fused epilogue writes a texel copy of q beside texel caches (for attention's
            // scores) where the device keeps texel activations.
            assert_texels_match(
                &format!("q fused={fused} textures={textures} {variant:?}"),
                &q,
                &gpu,
                fused && textures && gpu.registry.texel_activations(),
            );
            for (what, got, want) in [
                ("q", q.read_f32(&gpu).unwrap(), &want_q),
                ("k cache", kc.read_f32(&gpu).unwrap(), &want_k),
                ("v cache", vc.read_f32(&gpu).unwrap(), &want_v),
            ] {
                assert_close(
                    &format!("{what} fused={fused} textures={textures} {variant:?}"),
                    &got,
                    want,
                    1e-5,
                );
            }
        }
    }
}
