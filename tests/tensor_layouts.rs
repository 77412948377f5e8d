//! The device-specific copies beside a tensor's buffer follow every write, whoever writes:
//! a weight's texture copy is refreshed after a kernel, a recorded copy or a host write (so an
//! optimizer may update weights in place on every adapter), and an activation's texel copy is
//! copied along with aligned rows or marked stale, never read while it differs.
mod common;

use common::{assert_close, random, Setup, VARIANTS};
use navagent_gpu::gpu::kernels::matmul_backward::{matmul_product, ProductOptions};
use navagent_gpu::gpu::kernels::qmatmul::{qmatmul, QMatmulOptions};
use navagent_gpu::gpu::{Gpu, Tensor};

/// y = x·Wᵀ in f64 for x [m, k] and W [n, k].
fn reference(x: &[f32], w: &[f32], m: usize, n: usize, k: usize) -> Vec<f64> {
    let mut y = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            y[i * n + j] = (0..k)
                .map(|p| x[i * k + p] as f64 * w[j * k + p] as f64)
                .sum();
        }
    }
    y
}

fn product(gpu: &Gpu, x: &Tensor, w: &Tensor) -> Vec<f32> {
    gpu.record(|rec| qmatmul(rec, x, w, QMatmulOptions::default()))
        .unwrap()
        .read_f32(gpu)
        .unwrap()
}

#[test]
fn a_weight_written_in_place_is_read_with_its_new_values_on_every_setup() {
    let (m, n, k) = (3, 8, 64);
    for setup in VARIANTS {
        let gpu = common::gpu_with(setup);
        let what = |s: &str| format!("{s} [{}]", setup.name());
        let mut wv = random(1, n * k);
        let w = Tensor::from_f32(&gpu, &[n, k], &wv)
            .unwrap()
            .into_weight(&gpu);
        let xv = random(2, m * k);
        let x = Tensor::from_f32(&gpu, &[m, k], &xv).unwrap();
        assert_close(
            &what("before"),
            &product(&gpu, &x, &w),
            &reference(&xv, &wv, m, n, k),
            1e-5,
        );

        // A host write of two rows.
        let rows = random(3, 2 * k);
        w.write_f32(&gpu, 3 * k, &rows).unwrap();
        wv[3 * k..5 * k].copy_from_slice(&rows);
        assert_close(
            &what("after write_f32"),
            &product(&gpu, &x, &w),
            &reference(&xv, &wv, m, n, k),
            1e-5,
        );

        // A kernel accumulating into the weight (what a gradient step does): W += Aᵀ·B.
        let (a, b) = (random(4, 2 * n), random(5, 2 * k));
        let ta = Tensor::from_f32(&gpu, &[2, n], &a).unwrap();
        let tb = Tensor::from_f32(&gpu, &[2, k], &b).unwrap();
        let t_a = ProductOptions {
            transpose_a: true,
            ..Default::default()
        };
        gpu.record(|rec| matmul_product(rec, &ta, &tb, t_a, Some(&w)).map(|_| ()))
            .unwrap();
        for i in 0..n {
            for j in 0..k {
                wv[i * k + j] += a[i] * b[j] + a[n + i] * b[k + j];
            }
        }
        assert_close(
            &what("after an in-place kernel"),
            &product(&gpu, &x, &w),
            &reference(&xv, &wv, m, n, k),
            1e-5,
        );

        // A recorded copy into the weight's first row.
        let src_rows = random(6, k);
        let src = Tensor::from_f32(&gpu, &[k], &src_rows).unwrap();
        gpu.record(|rec| {
            rec.copy(&src, 0, &w, 0, (k * 4) as u64);
            Ok(())
        })
        .unwrap();
        wv[..k].copy_from_slice(&src_rows);
        assert_close(
            &what("after a recorded copy"),
            &product(&gpu, &x, &w),
            &reference(&xv, &wv, m, n, k),
            1e-5,
        );
    }
}

#[test]
fn texel_copies_follow_aligned_row_copies_and_go_stale_otherwise() {
    let gpu = common::gpu_with(Setup::Register);
    if !gpu.registry.texel_activations() {
        panic!("the register setup has texel activations on lavapipe and on GPUs alike");
    }
    let (rows, d) = (6, 32);
    let v = random(7, rows * d);
    let src = Tensor::activation_from_f32(&gpu, &[rows, d], &v).unwrap();
    assert!(
        src.texels().is_some(),
        "an activation upload has its texel copy"
    );

    // Whole rows (d a multiple of 4): the texels are copied along and stay current.
    let dst = Tensor::activation_from_f32(&gpu, &[2, d], &vec![0.0; 2 * d]).unwrap();
    gpu.record(|rec| {
        rec.copy(&src, (4 * d * 4) as u64, &dst, 0, (d * 4) as u64);
        rec.copy(&src, (d * 4) as u64, &dst, (d * 4) as u64, (d * 4) as u64);
        Ok(())
    })
    .unwrap();
    let want: Vec<f32> = [&v[4 * d..5 * d], &v[d..2 * d]].concat();
    assert_eq!(dst.read_f32(&gpu).unwrap(), want);
    let texels = dst
        .texels()
        .expect("aligned copies keep the texel copy current");
    assert_eq!(
        texels.read_f32(&gpu).unwrap(),
        want,
        "texels equal the buffer"
    );

    // Two floats off the vec4 grid: the buffer moves, the texel copy is dropped from reads.
    gpu.record(|rec| {
        rec.copy(&src, 8, &dst, 0, 16);
        Ok(())
    })
    .unwrap();
    assert!(
        dst.texels().is_none(),
        "an unaligned copy marks the texel copy stale"
    );
    // Consumers then read the buffer, which holds the right values.
    let w = Tensor::from_f32(&gpu, &[4, d], &random(8, 4 * d)).unwrap();
    let mut host = want.clone();
    host[..4].copy_from_slice(&v[2..6]);
    let wv = w.read_f32(&gpu).unwrap();
    assert_close(
        "qmatmul after a stale texel copy",
        &product(&gpu, &dst, &w),
        &reference(&host, &wv, 2, 4, d),
        1e-5,
    );

    // A kernel that writes only the buffer (accumulating into it) marks the copy stale too.
    let acc = Tensor::activation_from_f32(&gpu, &[2, d], &vec![1.0; 2 * d]).unwrap();
    let (a, b) = (random(9, 2 * 3), random(10, 3 * d));
    let ta = Tensor::from_f32(&gpu, &[2, 3], &a).unwrap();
    let tb = Tensor::from_f32(&gpu, &[3, d], &b).unwrap();
    gpu.record(|rec| {
        matmul_product(rec, &ta, &tb, ProductOptions::default(), Some(&acc)).map(|_| ())
    })
    .unwrap();
    assert!(
        acc.texels().is_none(),
        "a buffer-only writer marks the texel copy stale"
    );
    let mut want = vec![1.0f64; 2 * d];
    for i in 0..2 {
        for j in 0..d {
            want[i * d + j] += (0..3)
                .map(|p| a[i * 3 + p] as f64 * b[p * d + j] as f64)
                .sum::<f64>();
        }
    }
    assert_close("accumulated", &acc.read_f32(&gpu).unwrap(), &want, 1e-5);

    // A host write does the same.
    src.write_f32(&gpu, 0, &[5.0; 4]).unwrap();
    assert!(
        src.texels().is_none(),
        "a host write marks the texel copy stale"
    );
}
