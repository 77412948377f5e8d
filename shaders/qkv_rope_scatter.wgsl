// qkv_rope_scatter: the LLaMA attention glue after one fused QKV projection. qkv is
// [rows, (H + 2 KV) · D] (q heads, then k heads, then v heads per row), the new rows of all
// sequences back to back; row_seq[r] = (sequence b, index i among b's new rows). Writes q with
// RoPE to q_out [rows, H, D], and k with RoPE and v into the KV cache [batch, max_len, KV, D]
// at row old_len + i (seq[b] = (kv_len, old_len), the tensor attention reads next).
// Angles as shaders/rope.wgsl: pos · theta^(-2i / D), range-reduced before sin/cos.
// One invocation per (row, head, pair).
struct RopeParams {
    total: u32, _pad: u32, n_heads: u32, n_kv: u32,
    head_dim: u32, max_len: u32, half_split: u32, log2_theta: f32,
}

@group(0) @binding(0) var<uniform> rp: RopeParams;
@group(0) @binding(1) var<storage, read> qkv: array<f32>;
@group(0) @binding(2) var<storage, read> seq: array<u32>;
@group(0) @binding(3) var<storage, read_write> q_out: array<f32>;
// The caches (bindings 4 and 5): storage buffers that qkv_rope_scatter writes an element at a
// time (kv_put_k/v), or texel tensors (gpu::texel_tensor) that qkv_rope_scatter_texels writes
// a texel at a time (kv_texel_k/v). The launcher declares both pairs of helpers in either
// mode so the module compiles; the other pair is never called.
{{KV_DECL}}
@group(0) @binding(6) var<storage, read> row_seq: array<u32>;

{{ROPE_ANGLE}}

// (position, cache row) of new row `row`: its sequence's cached length plus its index among
// the sequence's new rows, and that position's row in the cache.
fn row_place(row: u32) -> vec2<u32> {
    let b = row_seq[2u * row];
    let pos = seq[2u * b + 1u] + row_seq[2u * row + 1u];
    return vec2<u32>(pos, b * rp.max_len + pos);
}

// (index within the head, head, row) of invocation `id` of a grid with `per_head` invocations
// per (row, head), or none (x = u32 max) past rp.total.
fn split_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>, per_head: u32) -> vec3<u32> {
    let id = (wid.x + wid.y * nwg.x) * 64u + lid.x;
    if (id >= rp.total) {
        return vec3<u32>(0xffffffffu, 0u, 0u);
    }
    let heads = rp.n_heads + 2u * rp.n_kv;
    return vec3<u32>(id % per_head, (id / per_head) % heads, id / (per_head * heads));
}

@compute @workgroup_size(64, 1, 1)
fn qkv_rope_scatter(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                    @builtin(local_invocation_id) lid: vec3<u32>) {
    let d = rp.head_dim;
    let pairs = d / 2u;
    let heads = rp.n_heads + 2u * rp.n_kv;
    let at = split_id(wid, nwg, lid, pairs);
    if (at.x == 0xffffffffu) {
        return;
    }
    let i = at.x;
    let head = at.y;
    let row = at.z;
    let place = row_place(row);
    var ia = 2u * i;
    var ib = ia + 1u;
    if (rp.half_split != 0u) {
        ia = i;
        ib = i + pairs;
    }
    let src = row * heads * d + head * d;
    let xa = qkv[src + ia];
    let xb = qkv[src + ib];
    let inv_freq = exp2(-f32(2u * i) / f32(d) * rp.log2_theta);
    let angle = reduce_angle(f32(place.x) * inv_freq);
    let c = cos(angle);
    let s = sin(angle);
    if (head < rp.n_heads) {
        let dst = (row * rp.n_heads + head) * d;
        q_out[dst + ia] = xa * c - xb * s;
        q_out[dst + ib] = xb * c + xa * s;
        return;
    }
    let cache_row = place.y;
    if (head < rp.n_heads + rp.n_kv) {
        let dst = (cache_row * rp.n_kv + head - rp.n_heads) * d;
        kv_put_k(dst + ia, xa * c - xb * s);
        kv_put_k(dst + ib, xb * c + xa * s);
    } else {
        let dst = (cache_row * rp.n_kv + head - rp.n_heads - rp.n_kv) * d;
        kv_put_v(dst + ia, xa);
        kv_put_v(dst + ib, xb);
    }
}

// qkv_rope_scatter for caches in texel tensors: one invocation per (row, head, vec4 of D),
// D a multiple of 4, so each k or v texel is written whole. Element i of a rotated head pairs
// with i ^ 1 (interleaved) or i ± D/2 (half_split), both at frequency index i's pair.
@compute @workgroup_size(64, 1, 1)
fn qkv_rope_scatter_texels(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                           @builtin(local_invocation_id) lid: vec3<u32>) {
    let d = rp.head_dim;
    let heads = rp.n_heads + 2u * rp.n_kv;
    let at = split_id(wid, nwg, lid, d / 4u);
    if (at.x == 0xffffffffu) {
        return;
    }
    let t = at.x;
    let head = at.y;
    let row = at.z;
    let place = row_place(row);
    let src = row * heads * d + head * d;
    let half = d / 2u;
    var o = vec4<f32>(0.0);
    for (var e = 0u; e < 4u; e = e + 1u) {
        let i = 4u * t + e;
        let x = qkv[src + i];
        if (head < rp.n_heads + rp.n_kv) {
            var pair = i / 2u;
            var partner = i ^ 1u;
            var second = (i & 1u) == 1u;
            if (rp.half_split != 0u) {
                pair = i % half;
                second = i >= half;
                partner = select(i + half, i - half, second);
            }
            let xp = qkv[src + partner];
            let inv_freq = exp2(-f32(2u * pair) / f32(d) * rp.log2_theta);
            let angle = reduce_angle(f32(place.x) * inv_freq);
            o[e] = select(x * cos(angle) - xp * sin(angle), x * cos(angle) + xp * sin(angle), second);
        } else {
            o[e] = x;
        }
    }
    if (head < rp.n_heads) {
        let dst = (row * rp.n_heads + head) * d + 4u * t;
        for (var e = 0u; e < 4u; e = e + 1u) {
            q_out[dst + e] = o[e];
        }
        return;
    }
    let cache_row = place.y;
    if (head < rp.n_heads + rp.n_kv) {
        kv_texel_k(((cache_row * rp.n_kv + head - rp.n_heads) * d) / 4u + t, o);
    } else {
        kv_texel_v(((cache_row * rp.n_kv + head - rp.n_heads - rp.n_kv) * d) / 4u + t, o);
    }
}
