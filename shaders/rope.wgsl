// Rotary position embedding on x [tokens, heads, head_dim] with one u32 position per token.
// Pair i < rotary_dim / 2 is rotated by the angle pos * theta^(-2i / rotary_dim):
//   interleaved (GGUF llama): dims (2i, 2i + 1)
//   half-split  (HF):         dims (i, i + rotary_dim / 2)
//   y_a = x_a cos - x_b sin,  y_b = x_b cos + x_a sin
// Dims from rotary_dim on are copied; in both layouts pair i >= rotary_dim / 2 is (2i, 2i + 1).
// One invocation per (token, head, pair).
//   rope           – the rotation.
//   rope_backward  – dx from dy: a rotation's transpose is the rotation by -angle.
struct Params {
    total_pairs: u32, heads: u32, head_dim: u32, rotary_dim: u32,
    half_split: u32, log2_theta: f32, _pad0: u32, _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> pos: array<u32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

{{ROPE_ANGLE}}

// Rotates pair `id` by sign * angle (sign 1: forward, -1: backward).
fn rotate_pair(id: u32, sign: f32) {
    let pairs = p.head_dim / 2u;
    let i = id % pairs;
    let token_head = id / pairs;
    let token = token_head / p.heads;
    let base = token_head * p.head_dim;
    let half_rot = p.rotary_dim / 2u;
    if (i >= half_rot) {
        y[base + 2u * i] = x[base + 2u * i];
        y[base + 2u * i + 1u] = x[base + 2u * i + 1u];
        return;
    }
    var a = base + 2u * i;
    var b = a + 1u;
    if (p.half_split != 0u) {
        a = base + i;
        b = a + half_rot;
    }
    let inv_freq = exp2(-f32(2u * i) / f32(p.rotary_dim) * p.log2_theta);
    let angle = reduce_angle(f32(pos[token]) * inv_freq);
    let c = cos(angle);
    // sin is odd, so the sign goes on s: the angle itself is reduced exactly as forward's.
    let s = sign * sin(angle);
    let xa = x[a];
    let xb = x[b];
    y[a] = xa * c - xb * s;
    y[b] = xb * c + xa * s;
}

@compute @workgroup_size(64, 1, 1)
fn rope(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = (wid.x + wid.y * nwg.x) * 64u + lid.x;
    if (id < p.total_pairs) {
        rotate_pair(id, 1.0);
    }
}

// x holds dy and y receives dx.
@compute @workgroup_size(64, 1, 1)
fn rope_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_id) lid: vec3<u32>) {
    let id = (wid.x + wid.y * nwg.x) * 64u + lid.x;
    if (id < p.total_pairs) {
        rotate_pair(id, -1.0);
    }
}
