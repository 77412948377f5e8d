//! `cargo bench --bench image_encoder`: EfficientNet-Lite0 images/s through the engine's
//! kernels on the chosen adapter (lavapipe here) beside a native CPU implementation of the same
//! folded network (matrixmultiply's threaded sgemm for the 1x1 convs and the classifier, direct
//! loops split over the cores for the stem and depthwise convs), in the same run, on the same
//! seeded inputs. Needs weights/fetch_efficientnet.sh. Also prints how far the two disagree.
use std::time::Instant;

use navagent_gpu::gpu::{DeviceConfig, Gpu};
use navagent_gpu::model::efficientnet::{
    EfficientNetLite0, FoldedWeights, HostConv, INPUT_SIZE, NUM_CLASSES,
};
use navagent_gpu::model::loaders::torch_pth::TorchCheckpoint;
use navagent_gpu::rng::SplitMix64;

const BATCHES: [usize; 2] = [1, 4];
const ITERS: usize = 3;

fn relu6(x: f32) -> f32 {
    x.clamp(0.0, 6.0)
}

fn threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// y[p, o] = act(sum_i x[p, i] w[i, o] + b[o]) over the pixels p: one sgemm.
fn pointwise(x: &[f32], pixels: usize, c: &HostConv, act: bool) -> Vec<f32> {
    let (cin, cout) = (c.shape[0], c.shape[1]);
    let mut y = vec![0.0f32; pixels * cout];
    for row in y.chunks_mut(cout) {
        row.copy_from_slice(&c.bias);
    }
    unsafe {
        matrixmultiply::sgemm(
            pixels,
            cin,
            cout,
            1.0,
            x.as_ptr(),
            cin as isize,
            1,
            c.weight.as_ptr(),
            cout as isize,
            1,
            1.0,
            y.as_mut_ptr(),
            cout as isize,
            1,
        );
    }
    if act {
        y.iter_mut().for_each(|v| *v = relu6(*v));
    }
    y
}

/// SAME-padded conv over NHWC with ReLU6; `depthwise` weights [k, k, c], else HWIO.
fn conv(
    x: &[f32],
    (h, w, cin): (usize, usize, usize),
    c: &HostConv,
    stride: usize,
    depthwise: bool,
) -> (Vec<f32>, usize, usize) {
    let k = c.shape[0];
    let cout = if depthwise { cin } else { c.shape[3] };
    let (oh, ow) = (h.div_ceil(stride), w.div_ceil(stride));
    let pad = |n: usize, o: usize| ((o - 1) * stride + k).saturating_sub(n) / 2;
    let (pt, pl) = (pad(h, oh), pad(w, ow));
    let mut y = vec![0.0f32; oh * ow * cout];
    let rows_per = oh.div_ceil(threads());
    std::thread::scope(|s| {
        for (t, chunk) in y.chunks_mut(rows_per * ow * cout).enumerate() {
            s.spawn(move || {
                for (r, out_row) in chunk.chunks_mut(ow * cout).enumerate() {
                    let oy = t * rows_per + r;
                    for ox in 0..ow {
                        let acc = &mut out_row[ox * cout..(ox + 1) * cout];
                        acc.copy_from_slice(&c.bias);
                        for ky in 0..k {
                            let iy = (oy * stride + ky) as isize - pt as isize;
                            if iy < 0 || iy >= h as isize {
                                continue;
                            }
                            for kx in 0..k {
                                let ix = (ox * stride + kx) as isize - pl as isize;
                                if ix < 0 || ix >= w as isize {
                                    continue;
                                }
                                let xb = (iy as usize * w + ix as usize) * cin;
                                let px = &x[xb..xb + cin];
                                if depthwise {
                                    let wt = &c.weight[(ky * k + kx) * cin..][..cin];
                                    for ((a, &xv), &wv) in acc.iter_mut().zip(px).zip(wt) {
                                        *a += xv * wv;
                                    }
                                } else {
                                    for (ci, &xv) in px.iter().enumerate() {
                                        let wt =
                                            &c.weight[((ky * k + kx) * cin + ci) * cout..][..cout];
                                        for (a, &wv) in acc.iter_mut().zip(wt) {
                                            *a += xv * wv;
                                        }
                                    }
                                }
                            }
                        }
                        acc.iter_mut().for_each(|v| *v = relu6(*v));
                    }
                }
            });
        }
    });
    (y, oh, ow)
}

