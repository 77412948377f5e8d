// y = x · Wᵀ (+ residual) with W [n, k] stored in 32-element blocks along k and dequantized
// inside the kernel: Q8_0, Q4_0, Q4_1 (the device layout of gpu::DType: a quant plane of
// QV vec4<u32> per block, rows in tiles of 64 with the tile's blocks j side by side (the
// launcher's b{c} = wrow{c} + j · tile_width), then a block-major plane of one scale word per
// block, read four rows
// at a time with one vec4 load when n % 4 == 0), or plain f32 / f16 rows read the
// same way (QV = 8 / 4). Strict f32: weights are expanded to f32 and every product and sum is
// f32; the activations x are never quantized (llama.cpp's 8-bit activations move logits by
// 0.2-0.5).
//
// W's vec4 words are read through wload(i): from its storage buffer, or on CPU
// adapters from the weight's rgba32uint texture copy (gpu::weight_texture), which lavapipe
// fetches with one vector gather instead of a loop over the lanes. x is read through xload(i)
// the same way: on CPU adapters from a texture copy made just before the dispatch.
//
// One invocation owns COLS (8, or 4 for 8 rows of x and for narrow one-row products; see the
// launcher) consecutive rows of W (output columns)
// and ROWS rows of x. Per block it issues COLS·(QV + 1) weight loads and ROWS·8 vec4 loads of
// x, all 16 bytes wide; on
// lavapipe the cost follows load instructions, so a block is read once per invocation and
// reused for all ROWS rows of x (a batch of 8 decode rows costs little more than one). The
// launcher unrolls the block loop body (BLOCK_BODY: no private arrays, which lavapipe
// would keep in memory).
//
// Options folded in to save dispatches:
//   fuse_norm   – x is RMS-normalised on the fly: y = rsqrt(mean(x²) + eps) · (x ⊙ g) · Wᵀ,
//                 Σx² is gathered from the same loads (every invocation reads whole rows);
//   swiglu      – W's rows are interleaved (gate_i, up_i) = (2i, 2i+1) and
//                 out[r, i] = silu(gate) · up (the MLP's gate, up and SwiGLU in one dispatch);
//   has_residual: 0 none; 1 residual [m, out] added to the output; 2 (swiglu only) addend
//                 [m, n] added to gate and up before the SwiGLU (an unmerged LoRA update);
//   has_bias, act – (not with swiglu) y = act(x · Wᵀ + bias) (+ residual), the epilogue of
//                 gpu::kernels::matmul, which sends Linear-layer products here;
//   finish_rope   – (shaders/qmatmul_rope.wgsl, pasted in) the LLaMA attention glue as the
//                 epilogue of the fused QKV projection: RoPE on q into y, RoPE on k and v
//                 into the KV cache, one dispatch fewer per layer than qkv_rope_scatter.
struct Params {
    m: u32, n: u32, k: u32, nb: u32,
    scale_base: u32, has_residual: u32, swiglu: u32, fuse_norm: u32,
    eps: f32, has_bias: u32, act: u32, _pad2: u32,
    // finish_rope only: heads, KV heads, head dim, cache rows per sequence, log2(theta).
    rope_heads: u32, rope_kv: u32, rope_dim: u32, rope_max_len: u32,
    rope_log2_theta: f32, _pad3: u32, _pad4: u32, _pad5: u32,
}

const COLS: u32 = {{COLS}}u;
const ROWS: u32 = {{ROWS}}u;
const WG: u32 = 16u;
// The output has a texel copy that `ystore(i, v)` writes (see gpu::texel_tensor).
const Y_TEXELS: bool = {{Y_TEXELS}};

@group(0) @binding(0) var<uniform> p: Params;
{{X_DECL}}
{{W_DECL}}
// The residual (or pre-SwiGLU addend): `residual_at(i)`, element i, and `residual4(row, c0)`,
// columns c0..c0+3 of row `row` (0 past n), from its buffer or its texel copy.
{{RESIDUAL_DECL}}
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
// The fused RMSNorm's weights, vec4 i: `norm_load(i)` (buffer or weight texture).
{{NORM_DECL}}
@group(0) @binding(6) var<storage, read> bias: array<f32>;
{{Y_TEXELS_DECL}}

{{ACTIVATIONS}}

