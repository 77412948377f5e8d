// finish_rope (pasted into shaders/qmatmul.wgsl): the epilogue of a fused QKV projection, the
// work of qkv_rope_scatter without its own dispatch. The output columns of row `row` are
// (q heads, then k heads, then v heads) of rope_dim each; adjacent pairs (2i, 2i + 1) are
// rotated by pos · theta^(-2i / D) (interleaved layout; an invocation's 4 columns hold 2
// whole pairs). q goes to y [rows, H, D]; k (rotated) and v go to the caches
// [batch, max_len, KV, D] at row old_len + index of the row's sequence (seq, row_seq as
// qkv_rope_scatter reads them). reduce_angle comes from the ROPE_ANGLE code qmatmul.wgsl
// already holds for qkv_rope_scatter.
@group(0) @binding(7) var<storage, read> rope_seq: array<u32>;
@group(0) @binding(8) var<storage, read> rope_row_seq: array<u32>;
@group(0) @binding(9) var<storage, read_write> rope_k_cache: array<f32>;
@group(0) @binding(10) var<storage, read_write> rope_v_cache: array<f32>;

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
                } else {
                    let dst = (cache_row * p.rope_kv + head - p.rope_heads) * d + ia;
                    rope_k_cache[dst] = ra;
                    rope_k_cache[dst + 1u] = rb;
                }
            } else {
                let dst = (cache_row * p.rope_kv + head - p.rope_heads - p.rope_kv) * d + ia;
                rope_v_cache[dst] = xa;
                rope_v_cache[dst + 1u] = xb;
            }
        }
    }
}
