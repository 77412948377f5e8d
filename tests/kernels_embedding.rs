//! Embedding gather from f32 and f16 tables against the host's own rows, over widths that are
//! 1, odd, and (non-)multiples of 4; out-of-range ids are refused before any GPU work.
mod common;

use common::*;
use navagent_gpu::gpu::kernels::embedding::embedding;
use navagent_gpu::gpu::{Tensor, Variant};

/// A gather copies: f32 rows come back bit for bit, f16 rows exactly as the f16-rounded table.
const TOL_F32: f64 = 0.0;
const TOL_F16: f64 = 0.0;

#[test]
fn embedding_gathers_f32_and_f16_rows() {
    let gpu = gpu_with(Variant::Register);
    let mut seed = 3000;
    for &(vocab, d, n) in &[
        (1, 1, 1),
        (5, 3, 7),
        (17, 4, 9),
        (33, 8, 1),
        (100, 63, 40),
        (300, 256, 65),
        (7, 2, 0),
    ] {
        for f16 in [false, true] {
            seed += 10;
            let mut table = random(seed, vocab * d);
            if f16 {
                table = round_f16(&table);
            }
            let ids: Vec<u32> = random(seed + 1, n)
                .iter()
                .map(|v| (((v + 1.0) / 2.0 * vocab as f32) as u32).min(vocab as u32 - 1))
                .collect();
            let tt = if f16 {
                Tensor::from_f32_as_f16(&gpu, &[vocab, d], &table)
            } else {
                Tensor::from_f32(&gpu, &[vocab, d], &table)
            }
            .unwrap();
            let out = gpu.record(|rec| embedding(rec, &tt, &ids)).unwrap();
            assert_eq!(out.shape(), &[n, d]);
            let want: Vec<f64> = ids
                .iter()
                .flat_map(|&id| to_f64(&table[id as usize * d..(id as usize + 1) * d]))
                .collect();
            let label = format!("embedding vocab {vocab} d {d} n {n} f16 {f16}");
            let tol = if f16 { TOL_F16 } else { TOL_F32 };
            assert_close(&label, &out.read_f32(&gpu).unwrap(), &want, tol);
        }
    }
}

#[test]
fn embedding_refuses_an_out_of_range_id_naming_it_and_the_vocab() {
    let gpu = gpu_with(Variant::Register);
    let table = Tensor::from_f32(&gpu, &[10, 4], &random(1, 40)).unwrap();
    let before = gpu.record(|rec| Ok(rec.dispatch_count())).unwrap();
    assert_eq!(before, 0);
    let err = gpu
        .record(|rec| {
            let r = embedding(rec, &table, &[3, 9, 10, 2]);
            assert_eq!(
                rec.dispatch_count(),
                0,
                "nothing may be recorded for a bad id"
            );
            r
        })
        .unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("token id 10") && msg.contains("vocab size 10"),
        "{msg}"
    );
    assert!(
        msg.contains("kernels_embedding.rs"),
        "error should name the caller: {msg}"
    );
    let vec = Tensor::from_f32(&gpu, &[40], &random(1, 40)).unwrap();
    let msg = gpu
        .record(|rec| embedding(rec, &vec, &[0]))
        .unwrap_err()
        .to_string();
    assert!(msg.contains("[vocab, d]") && msg.contains("[40]"), "{msg}");
}
