// y = x · Wᵀ (+ residual) with W [n, k] stored in 32-element blocks along k and dequantized
// inside the kernel: Q8_0, Q4_0, Q4_1 (the device layout of gpu::DType: a quant plane of
// QV vec4<u32> per block, then one scale word per block), or plain f32 / f16 rows read the
// same way. Strict f32: weights are expanded to f32 and every product and sum is f32; the
// activations x are never quantized (llama.cpp's 8-bit activations move logits by 0.2-0.5).
//
// One invocation owns COLS = 4 consecutive rows of W (output columns) and ROWS rows of x. Per
// block it issues COLS·(QV + 1) weight loads and ROWS·8 vec4 loads of x, all 16-byte wide:
// on lavapipe the cost follows load instructions, so a block is read once per invocation and
// reused for all ROWS rows of x (a batch of 8 decode rows costs little more than one).
//   qmatmul       – out[r, c] = Σ_k x[r, k] W[c, k] (+ residual[r, c])
//   with swiglu   – W's rows are interleaved (gate_i, up_i) = (2i, 2i+1) and
//                   out[r, i] = silu(gate) · up: the MLP's gate, up and SwiGLU in one dispatch.
// has_residual: 0 none; 1 residual [m, out] added to the output; 2 (swiglu only) addend
// [m, n] added to gate and up before the SwiGLU (an unmerged LoRA update of gate/up).
struct Params {
    m: u32, n: u32, k: u32, nb: u32,
    scale_base: u32, has_residual: u32, swiglu: u32, _pad: u32,
}

const COLS: u32 = 4u;
const ROWS: u32 = {{ROWS}}u;
const QV: u32 = {{QV}}u;

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> w: array<vec4<u32>>;
@group(0) @binding(3) var<storage, read> residual: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

fn scale_word(b: u32) -> u32 {
    let i = p.scale_base + b;
    return w[i >> 2u][i & 3u];
}

// Byte j of a word holds element j (low nibble) and element j + 16 (high nibble) of a block.
fn nib_lo(q: u32) -> vec4<f32> {
    return vec4<f32>((vec4<u32>(q) >> vec4<u32>(0u, 8u, 16u, 24u)) & vec4<u32>(15u));
}
fn nib_hi(q: u32) -> vec4<f32> {
    return vec4<f32>((vec4<u32>(q) >> vec4<u32>(4u, 12u, 20u, 28u)) & vec4<u32>(15u));
}
fn i8x4(q: u32) -> vec4<f32> {
    return vec4<f32>(bitcast<vec4<i32>>(vec4<u32>(q) << vec4<u32>(24u, 16u, 8u, 0u)) >> vec4<u32>(24u));
}

// Dot of one weight block (quants q, scale word s) with 32 values of x (xs, their sum xsum).
fn block_dot(q: array<vec4<u32>, QV>, s: u32, xs: array<vec4<f32>, 8>, xsum: f32) -> f32 {
    var qq = q;
    var xv = xs;
    {{BLOCK_DOT}}
}

@compute @workgroup_size(64, 1, 1)
fn qmatmul(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let c0 = (wid.x * 64u + lid.x) * COLS;
    let r0 = wid.y * ROWS;
    if (c0 >= p.n) {
        return;
    }
    let k4 = p.k / 4u;
    var wrow: array<u32, COLS>;
    for (var c = 0u; c < COLS; c = c + 1u) {
        wrow[c] = min(c0 + c, p.n - 1u) * p.nb;
    }
    var xrow: array<u32, ROWS>;
    for (var r = 0u; r < ROWS; r = r + 1u) {
        xrow[r] = min(r0 + r, p.m - 1u) * k4;
    }
    var acc: array<vec4<f32>, ROWS>;
    for (var j = 0u; j < p.nb; j = j + 1u) {
        var q: array<array<vec4<u32>, QV>, COLS>;
        var s: array<u32, COLS>;
        for (var c = 0u; c < COLS; c = c + 1u) {
            let b = wrow[c] + j;
            for (var t = 0u; t < QV; t = t + 1u) {
                q[c][t] = w[b * QV + t];
            }
            s[c] = {{SCALE_LOAD}};
        }
        for (var r = 0u; r < ROWS; r = r + 1u) {
            var xs: array<vec4<f32>, 8>;
            var xsum4 = vec4<f32>(0.0);
            for (var t = 0u; t < 8u; t = t + 1u) {
                xs[t] = x[xrow[r] + j * 8u + t];
                xsum4 = xsum4 + xs[t];
            }
            let xsum = dot(xsum4, vec4<f32>(1.0));
            var part = vec4<f32>(0.0);
            for (var c = 0u; c < COLS; c = c + 1u) {
                part[c] = block_dot(q[c], s[c], xs, xsum);
            }
            acc[r] = acc[r] + part;
        }
    }
    for (var r = 0u; r < ROWS; r = r + 1u) {
        let row = r0 + r;
        if (row >= p.m) {
            break;
        }
        if (p.swiglu == 0u) {
            for (var c = 0u; c < COLS; c = c + 1u) {
                let col = c0 + c;
                if (col < p.n) {
                    var v = acc[r][c];
                    if (p.has_residual != 0u) {
                        v = v + residual[row * p.n + col];
                    }
                    y[row * p.n + col] = v;
                }
            }
        } else {
            let half_n = p.n / 2u;
            for (var c = 0u; c < COLS; c = c + 2u) {
                let col = c0 + c;
                if (col + 1u < p.n) {
                    var g = acc[r][c];
                    var u = acc[r][c + 1u];
                    if (p.has_residual == 2u) {
                        g = g + residual[row * p.n + col];
                        u = u + residual[row * p.n + col + 1u];
                    }
                    var v = g / (1.0 + exp(-g)) * u;
                    if (p.has_residual == 1u) {
                        v = v + residual[row * half_n + col / 2u];
                    }
                    y[row * half_n + col / 2u] = v;
                }
            }
        }
    }
}