// The scale plane is block-major: scale_word(j * n + row) is block j of W's row `row`.
fn scale_word(b: u32) -> u32 {
    let i = p.scale_base + b;
    return wload(i >> 2u)[i & 3u];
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

// Dot of one weight block (quant words q*, scale word s) with 32 values of x (x0..x7, their
// sum xsum, which Q4_0/Q4_1 need for the offset term).
fn block_dot({{BLOCK_DOT_PARAMS}}, s: u32, x0: vec4<f32>, x1: vec4<f32>, x2: vec4<f32>, x3: vec4<f32>,
             x4: vec4<f32>, x5: vec4<f32>, x6: vec4<f32>, x7: vec4<f32>, xsum: f32) -> f32 {
    {{BLOCK_DOT}}
}

// 4 accumulated outputs with the fused RMSNorm's scale applied (ss = Σx² of the row).
fn norm_scaled(acc: vec4<f32>, ss: f32) -> vec4<f32> {
    if (p.fuse_norm != 0u) {
        return acc * inverseSqrt(ss / f32(p.k) + p.eps);
    }
    return acc;
}

// Outputs of columns c0..c0+3 of row `row` without swiglu: norm scale, bias, activation,
// residual (columns past n come out 0).
fn epilogue4(row: u32, c0: u32, acc_in: vec4<f32>, ss: f32) -> vec4<f32> {
    let acc = norm_scaled(acc_in, ss);
    var o = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c = c + 1u) {
        let col = c0 + c;
        if (col < p.n) {
            var v = acc[c];
            if (p.has_bias != 0u) {
                v = v + bias[col];
            }
            o[c] = activate(v, p.act);
        }
    }
    if (p.has_residual == 1u) {
        o = o + residual4(row, c0);
    }
    return o;
}

// With swiglu: outputs c0 / 2 and c0 / 2 + 1 of row `row` from the interleaved (gate, up)
// columns c0..c0+3.
fn swiglu2(row: u32, c0: u32, acc_in: vec4<f32>, ss: f32) -> vec2<f32> {
    let acc = norm_scaled(acc_in, ss);
    let half_n = p.n / 2u;
    var o = vec2<f32>(0.0);
    for (var c = 0u; c < 4u; c = c + 2u) {
        let col = c0 + c;
        if (col + 1u < p.n) {
            var g = acc[c];
            var u = acc[c + 1u];
            if (p.has_residual == 2u) {
                g = g + residual_at(row * p.n + col);
                u = u + residual_at(row * p.n + col + 1u);
            }
            var v = g / (1.0 + exp(-g)) * u;
            if (p.has_residual == 1u) {
                v = v + residual_at(row * half_n + col / 2u);
            }
            o[c / 2u] = v;
        }
    }
    return o;
}

// Write the outputs of columns c0..c0+3 of row `row` (nothing past m or n), and without
// swiglu their texel when the output has a texel copy (Y_TEXELS: n is then a multiple of 4).
fn finish(row: u32, c0: u32, acc: vec4<f32>, ss: f32) {
    if (row >= p.m) {
        return;
    }
    if (p.swiglu == 0u) {
        let o = epilogue4(row, c0, acc, ss);
        for (var c = 0u; c < 4u; c = c + 1u) {
            if (c0 + c < p.n) {
                y[row * p.n + c0 + c] = o[c];
            }
        }
        if (Y_TEXELS && c0 < p.n) {
            ystore((row * p.n + c0) / 4u, o);
        }
    } else {
        let o = swiglu2(row, c0, acc, ss);
        let half_n = p.n / 2u;
        for (var c = 0u; c < 2u; c = c + 1u) {
            if (c0 + 2u * c + 1u < p.n) {
                y[row * half_n + c0 / 2u + c] = o[c];
            }
        }
    }
}

// swiglu with a texel copy of the output: the two vec4s of interleaved columns c0..c0+7
// (COLS = 8) give outputs c0 / 2 .. c0 / 2 + 3, one texel (n / 2 is a multiple of 4).
fn finish_swiglu_texel(row: u32, c0: u32, acc0: vec4<f32>, acc1: vec4<f32>, ss: f32) {
    if (row >= p.m || c0 >= p.n) {
        return;
    }
    let o = vec4<f32>(swiglu2(row, c0, acc0, ss), swiglu2(row, c0 + 4u, acc1, ss));
    let i = row * (p.n / 2u) + c0 / 2u;
    for (var c = 0u; c < 4u; c = c + 1u) {
        y[i + c] = o[c];
    }
    ystore(i / 4u, o);
}

{{ROPE_ANGLE}}

{{ROPE_FINISH}}

@compute @workgroup_size(WG, 1, 1)
fn qmatmul(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>{{EXTRA_BUILTINS}}) {
    let c0 = (wid.x * WG + lid.x) * COLS;
    let r0 = wid.y * ROWS;
    {{EARLY_EXIT}}
    let k4 = p.k / 4u;
    {{SETUP}}
    for (var j = 0u; j < p.nb; j = j + 1u) {
        {{BLOCK_BODY}}
    }
    {{FINISH}}
}
