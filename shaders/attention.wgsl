// Scaled dot-product attention. Most entry points use an online (flash-style) softmax: no
// score matrix is stored, each query row keeps a running max m, a running sum l and a
// rescaled accumulator; the few-rows pair (attention_scores, attention_weigh) stores one row
// of scores per (query row, head), which is small when query rows are few.
//   attention_register  – CPU adapters: one invocation per (sequence, query row, head) loops
//                         over its keys with vec4 loads of head_dim, no workgroup memory.
//   attention_subgroup  – CPU adapters with 8-lane subgroups, prefill (8+ query rows per
//                         sequence): lanes of one head share k/v loads (shaders/attention_subgroup.wgsl,
//                         pasted in at the end).
//   attention_scores,   – CPU adapters, few query rows (decode): scores of every key, each
//   attention_weigh       KV head's keys read once for all its query heads, then their
//                         softmax-weighted sum of v (shaders/attention_scores.wgsl, pasted in).
//   attention_workgroup – GPUs: one 64-thread workgroup per (sequence, query row, head); each
//                         tile of 64 keys is scored one key per thread, then every thread
//                         accumulates its own output dims over the tile.
// Layouts (row-major): q, out [batch, q_len, n_heads, D]; k, v [batch, kv_cap, n_kv_heads, D];
// seq [batch, 2] u32 = (kv_len, q_offset); lse [batch, q_len, n_heads] (natural log of the
// sum of exp(scaled scores)). Packed mode (`packed`): q and out are [rows, n_heads, D] holding
// the new rows of all sequences back to back, and row_seq [rows, 2] u32 = (sequence, index
// among its new rows) says whose each row is, so sequences of different lengths are never
// padded to the longest; the kernel then sees batch = 1, q_len = rows. Head h reads KV head h / (n_heads / n_kv_heads) (grouped query).
// Query row i of sequence b sees keys j < kv_len, and with `causal` only j <= q_offset + i.
// A row that sees no key writes 0 and lse = -inf.
struct Params {
    batch: u32, q_len: u32, n_heads: u32, n_kv_heads: u32,
    kv_cap: u32, causal: u32, has_seq: u32, write_lse: u32,
    scale: f32, group: u32, packed: u32, score_stride: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> q: array<f32>;
@group(0) @binding(4) var<storage, read> seq: array<u32>;
@group(0) @binding(5) var<storage, read_write> out: array<f32>;
@group(0) @binding(6) var<storage, read_write> lse: array<f32>;
@group(0) @binding(7) var<storage, read> row_seq: array<u32>;
// The vec4 loads of the register variants read the same buffer (head_dim a multiple of 4).
@group(0) @binding(1) var<storage, read> q4: array<vec4<f32>>;
// k and v (bindings 2 and 3: storage buffers, or texel tensors on CPU adapters) come with the
// load helpers below.

// Head dim, and the number of vec4 (register) or 64-wide (workgroup) chunks it takes.
const D: u32 = {{HEAD_DIM}}u;
const D4: u32 = {{HEAD_DIM4}}u;
const DC: u32 = {{HEAD_CHUNKS}}u;
// Below any real score; exp(NEG_BIG - s) is exactly 0, so no -inf arithmetic (inf - inf) occurs.
const NEG_BIG: f32 = -3.0e38;

// The row's visible key count, from the per-sequence (kv_len, q_offset).
fn visible_keys(b: u32, i: u32) -> u32 {
    var kv_len = p.kv_cap;
    var q_offset = 0u;
    if (p.has_seq != 0u) {
        kv_len = min(seq[2u * b], p.kv_cap);
        q_offset = seq[2u * b + 1u];
    }
    if (p.causal != 0u) {
        return min(kv_len, q_offset + i + 1u);
    }
    return kv_len;
}

// (sequence, index among its query rows) of query row bi (= b * q_len + i when not packed).
fn row_owner(bi: u32) -> vec2<u32> {
    if (p.packed != 0u) {
        return vec2<u32>(row_seq[2u * bi], row_seq[2u * bi + 1u]);
    }
    return vec2<u32>(bi / p.q_len, bi % p.q_len);
}

fn finish_lse(row: u32, m: f32, l: f32) {
    if (p.write_lse != 0u) {
        if (l > 0.0) {
            lse[row] = m + log(l);
        } else {
            lse[row] = bitcast<f32>(0xff800000u);
        }
    }
}

// load_q4 / load_k4 / load_v4(base, c): dims 4c..4c+3 of the row starting at element `base`,
// zero past D (vec4 loads when D % 4 == 0, else guarded scalar loads); load_k1 / load_v1(e):
// element e.
{{LOAD_FNS}}

// One key of the online softmax: fold score s into the running max m and sum l, rescaling
// what acc holds when the max moves; returns the key's weight exp(s - m).
fn online_fold(s: f32, m: ptr<function, f32>, l: ptr<function, f32>,
               acc: ptr<function, array<vec4<f32>, D4>>) -> f32 {
    if (s > *m) {
        let corr = exp(*m - s);
        *l = *l * corr;
        for (var c = 0u; c < D4; c = c + 1u) {
            (*acc)[c] = (*acc)[c] * corr;
        }
        *m = s;
    }
    let pj = exp(s - *m);
    *l = *l + pj;
    return pj;
}

// The output row acc / l (0 where no key was seen) and its log-sum-exp.
fn write_row(row: u32, q_base: u32, acc: ptr<function, array<vec4<f32>, D4>>, m: f32, l: f32) {
    var inv = 0.0;
    if (l > 0.0) {
        inv = 1.0 / l;
    }
    for (var c = 0u; c < D4; c = c + 1u) {
        let o = (*acc)[c] * inv;
        for (var t = 0u; t < 4u; t = t + 1u) {
            let d = c * 4u + t;
            if (d < D) {
                out[q_base + d] = o[t];
            }
        }
    }
    finish_lse(row, m, l);
}

@compute @workgroup_size(64, 1, 1)
fn attention_register(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = (wid.x + wid.y * nwg.x) * 64u + lid.x; // ((b * q_len + i) * n_heads + h)
    if (row >= p.batch * p.q_len * p.n_heads) {
        return;
    }
    let h = row % p.n_heads;
    let owner = row_owner(row / p.n_heads);
    let b = owner.x;
    let n_keys = visible_keys(b, owner.y);
    let kvh = h / p.group;
    let q_base = row * D;
    var qs: array<vec4<f32>, D4>;
    var acc: array<vec4<f32>, D4>;
    for (var c = 0u; c < D4; c = c + 1u) {
        qs[c] = load_q4(q_base, c) * p.scale;
        acc[c] = vec4<f32>(0.0);
    }
    var m = NEG_BIG;
    var l = 0.0;
    let kv_stride = p.n_kv_heads * D;
    var kv_base = (b * p.kv_cap * p.n_kv_heads + kvh) * D;
    for (var j = 0u; j < n_keys; j = j + 1u) {
        var s4 = vec4<f32>(0.0);
        for (var c = 0u; c < D4; c = c + 1u) {
            s4 = fma(qs[c], load_k4(kv_base, c), s4);
        }
        let pj = online_fold(s4.x + s4.y + s4.z + s4.w, &m, &l, &acc);
        for (var c = 0u; c < D4; c = c + 1u) {
            acc[c] = fma(vec4<f32>(pj), load_v4(kv_base, c), acc[c]);
        }
        kv_base = kv_base + kv_stride;
    }
    write_row(row, q_base, &acc, m, l);
}

const TILE_KEYS: u32 = 64u;
var<workgroup> q_sh: array<f32, D>;
var<workgroup> p_sh: array<f32, 64>;

@compute @workgroup_size(64, 1, 1)
fn attention_workgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                       @builtin(local_invocation_id) lid: vec3<u32>) {
    // Workgroup-uniform row, so every thread reaches every barrier.
    let row = wid.x + wid.y * nwg.x;
    let live = row < p.batch * p.q_len * p.n_heads;
    let r = min(row, p.batch * p.q_len * p.n_heads - 1u);
    let h = r % p.n_heads;
    let owner = row_owner(r / p.n_heads);
    let b = owner.x;
    let n_keys = visible_keys(b, owner.y);
    let kvh = h / p.group;
    let q_base = r * D;
    for (var d = lid.x; d < D; d = d + 64u) {
        q_sh[d] = q[q_base + d] * p.scale;
    }
    workgroupBarrier();
    let kv_stride = p.n_kv_heads * D;
    let kv_base = (b * p.kv_cap * p.n_kv_heads + kvh) * D;
    var acc: array<f32, DC>;
    for (var c = 0u; c < DC; c = c + 1u) {
        acc[c] = 0.0;
    }
    var m = NEG_BIG;
    var l = 0.0;
    for (var t0 = 0u; t0 < n_keys; t0 = t0 + TILE_KEYS) {
        let j = t0 + lid.x;
        var s = NEG_BIG;
        if (j < n_keys) {
            let kb = kv_base + j * kv_stride;
            var dot_qk = 0.0;
            for (var d = 0u; d < D; d = d + 1u) {
                dot_qk = fma(q_sh[d], load_k1(kb + d), dot_qk);
            }
            s = dot_qk;
        }
        p_sh[lid.x] = s;
        workgroupBarrier();
        var tile_max = NEG_BIG;
        for (var jj = 0u; jj < TILE_KEYS; jj = jj + 1u) {
            tile_max = max(tile_max, p_sh[jj]);
        }
        let m_new = max(m, tile_max);
        let corr = exp(m - m_new);
        workgroupBarrier();
        var pj = 0.0;
        if (j < n_keys) {
            pj = exp(s - m_new);
        }
        p_sh[lid.x] = pj;
        workgroupBarrier();
        let count = min(TILE_KEYS, n_keys - t0);
        var tile_sum = 0.0;
        for (var jj = 0u; jj < count; jj = jj + 1u) {
            tile_sum = tile_sum + p_sh[jj];
        }
        l = l * corr + tile_sum;
        for (var c = 0u; c < DC; c = c + 1u) {
            let d = lid.x + 64u * c;
            if (d < D) {
                var sum = 0.0;
                for (var jj = 0u; jj < count; jj = jj + 1u) {
                    sum = fma(p_sh[jj], load_v1(kv_base + (t0 + jj) * kv_stride + d), sum);
                }
                acc[c] = acc[c] * corr + sum;
            }
        }
        m = m_new;
        workgroupBarrier();
    }
    if (!live) {
        return;
    }
    var inv = 0.0;
    if (l > 0.0) {
        inv = 1.0 / l;
    }
    for (var c = 0u; c < DC; c = c + 1u) {
        let d = lid.x + 64u * c;
        if (d < D) {
            out[q_base + d] = acc[c] * inv;
        }
    }
    if (lid.x == 0u) {
        finish_lse(r, m, l);
    }
}

{{SUBGROUP_ENTRY}}
{{SCORES_ENTRY}}
