//! The losses' backward (softmax cross-entropy over the full vocabulary at selected rows,
//! squared error) against central differences of f64 forwards written here, on every device
//! setup; their numpy fixtures and guards are in tests/grad_pointwise.rs.
mod common;

use common::grad::{central_difference, read, run, upload, FD_STEP};
use common::*;
use navagent_gpu::gpu::kernels::elementwise::squared_error;
use navagent_gpu::gpu::kernels::softmax::{cross_entropy, cross_entropy_host_targets};
use navagent_gpu::gpu::Tensor;

/// exp(l − m)/s with s summed in f32 over <= 49152/64 terms per thread: ~1e-6 (seen <= 5e-8).
const TOL_CE: f64 = 1e-5;
/// f32 sum of <= 4099 squares over 256 threads, then a tree: ~1e-6 (seen <= 7e-8); d_a is one
/// f32 subtraction.
const TOL_SE: f64 = 1e-5;

/// One row's w·(logsumexp(row) − row[target]).
fn ce_row_loss(row: &[f64], target: usize, w: f64) -> f64 {
    let m = row.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let lse = m + row.iter().map(|l| (l - m).exp()).sum::<f64>().ln();
    w * (lse - row[target])
}

// ---------------------------------------------------------------- cross-entropy

/// Seeded logits (3·U[-1, 1) + offset, as f32), targets and row weights cycling 1, 0, 0.5, 0.7.
fn ce_inputs(seed: u64, rows: usize, vocab: usize, offset: f32) -> (Vec<f32>, Vec<u32>, Vec<f32>) {
    let logits = random(seed, rows * vocab)
        .iter()
        .map(|v| 3.0 * v + offset)
        .collect();
    let targets = random(seed + 1, rows)
        .iter()
        .map(|v| ((v + 1.0) / 2.0 * vocab as f32) as u32 % vocab as u32)
        .collect();
    let weights = (0..rows).map(|r| [1.0, 0.0, 0.5, 0.7][r % 4]).collect();
    (logits, targets, weights)
}

#[test]
fn cross_entropy_matches_central_differences() {
    // (rows, vocab, offset): +80 makes exp overflow f32 without the max subtraction. Rows are
    // independent, so each row's FD is of its own loss term; at vocab 49152 FD runs on a few
    // sampled logits (the target's among them) and the rest meet the analytic softmax − onehot.
    let cases = [
        (4, 5, 0.0),
        (4, 5, 80.0),
        (3, 1000, 0.0),
        (3, 1000, 80.0),
        (2, 49152, 0.0),
        (3, 49152, 80.0),
    ];
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for (k, &(rows, vocab, offset)) in cases.iter().enumerate() {
            let (logits, targets, weights) = ce_inputs(9700 + 10 * k as u64, rows, vocab, offset);
            let tl = upload(&gpu, &[rows, vocab], &logits);
            let (loss, d_logits) = run(&gpu, |rec| {
                cross_entropy_host_targets(rec, &tl, &targets, &weights)
            });
            assert_eq!(
                (loss.shape(), d_logits.shape()),
                (&[rows][..], &[rows, vocab][..])
            );
            let (loss, d_logits) = (read(&gpu, &loss), read(&gpu, &d_logits));
            let label = |what: &str| {
                format!(
                    "cross_entropy[{}] {what} rows {rows} vocab {vocab} offset {offset}",
                    variant.name()
                )
            };
            let l64 = to_f64(&logits);
            let rows_of = |r: usize| &l64[r * vocab..(r + 1) * vocab];
            let want_loss: Vec<f64> = (0..rows)
                .map(|r| ce_row_loss(rows_of(r), targets[r] as usize, weights[r] as f64))
                .collect();
            assert_close(&label("loss"), &loss, &want_loss, TOL_CE);
            for r in 0..rows {
                let (t, w) = (targets[r] as usize, weights[r] as f64);
                let f = |row: &[f64]| ce_row_loss(row, t, w);
                let got = &d_logits[r * vocab..(r + 1) * vocab];
                let row_label = label(&format!("d_logits row {r} (target {t}, weight {w})"));
                if vocab <= 1000 {
                    assert_close(
                        &row_label,
                        got,
                        &central_difference(&f, rows_of(r), FD_STEP),
                        TOL_CE,
                    );
                    continue;
                }
                let m = rows_of(r).iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let s: f64 = rows_of(r).iter().map(|l| (l - m).exp()).sum();
                let analytic: Vec<f64> = rows_of(r)
                    .iter()
                    .enumerate()
                    .map(|(j, l)| w * ((l - m).exp() / s - (j == t) as u8 as f64))
                    .collect();
                assert_close(&row_label, got, &analytic, TOL_CE);
                let picks = [t, 0, 1, vocab / 3, vocab / 2, vocab - 1];
                let fd: Vec<f64> = picks
                    .iter()
                    .map(|&j| {
                        let mut probe = rows_of(r).to_vec();
                        probe[j] += FD_STEP;
                        let up = f(&probe);
                        probe[j] -= 2.0 * FD_STEP;
                        (up - f(&probe)) / (2.0 * FD_STEP)
                    })
                    .collect();
                let sampled: Vec<f32> = picks.iter().map(|&j| got[j]).collect();
                assert_close(&format!("{row_label} sampled FD"), &sampled, &fd, TOL_CE);
            }
        }
    }
}