/// Logits of one [224, 224, 3] image on the CPU.
fn cpu_forward(wts: &FoldedWeights, img: &[f32]) -> Vec<f32> {
    let (mut x, mut h, mut w) = conv(img, (INPUT_SIZE, INPUT_SIZE, 3), &wts.stem, 2, false);
    for b in &wts.blocks {
        let mut y = match &b.expand {
            Some(e) => pointwise(&x, h * w, e, true),
            None => x.clone(),
        };
        let mid = b.depthwise.shape[2];
        let (d, oh, ow) = conv(&y, (h, w, mid), &b.depthwise, b.stride, true);
        y = pointwise(&d, oh * ow, &b.project, false);
        if b.residual {
            y.iter_mut().zip(&x).for_each(|(a, &r)| *a += r);
        }
        (x, h, w) = (y, oh, ow);
    }
    let fmap = pointwise(&x, h * w, &wts.head, true);
    let cells = h * w;
    let ch = wts.head.shape[1];
    let pooled: Vec<f32> = (0..ch)
        .map(|j| (0..cells).map(|p| fmap[p * ch + j]).sum::<f32>() / cells as f32)
        .collect();
    pointwise(&pooled, 1, &wts.fc, false)
}

fn main() {
    // First, before any thread: the Vulkan loader reads the variable it sets.
    navagent_gpu::gpu::quiet_headless_vulkan_layers();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("weights/cache/efficientnet/efficientnet-lite0-57934424.pth");
    let ckpt = TorchCheckpoint::open(&path)
        .unwrap_or_else(|e| panic!("{e}\nrun weights/fetch_efficientnet.sh first"));
    let wts = FoldedWeights::from_checkpoint(&ckpt).unwrap_or_else(|e| panic!("{e}"));
    let gpu = Gpu::new(&DeviceConfig::default()).unwrap_or_else(|e| panic!("{e}"));
    let model = EfficientNetLite0::from_folded(&gpu, &wts).unwrap();
    println!(
        "adapter: {} ({:?}); CPU baseline: {} threads (matrixmultiply sgemm + direct convs)",
        gpu.info.name,
        gpu.info.backend,
        threads()
    );
    let mut rng = SplitMix64::new(7);
    for batch in BATCHES {
        let images: Vec<Vec<f32>> = (0..batch)
            .map(|_| rng.vec_f32(INPUT_SIZE * INPUT_SIZE * 3))
            .collect();
        let x = model.upload(&images).unwrap();
        let run_gpu = || {
            let logits = gpu
                .record(|rec| Ok(model.forward(rec, &x)?.logits))
                .unwrap();
            logits.read_f32(&gpu).unwrap()
        };
        let gpu_logits = run_gpu(); // warm-up: compiles the pipelines
        let t = Instant::now();
        for _ in 0..ITERS {
            run_gpu();
        }
        let gpu_s = t.elapsed().as_secs_f64() / ITERS as f64;
        let cpu_logits: Vec<f32> = cpu_forward(&wts, &images[0]);
        let t = Instant::now();
        for _ in 0..ITERS {
            for img in &images {
                cpu_forward(&wts, img);
            }
        }
        let cpu_s = t.elapsed().as_secs_f64() / ITERS as f64;
        let diff = gpu_logits[..NUM_CLASSES]
            .iter()
            .zip(&cpu_logits)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        println!(
            "efficientnet-lite0 224x224 batch {batch}: device {:.2} images/s ({:.1} ms/batch) | \
             cpu {:.2} images/s ({:.1} ms/batch) | device/cpu {:.2}x | max |logit diff| {diff:.1e}",
            batch as f64 / gpu_s,
            gpu_s * 1e3,
            batch as f64 / cpu_s,
            cpu_s * 1e3,
            cpu_s / gpu_s,
        );
    }
}
