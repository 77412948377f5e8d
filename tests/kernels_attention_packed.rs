//! Packed attention rows (sequences of different lengths in one batch of rows) against the
//! padded f64 reference, and the `max_keys` bound: a row with more keys than the bound gives
//! NaN, never a wrong answer.
mod common;

use common::attention::{attention_f64, shape, Shape};
use common::*;
use navagent_gpu::gpu::kernels::attention::{
    attention, attention_packed, seq_info, AttentionOptions,
};
use navagent_gpu::gpu::{Tensor, Variant};

/// As tests/kernels_attention.rs: f32 dot products over head_dim <= 64 and a softmax over
/// <= 300 keys of values in [-1, 1).
const TOL_F32: f64 = 2e-5;

/// Packed rows (sequences with 5, 0, 1 and 3 new rows back to back, no padding; then 13, 1,
/// 20 and 6, enough rows for the subgroup kernel, whose 8-lane groups then straddle sequences)
/// equal the padded f64 reference row for row, in both variants; a bad row table is refused.
#[test]
fn packed_rows_of_different_lengths_match_padded_reference() {
    packed_case([5, 0, 1, 3], [2, 7, 70, 0]);
    packed_case([13, 1, 20, 6], [2, 7, 50, 0]);
}

fn packed_case(new_rows: [usize; 4], old_lens: [usize; 4]) {
    let s = Shape {
        batch: 4,
        q_len: *new_rows.iter().max().unwrap(),
        n_heads: 6,
        n_kv_heads: 2,
        head_dim: 64,
        kv_cap: 80,
    };
    let (h, d) = (s.n_heads, s.head_dim);
    let q_pad = random(31, s.batch * s.q_len * h * d);
    let k = random(32, s.batch * s.kv_cap * s.n_kv_heads * d);
    let v = random(33, k.len());
    let seq: Vec<(usize, usize)> = old_lens
        .iter()
        .zip(&new_rows)
        .map(|(&o, &n)| (o + n, o))
        .collect();
    let (want_pad, _) = attention_f64(&s, &q_pad, &k, &v, &seq, true, 1.0 / 8.0);
    let (mut q, mut want, mut table) = (Vec::new(), Vec::new(), Vec::new());
    for (b, &n) in new_rows.iter().enumerate() {
        for i in 0..n {
            let r = (b * s.q_len + i) * h * d;
            q.extend_from_slice(&q_pad[r..r + h * d]);
            want.extend_from_slice(&want_pad[r..r + h * d]);
            table.extend([b as u32, i as u32]);
        }
    }
    let rows = table.len() / 2;
    let kv_shape = [s.batch, s.kv_cap, s.n_kv_heads, d];
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        let tq = Tensor::from_f32(&gpu, &[rows, h, d], &q).unwrap();
        let tk = Tensor::from_f32(&gpu, &kv_shape, &k).unwrap();
        let tv = Tensor::from_f32(&gpu, &kv_shape, &v).unwrap();
        let lens: Vec<usize> = seq.iter().map(|x| x.0).collect();
        let offs: Vec<usize> = seq.iter().map(|x| x.1).collect();
        let tseq = seq_info(&gpu, &lens, &offs).unwrap();
        let trows = Tensor::from_u32(&gpu, &[rows, 2], &table).unwrap();
        let opts = AttentionOptions {
            causal: true,
            scale: None,
            max_keys: None,
        };
        let out = gpu
            .record(|rec| attention_packed(rec, &tq, &tk, &tv, &tseq, &trows, opts))
            .unwrap();
        assert_eq!(out.shape(), &[rows, h, d]);
        let label = format!("packed attention[{}] {new_rows:?}", variant.name());
        assert_close(&label, &out.read_f32(&gpu).unwrap(), &want, TOL_F32);
        let short = Tensor::from_u32(&gpu, &[rows - 1, 2], &table[2..]).unwrap();
        let err = gpu
            .record(|rec| attention_packed(rec, &tq, &tk, &tv, &tseq, &short, opts))
            .unwrap_err()
            .to_string();
        assert!(err.contains("row_seq"), "{err}");
    }
}

/// `max_keys` sizes the few-rows path's score rows; a row that sees more keys than the bound
/// comes out NaN (never a plausible wrong answer), the others exact.
#[test]
fn a_max_keys_bound_below_a_rows_keys_gives_nan_not_a_wrong_answer() {
    let gpu = gpu_with(Variant::Register);
    let (heads, kv_heads, d, cap) = (6, 2, 16, 24);
    let kv_shape = [2, cap, kv_heads, d];
    let q = random(91, 2 * heads * d);
    let k = random(92, kv_shape.iter().product());
    let v = random(93, kv_shape.iter().product());
    let seq = [(5, 4), (20, 19)];
    let shape = shape(2, 1, heads, kv_heads, d, cap);
    let (want, _) = attention_f64(&shape, &q, &k, &v, &seq, true, 1.0 / (d as f64).sqrt());
    let tq = Tensor::from_f32(&gpu, &[2, 1, heads, d], &q).unwrap();
    let tk = Tensor::from_f32(&gpu, &kv_shape, &k).unwrap();
    let tv = Tensor::from_f32(&gpu, &kv_shape, &v).unwrap();
    let tseq = seq_info(&gpu, &[5, 20], &[4, 19]).unwrap();
    for (max_keys, long_row_ok) in [(20, true), (8, false)] {
        let opts = AttentionOptions {
            causal: true,
            scale: None,
            max_keys: Some(max_keys),
        };
        let out = gpu
            .record(|rec| attention(rec, &tq, &tk, &tv, Some(&tseq), opts))
            .unwrap()
            .read_f32(&gpu)
            .unwrap();
        let row = heads * d;
        let label = format!("max_keys {max_keys}");
        assert_close(
            &format!("{label}: 5-key row"),
            &out[..row],
            &want[..row],
            TOL_F32,
        );
        if long_row_ok {
            assert_close(
                &format!("{label}: 20-key row"),
                &out[row..],
                &want[row..],
                TOL_F32,
            );
        } else {
            assert!(
                out[row..].iter().all(|x| x.is_nan()),
                "{label}: the 20-key row must be NaN, got {:?}",
                &out[row..row + 4]
            );
        }
    }
}
