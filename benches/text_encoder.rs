//! `cargo bench --bench text_encoder`: phrases/s of the all-MiniLM-L6-v2 text encoder through
//! the engine on the chosen adapter (lavapipe here; WGPU_ADAPTER_NAME / WGPU_BACKEND pick
//! another), beside the same model run natively on the CPU in the same run: a plain-Rust f32
//! forward whose products are matrixmultiply's sgemm (threaded over the physical cores).
//! The two never overlap (the device is idle while the CPU runs). Both embed the same
//! tokenized phrases; their embeddings are compared before anything is timed.
//!
//! Weights: weights/fetch_minilm.sh (or NAVAGENT_MINILM_DIR=DIR). Batch sizes: 1, 8, 64, or
//! a comma list in TEXT_ENCODER_BATCHES.
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use navagent_gpu::gpu::{DeviceConfig, Gpu};
use navagent_gpu::model::bert::weights::f32_tensor;
use navagent_gpu::model::bert::{BertConfig, BertEncoder, BertTokenizer};
use navagent_gpu::model::loaders::safetensors::SafetensorsFiles;

/// Minimum timed span per measurement, and at least this many repeats.
const MIN_TIME: Duration = Duration::from_secs(2);
const MIN_REPEATS: usize = 3;

fn model_dir() -> PathBuf {
    let dir = std::env::var_os("NAVAGENT_MINILM_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("weights/cache/minilm"));
    if !dir.join("model.safetensors").is_file() {
        eprintln!(
            "all-MiniLM-L6-v2 not found in {}: run weights/fetch_minilm.sh first",
            dir.display()
        );
        std::process::exit(1);
    }
    dir
}

/// 64 landmark phrases of the kind NavAgent embeds: 32 short, 32 instruction-like.
fn phrases() -> Vec<String> {
    let colors = ["red", "green", "yellow", "blue"];
    let things = [
        "mailbox",
        "traffic light",
        "fire hydrant",
        "bus stop",
        "taxi",
        "awning",
        "parking meter",
        "street sign",
    ];
    let mut out = Vec::new();
    for c in colors {
        for t in things {
            out.push(format!("a {c} {t}"));
        }
    }
    for c in colors {
        for t in things {
            out.push(format!(
                "turn right and stop next to the {c} {t} on the far corner"
            ));
        }
    }
    out
}

/// Seconds per call of `f` (median over repeats after one warm-up call).
fn time_it(mut f: impl FnMut()) -> f64 {
    f();
    let mut samples = Vec::new();
    let start = Instant::now();
    while samples.len() < MIN_REPEATS || start.elapsed() < MIN_TIME {
        let t = Instant::now();
        f();
        samples.push(t.elapsed().as_secs_f64());
    }
    samples.sort_by(f64::total_cmp);
    samples[samples.len() / 2]
}

fn main() {
    // First, before any thread: the Vulkan loader reads the variable it sets.
    navagent_gpu::gpu::quiet_headless_vulkan_layers();
    let dir = model_dir();
    let gpu = Gpu::new(&DeviceConfig::default()).unwrap_or_else(|e| panic!("{e}"));
    let adapter = format!("{} ({:?})", gpu.info.name, gpu.info.backend);
    let encoder = BertEncoder::load(gpu, &dir).unwrap_or_else(|e| panic!("{e}"));
    let cpu = CpuBert::load(&dir);
    let phrases = phrases();
    let texts: Vec<&str> = phrases.iter().map(String::as_str).collect();
    let ids: Vec<Vec<u32>> = texts
        .iter()
        .map(|t| cpu.tokenizer.encode(t).unwrap())
        .collect();
    let tokens: usize = ids.iter().map(Vec::len).sum();

    // Agreement first: a fast wrong answer is no benchmark.
    let want = cpu.embed(&ids);
    let got = encoder.embed(&texts).unwrap();
    let worst = got
        .iter()
        .flatten()
        .zip(want.iter().flatten())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-4, "device and CPU embeddings differ by {worst}");

    println!(
        "text encoder: all-MiniLM-L6-v2, {} phrases, {tokens} tokens",
        texts.len()
    );
    println!("adapter: {adapter}; max |device - cpu| over embeddings {worst:.1e}");
    let batches: Vec<usize> = std::env::var("TEXT_ENCODER_BATCHES")
        .ok()
        .map(|v| {
            v.split(',')
                .map(|b| {
                    b.trim()
                        .parse()
                        .expect("TEXT_ENCODER_BATCHES: a comma list of sizes")
                })
                .collect()
        })
        .unwrap_or_else(|| vec![1, 8, 64]);
    for batch in batches {
        let device_s = time_it(|| {
            for chunk in texts.chunks(batch) {
                std::hint::black_box(encoder.embed(chunk).unwrap());
            }
        });
        let cpu_s = time_it(|| {
            for chunk in ids.chunks(batch) {
                std::hint::black_box(cpu.embed(chunk));
            }
        });
        let n = texts.len() as f64;
        println!(
            "batch {batch:>2}: device {:>8.1} phrases/s ({:>7.2} ms per batch) | cpu matrixmultiply-sgemm {:>8.1} phrases/s ({:>7.2} ms per batch) | ratio {:.3}",
            n / device_s,
            device_s * 1e3 * batch as f64 / n,
            n / cpu_s,
            cpu_s * 1e3 * batch as f64 / n,
            cpu_s / device_s,
        );
    }
}

