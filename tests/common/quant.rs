//! ggml block formats written out on the host, independently of src/, and the checks the
//! quantized-product tests share: random blocks with their f64 values, the f64 product, and
//! a tensor's texel copy against its buffer.
use navagent_gpu::gpu::{DType, Tensor};
use navagent_gpu::rng::SplitMix64;

/// Random ggml blocks of `ty` for an [n, k] weight, and their values in f64.
pub fn random_blocks(ty: DType, n: usize, k: usize, seed: u64) -> (Vec<u8>, Vec<f64>) {
    let mut rng = SplitMix64::new(seed);
    let mut bytes = Vec::new();
    let mut vals = Vec::new();
    for _ in 0..n * k / 32 {
        let d = half::f16::from_f32(rng.uniform(0.001, 0.05) as f32);
        bytes.extend(d.to_le_bytes());
        let df = d.to_f64();
        match ty {
            DType::Q8_0 => {
                let qs: Vec<i8> = (0..32)
                    .map(|_| (rng.below(256) as i32 - 128) as i8)
                    .collect();
                bytes.extend(qs.iter().map(|&q| q as u8));
                vals.extend(qs.iter().map(|&q| q as f64 * df));
            }
            DType::Q4_0 | DType::Q4_1 => {
                let m = half::f16::from_f32(rng.uniform(-0.2, 0.2) as f32);
                if ty == DType::Q4_1 {
                    bytes.extend(m.to_le_bytes());
                }
                let nib: Vec<u8> = (0..32).map(|_| rng.below(16) as u8).collect();
                for j in 0..16 {
                    bytes.push(nib[j] | (nib[j + 16] << 4));
                }
                vals.extend(nib.iter().map(|&q| match ty {
                    DType::Q4_0 => (q as f64 - 8.0) * df,
                    _ => q as f64 * df + m.to_f64(),
                }));
            }
            _ => unreachable!(),
        }
    }
    (bytes, vals)
}

/// The f64 product x·wᵀ of x [m, k] and the dequantized weight w [n, k].
pub fn reference(x: &[f32], w: &[f64], m: usize, n: usize, k: usize) -> Vec<f64> {
    let mut y = vec![0.0; m * n];
    for r in 0..m {
        for c in 0..n {
            y[r * n + c] = (0..k).map(|i| x[r * k + i] as f64 * w[c * k + i]).sum();
        }
    }
    y
}

/// A tensor's texel copy (where the device keeps one) holds exactly its buffer's values.
pub fn assert_texels_match(what: &str, t: &Tensor, gpu: &navagent_gpu::gpu::Gpu, want: bool) {
    assert_eq!(t.texels().is_some(), want, "{what}: texel copy present");
    if let Some(texels) = t.texels() {
        assert_eq!(
            texels.read_f32(gpu).unwrap(),
            t.read_f32(gpu).unwrap(),
            "{what}: texel copy differs from the buffer"
        );
    }
}
