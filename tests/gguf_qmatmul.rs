//! qmatmul (weights dequantized in-kernel, f32 accumulation) against an f64 product with the
//! weights dequantized on the host by the tests' own code (tests/common/quant.rs: ggml's block
//! formats written out independently of src/), for every dtype, row count, and the fused
//! epilogues (the fused QKV + RoPE + cache scatter: tests/qkv_rope_scatter.rs).
mod common;

use common::quant::{assert_texels_match, random_blocks, reference};
use common::{assert_close, gpu_with, random, VARIANTS};
use navagent_gpu::gpu::kernels::qmatmul::{interleave_rows, qmatmul, QMatmulOptions};
use navagent_gpu::gpu::{DType, Tensor, Variant};

#[test]
fn quantized_products_match_host_dequantization() {
    // n not a multiple of the 8 columns an invocation owns and m not a multiple of the row tile
    // exercise the edges; n = 302 (not a multiple of 4) takes the one-scale-per-load path.
    // One-row products of n = 300 take 4 columns per invocation, of n = 1100 eight: on one
    // device, so their pipelines must not be mistaken for each other.
    let k = 160;
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for (ti, ty) in [DType::Q8_0, DType::Q4_0, DType::Q4_1]
            .into_iter()
            .enumerate()
        {
            for (n, ms) in [
                (300, &[1, 3, 8, 13, 37][..]),
                (302, &[1, 5, 48][..]),
                (1100, &[1, 9][..]),
            ] {
                let (bytes, w) = random_blocks(ty, n, k, 10 + ti as u64 + n as u64);
                let wt = Tensor::from_ggml_blocks(&gpu, &[n, k], ty, &bytes)
                    .unwrap()
                    .into_weight(&gpu);
                // The device layout dequantizes back to the same values on the host.
                let back = wt.read_f32(&gpu).unwrap();
                assert_close(&format!("{} readback", ty.name()), &back, &w, 1e-7);
                for &m in ms {
                    let x = random(100 + m as u64, m * k);
                    let xt = Tensor::from_f32(&gpu, &[m, k], &x).unwrap();
                    let got = gpu
                        .record(|rec| qmatmul(rec, &xt, &wt, QMatmulOptions::default()))
                        .unwrap();
                    assert_close(
                        &format!("{} n={n} m={m} {variant:?}", ty.name()),
                        &got.read_f32(&gpu).unwrap(),
                        &reference(&x, &w, m, n, k),
                        1e-5,
                    );
                }
            }
        }
    }
}

#[test]
fn dense_rows_residual_and_fused_swiglu() {
    for variant in VARIANTS {
        dense_rows_residual_and_fused_swiglu_on(&gpu_with(variant));
    }
}

fn dense_rows_residual_and_fused_swiglu_on(gpu: &navagent_gpu::gpu::Gpu) {
    let (n, k, m) = (96, 64, 5);
    let w = random(1, n * k);
    let x = random(2, m * k);
    let res = random(3, m * n);
    let xt = Tensor::from_f32(gpu, &[m, k], &x).unwrap();
    let w64: Vec<f64> = w.iter().map(|&v| v as f64).collect();
    let mut want = reference(&x, &w64, m, n, k);
    for (a, r) in want.iter_mut().zip(&res) {
        *a += *r as f64;
    }
    let rt = Tensor::from_f32(gpu, &[m, n], &res).unwrap();
    for (name, wt, tol) in [
        (
            "f32",
            Tensor::from_f32(gpu, &[n, k], &w).unwrap().into_weight(gpu),
            1e-6,
        ),
        (
            "f16",
            Tensor::from_f32_as_f16(gpu, &[n, k], &w)
                .unwrap()
                .into_weight(gpu),
            2e-3,
        ),
    ] {
        let got = gpu
            .record(|rec| {
                qmatmul(
                    rec,
                    &xt,
                    &wt,
                    QMatmulOptions {
                        residual: Some(&rt),
                        ..Default::default()
                    },
                )
            })
            .unwrap();
        assert_close(
            &format!("{name} + residual"),
            &got.read_f32(gpu).unwrap(),
            &want,
            tol,
        );
    }
    // SwiGLU over interleaved Q4_1 gate/up rows: silu(x·gᵀ) · (x·uᵀ).
    let inter = 64;
    let (gb, gv) = random_blocks(DType::Q4_1, inter, k, 7);
    let (ub, uv) = random_blocks(DType::Q4_1, inter, k, 8);
    let row_bytes = k / 32 * 20;
    let wt = Tensor::from_ggml_blocks(
        gpu,
        &[2 * inter, k],
        DType::Q4_1,
        &interleave_rows(&gb, &ub, row_bytes),
    )
    .unwrap()
    .into_weight(gpu);
    let (g, u) = (
        reference(&x, &gv, m, inter, k),
        reference(&x, &uv, m, inter, k),
    );
    let want: Vec<f64> = g
        .iter()
        .zip(&u)
        .map(|(&g, &u)| g / (1.0 + (-g).exp()) * u)
        .collect();
    let got = gpu
        .record(|rec| {
            qmatmul(
                rec,
                &xt,
                &wt,
                QMatmulOptions {
                    swiglu: true,
                    ..Default::default()
                },
            )
        })
        .unwrap();
    assert_eq!(got.shape(), [m, inter]);
    assert_close("swiglu q4_1", &got.read_f32(gpu).unwrap(), &want, 1e-5);
}

