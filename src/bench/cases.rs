//! The benchmark case table: one entry per kernel and shape, each with its host baseline.
use super::{BenchCase, DeviceWork, HostWork};
use crate::gpu::kernels::gemv::gemv;
use crate::gpu::kernels::matmul::{matmul, MatmulOptions};
use crate::gpu::{Gpu, GpuResult, Tensor};
use crate::rng::SplitMix64;

fn data(seed: u64, n: usize) -> Vec<f32> {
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
    let bd = data(2, k * n);
    let b = if f16 {
        Tensor::from_f32_as_f16(gpu, &shape, &bd)?
    } else {
        Tensor::from_f32(gpu, &shape, &bd)?
    };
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

macro_rules! product_case {
    ($kernel:expr, $m:expr, $k:expr, $n:expr, $tb:expr, $f16:expr) => {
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
            device: |gpu| matmul_device(gpu, $m, $k, $n, $tb, $f16),
            baseline_name: "matrixmultiply-sgemm",
            baseline: || sgemm_work($m, $k, $n, $tb),
        }
    };
}

pub fn all_cases() -> Vec<BenchCase> {
    vec![
        product_case!("matmul", 1024, 1024, 1024, false, false),
        product_case!("matmul", 1024, 1024, 1024, true, false),
        product_case!("matmul", 1024, 1024, 1024, true, true),
        product_case!("matmul", 128, 576, 1536, true, false),
        product_case!("gemv", 1, 576, 1536, true, false),
        product_case!("gemv", 1, 576, 1536, true, true),
        product_case!("gemv", 1, 1536, 576, false, false),
    ]
}
