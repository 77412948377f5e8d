// finish_rope (pasted into shaders/qmatmul.wgsl): the epilogue of a fused QKV projection, the
// work of qkv_rope_scatter without its own dispatch. The output columns of row `row` are
// (q heads, then k heads, then v heads) of rope_dim each; adjacent pairs (2i, 2i + 1) are
// rotated by pos · theta^(-2i / D) (interleaved layout; an invocation's 4 columns hold 2
// whole pairs). q goes to y [rows, H, D]; k (rotated) and v go to the caches
// [batch, max_len, KV, D] at row old_len + index of the row's sequence (seq, row_seq as
// qkv_rope_scatter reads them). reduce_angle comes from the ROPE_ANGLE code pasted in
// before it (shaders/rope_angle.wgsl).
// The caches (bindings 9 and 10) are storage buffers, written an element at a time
// (kv_put_k/v), or with KV_TEXELS texel tensors (gpu::texel_tensor), written a texel of 4
// columns at a time (kv_texel_k/v; the launcher requires D % 4 == 0, so the 4 columns share
// a head). The launcher defines all four helpers either way; the unused pair is never called.
// With KV_TEXELS q may get a texel copy as well (Y_TEXELS, `ystore`), for attention's scores.
@group(0) @binding(7) var<storage, read> rope_seq: array<u32>;
@group(0) @binding(8) var<storage, read> rope_row_seq: array<u32>;
const KV_TEXELS: bool = {{KV_TEXELS}};
{{KV_STORES}}

fn finish_rope(row: u32, c0: u32, acc_in: vec4<f32>, ss: f32) {
    if (row >= p.m) {
        return;
    }
    let acc = norm_scaled(acc_in, ss);
    let d = p.rope_dim;
    let b = rope_row_seq[2u * row];
    let ti = rope_row_seq[2u * row + 1u];
    let old_len = rope_seq[2u * b + 1u];
    let cache_row = b * p.rope_max_len + old_len + ti;
    var texel = vec4<f32>(0.0);
    for (var c = 0u; c < 4u; c = c + 2u) {
        let col = c0 + c;
        if (col < p.n) {
            let head = col / d;
            let ia = col % d;
            let xa = acc[c];
            let xb = acc[c + 1u];
            if (head < p.rope_heads + p.rope_kv) {
                let inv_freq = exp2(-f32(ia) / f32(d) * p.rope_log2_theta);
                let angle = reduce_angle(f32(old_len + ti) * inv_freq);
                let cs = cos(angle);
                let sn = sin(angle);
                let ra = xa * cs - xb * sn;
                let rb = xb * cs + xa * sn;
                if (head < p.rope_heads) {
                    let dst = (row * p.rope_heads + head) * d + ia;
                    y[dst] = ra;
                    y[dst + 1u] = rb;
                    texel[c] = ra;
                    texel[c + 1u] = rb;
                } else if (KV_TEXELS) {
                    texel[c] = ra;
                    texel[c + 1u] = rb;
                } else {
                    let dst = (cache_row * p.rope_kv + head - p.rope_heads) * d + ia;
                    kv_put_k(dst, ra);
                    kv_put_k(dst + 1u, rb);
                }
            } else if (KV_TEXELS) {
                texel[c] = xa;
                texel[c + 1u] = xb;
            } else {
                let dst = (cache_row * p.rope_kv + head - p.rope_heads - p.rope_kv) * d + ia;
                kv_put_v(dst, xa);
                kv_put_v(dst + 1u, xb);
            }
        }
    }
    let head = c0 / d;
    // q's texel copy (Y_TEXELS: only with KV_TEXELS, so D % 4 == 0 here too).
    if (Y_TEXELS && c0 < p.n && head < p.rope_heads) {
        ystore(((row * p.rope_heads + head) * d + c0 % d) / 4u, texel);
    }
    if (KV_TEXELS && c0 < p.n && head >= p.rope_heads) {
        let ia = c0 % d;
        if (head < p.rope_heads + p.rope_kv) {
            kv_texel_k(((cache_row * p.rope_kv + head - p.rope_heads) * d + ia) / 4u, texel);
        } else {
            kv_texel_v(((cache_row * p.rope_kv + head - p.rope_heads - p.rope_kv) * d + ia) / 4u, texel);
        }
    }
}