#[test]
fn activations_chained_through_texel_copies_match_reference() {
    // An MLP block as the LLM runs it: RMSNorm + gate/up + SwiGLU (8 interleaved columns an
    // invocation: n = 1024), down projection + residual, then a product that reads the
    // residual stream. Where the device keeps texel copies every producer writes one and
    // every consumer reads it; one row (decode) and a 4-row tile.
    let (k, inter, n_out, eps) = (64, 512, 40, 1e-5f32);
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        let texels = gpu.registry.texel_activations();
        let (gb, gv) = random_blocks(DType::Q4_1, inter, k, 31);
        let (ub, uv) = random_blocks(DType::Q4_1, inter, k, 32);
        let (db, dv) = random_blocks(DType::Q8_0, k, inter, 33);
        let (ob, ov) = random_blocks(DType::Q4_1, n_out, k, 34);
        let upload = |shape: &[usize], ty, bytes: &[u8]| {
            Tensor::from_ggml_blocks(&gpu, shape, ty, bytes)
                .unwrap()
                .into_weight(&gpu)
        };
        let w_gu = upload(
            &[2 * inter, k],
            DType::Q4_1,
            &interleave_rows(&gb, &ub, k / 32 * 20),
        );
        let w_down = upload(&[k, inter], DType::Q8_0, &db);
        let w_o = upload(&[n_out, k], DType::Q4_1, &ob);
        let norm: Vec<f32> = random(35, k).iter().map(|v| 1.0 + 0.5 * v).collect();
        let norm_t = Tensor::from_f32(&gpu, &[k], &norm)
            .unwrap()
            .into_weight(&gpu);
        for m in [1, 3] {
            let x = random(36 + m as u64, m * k);
            let xt = Tensor::activation_from_f32(&gpu, &[m, k], &x).unwrap();
            assert_texels_match("x upload", &xt, &gpu, texels);
            let (a, b, c) = gpu
                .record(|rec| {
                    let a = qmatmul(
                        rec,
                        &xt,
                        &w_gu,
                        QMatmulOptions {
                            swiglu: true,
                            norm: Some((&norm_t, eps)),
                            ..Default::default()
                        },
                    )?;
                    let b = qmatmul(
                        rec,
                        &a,
                        &w_down,
                        QMatmulOptions {
                            residual: Some(&xt),
                            ..Default::default()
                        },
                    )?;
                    let c = qmatmul(rec, &b, &w_o, QMatmulOptions::default())?;
                    Ok((a, b, c))
                })
                .unwrap();
            // f64 reference of the same chain.
            let mut xn = vec![0.0f32; m * k];
            for r in 0..m {
                let row = &x[r * k..(r + 1) * k];
                let ms = row.iter().map(|&v| v as f64 * v as f64).sum::<f64>() / k as f64;
                let inv = 1.0 / (ms + eps as f64).sqrt();
                for i in 0..k {
                    xn[r * k + i] = (row[i] as f64 * inv * norm[i] as f64) as f32;
                }
            }
            let (g, u) = (
                reference(&xn, &gv, m, inter, k),
                reference(&xn, &uv, m, inter, k),
            );
            let a_want: Vec<f64> = g
                .iter()
                .zip(&u)
                .map(|(&g, &u)| g / (1.0 + (-g).exp()) * u)
                .collect();
            let a32: Vec<f32> = a_want.iter().map(|&v| v as f32).collect();
            let mut b_want = reference(&a32, &dv, m, k, inter);
            for (bw, &xv) in b_want.iter_mut().zip(&x) {
                *bw += xv as f64;
            }
            let b32: Vec<f32> = b_want.iter().map(|&v| v as f32).collect();
            let c_want = reference(&b32, &ov, m, n_out, k);
            let what = format!("{variant:?} m={m}");
            assert_close(
                &format!("{what} swiglu"),
                &a.read_f32(&gpu).unwrap(),
                &a_want,
                1e-5,
            );
            assert_close(
                &format!("{what} down + residual"),
                &b.read_f32(&gpu).unwrap(),
                &b_want,
                1e-5,
            );
            assert_close(
                &format!("{what} o"),
                &c.read_f32(&gpu).unwrap(),
                &c_want,
                1e-5,
            );
            assert_texels_match(&format!("{what} swiglu"), &a, &gpu, texels);
            assert_texels_match(&format!("{what} down + residual"), &b, &gpu, texels);
            assert_texels_match(&format!("{what} o"), &c, &gpu, texels);
        }
    }
}