#[test]
fn cross_entropy_device_target_past_vocab_gives_nan_loss_and_zero_gradient() {
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        let (logits, _, _) = ce_inputs(9900, 2, 7, 0.0);
        let tl = upload(&gpu, &[2, 7], &logits);
        let tt = Tensor::from_u32(&gpu, &[2], &[3, 7]).unwrap();
        let tw = upload(&gpu, &[2], &[1.0, 1.0]);
        let (loss, d) = run(&gpu, |rec| cross_entropy(rec, &tl, &tt, &tw));
        let (loss, d) = (read(&gpu, &loss), read(&gpu, &d));
        let want = ce_row_loss(&to_f64(&logits[..7]), 3, 1.0);
        assert_close("row 0 loss beside the bad row", &loss[..1], &[want], TOL_CE);
        assert!(
            loss[1].is_nan(),
            "a target past vocab must give a NaN loss, got {}",
            loss[1]
        );
        assert!(
            d[7..].iter().all(|&g| g == 0.0),
            "and a zero gradient: {:?}",
            &d[7..]
        );
    }
}

// ---------------------------------------------------------------- squared error

#[test]
fn squared_error_matches_central_differences_and_is_deterministic() {
    // One element, odd sizes, more elements than the 256 threads, a non-multiple of 256.
    for variant in VARIANTS {
        let gpu = gpu_with(variant);
        for (k, n) in [1, 7, 257, 1000, 4099].into_iter().enumerate() {
            let seed = 9950 + 10 * k as u64;
            let (a, b) = (random(seed, n), random(seed + 1, n));
            let b64 = to_f64(&b);
            let loss_of = |xs: &[f64]| {
                xs.iter()
                    .zip(&b64)
                    .map(|(x, y)| (x - y).powi(2))
                    .sum::<f64>()
                    / 2.0
            };
            let (ta, tb) = (upload(&gpu, &[n], &a), upload(&gpu, &[n], &b));
            let (loss, d_a) = run(&gpu, |rec| squared_error(rec, &ta, &tb));
            assert_eq!((loss.shape(), d_a.shape()), (&[1][..], &[n][..]));
            let label = |what| format!("squared_error[{}] {what} n {n}", variant.name());
            assert_close(
                &label("loss"),
                &read(&gpu, &loss),
                &[loss_of(&to_f64(&a))],
                TOL_SE,
            );
            let want = central_difference(&loss_of, &to_f64(&a), FD_STEP);
            assert_close(&label("d_a"), &read(&gpu, &d_a), &want, TOL_SE);
            let (again, _) = run(&gpu, |rec| squared_error(rec, &ta, &tb));
            assert_eq!(
                read(&gpu, &again)[0].to_bits(),
                read(&gpu, &loss)[0].to_bits(),
                "{}",
                label("rerun")
            );
        }
    }
}