// ------------------------------------------------------------------ native CPU forward
struct Linear {
    /// [out, in] as stored.
    w: Vec<f32>,
    b: Vec<f32>,
    out: usize,
    inp: usize,
}

struct Norm {
    w: Vec<f32>,
    b: Vec<f32>,
}

struct Layer {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    norm1: Norm,
    up: Linear,
    down: Linear,
    norm2: Norm,
}

struct CpuBert {
    config: BertConfig,
    tokenizer: BertTokenizer,
    word: Vec<f32>,
    pos: Vec<f32>,
    typ: Vec<f32>,
    norm: Norm,
    layers: Vec<Layer>,
}

impl Linear {
    /// y[rows, out] = x[rows, in] · Wᵀ + b.
    fn forward(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let mut y: Vec<f32> = (0..rows).flat_map(|_| self.b.iter().copied()).collect();
        // W is [out, in] row-major, so Wᵀ [in, out] has row stride 1 and column stride in.
        unsafe {
            matrixmultiply::sgemm(
                rows,
                self.inp,
                self.out,
                1.0,
                x.as_ptr(),
                self.inp as isize,
                1,
                self.w.as_ptr(),
                1,
                self.inp as isize,
                1.0,
                y.as_mut_ptr(),
                self.out as isize,
                1,
            );
        }
        y
    }
}

impl Norm {
    fn apply(&self, x: &mut [f32], eps: f32) {
        let d = self.w.len();
        for row in x.chunks_mut(d) {
            let mean = row.iter().sum::<f32>() / d as f32;
            let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / d as f32;
            let inv = 1.0 / (var + eps).sqrt();
            for ((v, w), b) in row.iter_mut().zip(&self.w).zip(&self.b) {
                *v = (*v - mean) * inv * w + b;
            }
        }
    }
}

/// erf to 1.5e-7 (Abramowitz & Stegun 7.1.26), the accuracy of the shader's GELU.
fn erf(x: f32) -> f32 {
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let y = 1.0
        - (((((1.061_405_4 * t - 1.453_152_1) * t) + 1.421_413_7) * t - 0.284_496_74) * t
            + 0.254_829_6)
            * t
            * (-x * x).exp();
    y.copysign(x)
}

impl CpuBert {
    fn load(dir: &Path) -> CpuBert {
        let config = BertConfig::from_file(&dir.join("config.json")).unwrap();
        let tokenizer = BertTokenizer::from_file(&dir.join("tokenizer.json")).unwrap();
        let file = SafetensorsFiles::open(dir.join("model.safetensors")).unwrap();
        let (h, i) = (config.hidden_size, config.intermediate_size);
        let get = |n: &str, s: &[usize]| f32_tensor(&file, n, s).unwrap();
        let linear = |n: &str, out: usize, inp: usize| Linear {
            w: get(&format!("{n}.weight"), &[out, inp]),
            b: get(&format!("{n}.bias"), &[out]),
            out,
            inp,
        };
        let norm = |n: &str| Norm {
            w: get(&format!("{n}.weight"), &[h]),
            b: get(&format!("{n}.bias"), &[h]),
        };
        let layers = (0..config.num_hidden_layers)
            .map(|l| {
                let p = format!("encoder.layer.{l}");
                Layer {
                    q: linear(&format!("{p}.attention.self.query"), h, h),
                    k: linear(&format!("{p}.attention.self.key"), h, h),
                    v: linear(&format!("{p}.attention.self.value"), h, h),
                    o: linear(&format!("{p}.attention.output.dense"), h, h),
                    norm1: norm(&format!("{p}.attention.output.LayerNorm")),
                    up: linear(&format!("{p}.intermediate.dense"), i, h),
                    down: linear(&format!("{p}.output.dense"), h, i),
                    norm2: norm(&format!("{p}.output.LayerNorm")),
                }
            })
            .collect();
        CpuBert {
            word: get("embeddings.word_embeddings.weight", &[config.vocab_size, h]),
            pos: get(
                "embeddings.position_embeddings.weight",
                &[config.max_position_embeddings, h],
            ),
            typ: get(
                "embeddings.token_type_embeddings.weight",
                &[config.type_vocab_size, h],
            ),
            norm: norm("embeddings.LayerNorm"),
            layers,
            config,
            tokenizer,
        }
    }