#[test]
fn shape_errors_are_reported_before_recording() {
    let gpu = gpu_with(VARIANTS[0]);
    let x = Tensor::from_f32(&gpu, &[2, 48], &random(1, 96)).unwrap();
    let w = Tensor::from_f32(&gpu, &[8, 48], &random(2, 384)).unwrap();
    let err = gpu
        .record(|rec| qmatmul(rec, &x, &w, QMatmulOptions::default()))
        .unwrap_err();
    assert!(err.to_string().contains("multiple of 32"), "{err}");
    assert!(Tensor::from_ggml_blocks(&gpu, &[2, 32], DType::Q4_1, &[0u8; 20]).is_err());
}

#[test]
fn texture_copy_of_a_weight_gives_the_buffer_result() {
    let gpu = gpu_with(Variant::Register);
    if !gpu.registry.texture_weights() {
        return;
    }
    // 4100 rows of 32 Q8_0 values: 8200 quant + 1025 scale texels, so the copy spans two full
    // 4096-texel rows and a partial one.
    let (n, k, m) = (4100, 32, 3);
    let (bytes, wv) = random_blocks(DType::Q8_0, n, k, 21);
    let plain = Tensor::from_ggml_blocks(&gpu, &[n, k], DType::Q8_0, &bytes).unwrap();
    let textured = plain.reshape(&[n, k]).unwrap().into_weight(&gpu);
    let xv = random(22, m * k);
    let x = Tensor::from_f32(&gpu, &[m, k], &xv).unwrap();
    let run = |w: &Tensor| {
        gpu.record(|rec| qmatmul(rec, &x, w, QMatmulOptions::default()))
            .unwrap()
            .read_f32(&gpu)
            .unwrap()
    };
    let through_texture = run(&textured);
    assert_close(
        "product through the texture copy",
        &through_texture,
        &reference(&xv, &wv, m, n, k),
        1e-5,
    );
    assert_eq!(
        run(&plain),
        through_texture,
        "texture and buffer reads differ"
    );
}

/// The QKV projection with RoPE and the cache writes as its epilogue, and the projection
/// followed by qkv_rope_scatter, both against an f64 host reference (RMSNorm, product with the
/// host-dequantized weights, interleaved-pair RoPE at each row's position, cache rows written
/// at old_len + index), for packed rows of two sequences.
/// The quant plane's row tiles place every block of a tensor in its own slot, with a last
/// partial tile packed after the full ones, and block j of a tile's rows side by side.
#[test]
fn quant_block_slots_are_a_permutation_with_tiles_block_major() {
    use navagent_gpu::gpu::dtype::{quant_block_slot, QUANT_ROW_TILE};
    for (rows, nb) in [(1, 1), (64, 2), (130, 3), (200, 18)] {
        let mut seen = vec![false; rows * nb];
        for r in 0..rows {
            for j in 0..nb {
                let slot = quant_block_slot(r, j, rows, nb);
                assert!(
                    slot < rows * nb && !seen[slot],
                    "rows {rows} nb {nb}: ({r}, {j})"
                );
                seen[slot] = true;
            }
        }
        if rows > QUANT_ROW_TILE {
            // Rows 0 and 1 of the first tile are neighbours at every block.
            assert_eq!(
                quant_block_slot(1, 1, rows, nb),
                quant_block_slot(0, 1, rows, nb) + 1
            );
            assert_eq!(quant_block_slot(0, 1, rows, nb), QUANT_ROW_TILE);
        }
    }
}
