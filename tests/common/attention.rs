//! The attention tests' f64 reference (the launcher's layouts: q [batch, q_len, heads, d],
//! k and v [batch, kv_cap, kv_heads, d]) and their shape.

#[derive(Clone, Copy, Debug)]
pub struct Shape {
    pub batch: usize,
    pub q_len: usize,
    pub n_heads: usize,
    pub n_kv_heads: usize,
    pub head_dim: usize,
    pub kv_cap: usize,
}

impl Shape {
    pub fn q_shape(&self) -> [usize; 4] {
        [self.batch, self.q_len, self.n_heads, self.head_dim]
    }
    pub fn kv_shape(&self) -> [usize; 4] {
        [self.batch, self.kv_cap, self.n_kv_heads, self.head_dim]
    }
}

/// (out, lse) in f64 with the layouts of the launcher; `seq` = (kv_len, q_offset) per sequence.
pub fn attention_f64(
    s: &Shape,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    seq: &[(usize, usize)],
    causal: bool,
    scale: f64,
) -> (Vec<f64>, Vec<f64>) {
    let d = s.head_dim;
    let group = s.n_heads / s.n_kv_heads;
    let mut out = vec![0.0; s.batch * s.q_len * s.n_heads * d];
    let mut lse = vec![f64::NEG_INFINITY; s.batch * s.q_len * s.n_heads];
    for (b, &(kv_len, q_off)) in seq.iter().enumerate().take(s.batch) {
        for i in 0..s.q_len {
            let n = if causal {
                kv_len.min(q_off + i + 1)
            } else {
                kv_len
            };
            for h in 0..s.n_heads {
                let row = (b * s.q_len + i) * s.n_heads + h;
                let qr = &q[row * d..(row + 1) * d];
                let kvh = h / group;
                let kv_row = |j: usize| ((b * s.kv_cap + j) * s.n_kv_heads + kvh) * d;
                let scores: Vec<f64> = (0..n)
                    .map(|j| {
                        let kr = &k[kv_row(j)..kv_row(j) + d];
                        scale
                            * qr.iter()
                                .zip(kr)
                                .map(|(&a, &b)| a as f64 * b as f64)
                                .sum::<f64>()
                    })
                    .collect();
                if n == 0 {
                    continue;
                }
                let m = scores.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = scores.iter().map(|s| (s - m).exp()).sum();
                lse[row] = m + z.ln();
                for (j, sc) in scores.iter().enumerate() {
                    let p = (sc - m).exp() / z;
                    for t in 0..d {
                        out[row * d + t] += p * v[kv_row(j) + t] as f64;
                    }
                }
            }
        }
    }
    (out, lse)
}

pub fn shape(
    batch: usize,
    q_len: usize,
    n_heads: usize,
    n_kv_heads: usize,
    head_dim: usize,
    kv_cap: usize,
) -> Shape {
    Shape {
        batch,
        q_len,
        n_heads,
        n_kv_heads,
        head_dim,
        kv_cap,
    }
}