    /// Sequences packed back to back (no padding): products over all tokens at once,
    /// attention per sequence.
    fn embed(&self, ids: &[Vec<u32>]) -> Vec<Vec<f32>> {
        let h = self.config.hidden_size;
        let heads = self.config.num_attention_heads;
        let hd = h / heads;
        let eps = self.config.layer_norm_eps as f32;
        let rows: usize = ids.iter().map(Vec::len).sum();
        let mut x = Vec::with_capacity(rows * h);
        for seq in ids {
            for (p, &id) in seq.iter().enumerate() {
                let (w, ps) = (id as usize * h, p * h);
                x.extend((0..h).map(|d| self.word[w + d] + self.pos[ps + d] + self.typ[d]));
            }
        }
        self.norm.apply(&mut x, eps);
        let scale = 1.0 / (hd as f32).sqrt();
        for layer in &self.layers {
            let (q, k, v) = (
                layer.q.forward(&x, rows),
                layer.k.forward(&x, rows),
                layer.v.forward(&x, rows),
            );
            let mut ctx = vec![0.0f32; rows * h];
            let mut start = 0;
            for seq in ids {
                let n = seq.len();
                let mut scores = vec![0.0f32; n];
                for head in 0..heads {
                    let off = head * hd;
                    for i in start..start + n {
                        let qi = &q[i * h + off..i * h + off + hd];
                        let mut max = f32::NEG_INFINITY;
                        for (j, s) in scores.iter_mut().enumerate() {
                            let kj = &k[(start + j) * h + off..(start + j) * h + off + hd];
                            *s = qi.iter().zip(kj).map(|(a, b)| a * b).sum::<f32>() * scale;
                            max = max.max(*s);
                        }
                        let mut z = 0.0;
                        for s in scores.iter_mut() {
                            *s = (*s - max).exp();
                            z += *s;
                        }
                        let out = &mut ctx[i * h + off..i * h + off + hd];
                        for (j, s) in scores.iter().enumerate() {
                            let vj = &v[(start + j) * h + off..(start + j) * h + off + hd];
                            for (o, vv) in out.iter_mut().zip(vj) {
                                *o += s / z * vv;
                            }
                        }
                    }
                }
                start += n;
            }
            let mut a = layer.o.forward(&ctx, rows);
            a.iter_mut().zip(&x).for_each(|(a, x)| *a += x);
            layer.norm1.apply(&mut a, eps);
            let mut up = layer.up.forward(&a, rows);
            for u in up.iter_mut() {
                *u = 0.5 * *u * (1.0 + erf(*u * std::f32::consts::FRAC_1_SQRT_2));
            }
            let mut down = layer.down.forward(&up, rows);
            down.iter_mut().zip(&a).for_each(|(d, a)| *d += a);
            layer.norm2.apply(&mut down, eps);
            x = down;
        }
        let mut out = Vec::with_capacity(ids.len());
        let mut start = 0;
        for seq in ids {
            let n = seq.len();
            let mut mean = vec![0.0f32; h];
            for r in start..start + n {
                mean.iter_mut()
                    .zip(&x[r * h..(r + 1) * h])
                    .for_each(|(m, v)| *m += v);
            }
            let norm = mean.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
            out.push(mean.iter().map(|v| v / norm).collect());
            start += n;
        }
        out
    }
}
