// Backward of shaders/attention.wgsl (out = softmax(scale · q kᵀ + mask) v), flash-style: no
// score matrix is kept; every pass recomputes the scores it needs from q, k and the forward's
// log-sum-exp, p_ij = exp(s_ij − lse_i). Three passes:
//   attention_backward_delta     – D_i = rowsum(dO_i ∘ O_i) per (query row, head), stored as
//                                  stats = (lse_i, D_i) so the later passes read one vec2.
//   attention_backward_dq_*      – per (query row, head), over the keys it sees:
//                                  ds = p (dO_i·v_j − D_i), dq_i = scale Σ_j ds k_j.
//   attention_backward_dkv_*     – per (key row, KV head), over the query heads of its group and
//                                  the query rows that see it: dv_j = Σ p dO_i, dk_j = scale Σ ds q_i.
// Every output element has one writer and a fixed summation order: deterministic, no atomics.
//   *_register  – CPU adapters: one invocation per row with vec4 registers, no workgroup
//                 memory; the lanes of a workgroup share (sequence, head) and, with subgroups,
//                 the loads of the rows they loop over.
//   *_workgroup – GPUs: one 64-thread workgroup per row; each tile of 64 keys (or queries) is
//                 scored one per thread, then every thread accumulates its own dims over the tile.
// Layouts as the forward's: q, out, d_out, dq [batch, q_len, n_heads, D]; k, v, dk, dv
// [batch, kv_cap, n_kv_heads, D]; lse [batch, q_len, n_heads]; seq [batch, 2] u32 =
// (kv_len, q_offset). Query row i sees keys j < kv_len and, with `causal`, j <= q_offset + i.
struct Params {
    batch: u32, q_len: u32, n_heads: u32, n_kv_heads: u32,
    kv_cap: u32, causal: u32, has_seq: u32, group: u32,
    scale: f32, _pad0: u32, _pad1: u32, _pad2: u32,
}

// Bindings (at most 8 storage buffers per pass, WebGPU's default limit). The delta pass binds
// 1..4 with its own meaning of 2..4; the others bind 1..7 (dq) or 1..8 (dk, dv).
@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> d_out: array<f32>;
@group(0) @binding(2) var<storage, read_write> stats_w: array<vec2<f32>>; // delta pass
@group(0) @binding(2) var<storage, read> stats: array<vec2<f32>>;
@group(0) @binding(3) var<storage, read> lse_in: array<f32>;               // delta pass
@group(0) @binding(3) var<storage, read> q: array<f32>;
@group(0) @binding(4) var<storage, read> out_in: array<f32>;               // delta pass
@group(0) @binding(4) var<storage, read> k: array<f32>;
@group(0) @binding(5) var<storage, read> v: array<f32>;
@group(0) @binding(6) var<storage, read> seq: array<u32>;
@group(0) @binding(7) var<storage, read_write> dq: array<f32>;             // dq pass
@group(0) @binding(7) var<storage, read_write> dk: array<f32>;             // dk, dv pass
@group(0) @binding(8) var<storage, read_write> dv: array<f32>;

const D: u32 = {{HEAD_DIM}}u;
const D4: u32 = {{HEAD_DIM4}}u;
const DC: u32 = {{HEAD_CHUNKS}}u;

// load_q4 / load_k4 / load_v4 / load_do4(base, c): dims 4c..4c+3 of the row starting at
// element `base`, zero past D (vec4 loads when D % 4 == 0, else guarded scalar loads);
// store_dq4 / store_dk4 / store_dv4(base, c, x): the same dims, those below D. One helper per
// buffer, so an entry point statically uses only the bindings of its own pass.
{{LOAD_FNS}}

// (kv_len, q_offset) of sequence b.
fn seq_of(b: u32) -> vec2<u32> {
    if (p.has_seq != 0u) {
        return vec2<u32>(min(seq[2u * b], p.kv_cap), seq[2u * b + 1u]);
    }
    return vec2<u32>(p.kv_cap, 0u);
}

// Keys query row i of sequence b sees: j < visible_keys(b, i), as in the forward.
fn visible_keys(b: u32, i: u32) -> u32 {
    let s = seq_of(b);
    if (p.causal != 0u) {
        return min(s.x, s.y + i + 1u);
    }
    return s.x;
}

// The first query row that sees key j of sequence b (q_len when none does): j < kv_len, and
// with `causal` i >= j − q_offset.
fn first_query(b: u32, j: u32) -> u32 {
    let s = seq_of(b);
    if (j >= s.x) {
        return p.q_len;
    }
    if (p.causal != 0u && j > s.y) {
        return min(j - s.y, p.q_len);
    }
    return 0u;
}

@compute @workgroup_size(64, 1, 1)
fn attention_backward_delta(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                            @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = (wid.x + wid.y * nwg.x) * 64u + lid.x; // (b * q_len + i) * n_heads + h
    if (row >= p.batch * p.q_len * p.n_heads) {
        return;
    }
    var sum = 0.0;
    for (var d = 0u; d < D; d = d + 1u) {
        sum = fma(d_out[row * D + d], out_in[row * D + d], sum);
    }
    stats_w[row] = vec2<f32>(lse_in[row], sum);
}

// The register variants give each lane one row of its own side (a query row for dq, a key
// row for dk, dv) and put one (sequence, head) and a block of 64 consecutive rows in each
// workgroup, so all lanes step through the same rows of the other side (k, v or q, dO).
// Causal blocks loop to their last row's bound and mask the keys a lane must not see.
// On lavapipe a storage load is a per-lane loop, and these loads were all of the time: with
// 8-lane subgroups and head_dim a multiple of 32, lane L loads only vec4s L·PER .. L·PER +
// PER − 1 of the other side's row and subgroupBroadcast hands vec4 c to every lane.
// The DQ_* and DKV_* placeholders are that code unrolled over the head's vec4s c = 0..D4 by
// the launcher (attention_backward.rs, `register_code`): constant indices keep the per-lane
// arrays in registers on lavapipe, where a dynamically indexed one is per-lane memory.
// {{LANE}} is `, @builtin(subgroup_invocation_id) lane: u32` when loads are shared.
const BLOCK: u32 = 64u;

@compute @workgroup_size(64, 1, 1)
fn attention_backward_dq_register(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                                  @builtin(local_invocation_id) lid: vec3<u32>{{LANE}}) {
    // Workgroup (b, h, block of query rows); lane = query row i.
    let blocks = (p.q_len + BLOCK - 1u) / BLOCK;
    let g_id = wid.x + wid.y * nwg.x;
    if (g_id >= p.batch * p.n_heads * blocks) {
        return;
    }
    let b = g_id / (p.n_heads * blocks);
    let h = (g_id / blocks) % p.n_heads;
    let i_first = (g_id % blocks) * BLOCK;
    let i = i_first + lid.x;
    let live = i < p.q_len;
    let ic = min(i, p.q_len - 1u);
    let n_keys = visible_keys(b, ic);
    let n_loop = visible_keys(b, min(i_first + BLOCK - 1u, p.q_len - 1u));
    let row = (b * p.q_len + ic) * p.n_heads + h;
    let base = row * D;
    let st = stats[row];
    var qs: array<vec4<f32>, D4>;
    var dos: array<vec4<f32>, D4>;
    var acc: array<vec4<f32>, D4>;
    {{DQ_INIT}}
    let kv_stride = p.n_kv_heads * D;
    var kv_base = (b * p.kv_cap * p.n_kv_heads + h / p.group) * D;
    for (var j = 0u; j < n_loop; j = j + 1u) {
        var s4 = vec4<f32>(0.0);
        var dp4 = vec4<f32>(0.0);
        // k_j into k0 .. k(D4-1); s4 += qs · k_j, dp4 += dos · v_j.
        {{DQ_SCORE}}
        // select, not a product: a masked score may overflow exp.
        let pj = select(0.0, exp(s4.x + s4.y + s4.z + s4.w - st.x), j < n_keys);
        let ds = pj * (dp4.x + dp4.y + dp4.z + dp4.w - st.y);
        // acc += ds · k_j
        {{DQ_ACC}}
        kv_base = kv_base + kv_stride;
    }
    if (live) {
        {{DQ_STORE}}
    }
}

@compute @workgroup_size(64, 1, 1)
fn attention_backward_dkv_register(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                                   @builtin(local_invocation_id) lid: vec3<u32>{{LANE}}) {
    // Workgroup (b, kvh, block of key rows); lane = key row j.
    let blocks = (p.kv_cap + BLOCK - 1u) / BLOCK;
    let g_id = wid.x + wid.y * nwg.x;
    if (g_id >= p.batch * p.n_kv_heads * blocks) {
        return;
    }
    let b = g_id / (p.n_kv_heads * blocks);
    let kvh = (g_id / blocks) % p.n_kv_heads;
    let j_first = (g_id % blocks) * BLOCK;
    let j = j_first + lid.x;
    let live = j < p.kv_cap;
    let base = ((b * p.kv_cap + min(j, p.kv_cap - 1u)) * p.n_kv_heads + kvh) * D;
    let s = seq_of(b);
    var ks: array<vec4<f32>, D4>;
    var vs: array<vec4<f32>, D4>;
    var dks: array<vec4<f32>, D4>;
    var dvs: array<vec4<f32>, D4>;
    {{DKV_INIT}}
    // Query rows from the first that sees the block's first key; heads of kvh's group.
    let i0 = first_query(b, j_first);
    var row0 = (b * p.q_len + i0) * p.n_heads + kvh * p.group;
    for (var i = i0; i < p.q_len; i = i + 1u) {
        let visible = j < s.x && (p.causal == 0u || j <= s.y + i);
        for (var g = 0u; g < p.group; g = g + 1u) {
            let row = row0 + g;
            let qb = row * D;
            var s4 = vec4<f32>(0.0);
            var dp4 = vec4<f32>(0.0);
            // q_i into q0 .., dO_i into o0 ..; s4 += ks · q_i, dp4 += vs · dO_i.
            {{DKV_SCORE}}
            let st = stats[row];
            let pj = select(0.0, exp(s4.x + s4.y + s4.z + s4.w - st.x), visible);
            let ds = pj * (dp4.x + dp4.y + dp4.z + dp4.w - st.y);
            // dvs += pj · dO_i, dks += ds · q_i
            {{DKV_ACC}}
        }
        row0 = row0 + p.n_heads;
    }
    if (live) {
        {{DKV_STORE}}
    }
}

const TILE: u32 = 64u;
// The row's own vectors (q and dO for dq; k and v for dk, dv), and a tile's p and ds.
var<workgroup> a_sh: array<f32, D>;
var<workgroup> b_sh: array<f32, D>;
var<workgroup> p_sh: array<f32, TILE>;
var<workgroup> ds_sh: array<f32, TILE>;

@compute @workgroup_size(64, 1, 1)
fn attention_backward_dq_workgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                                   @builtin(local_invocation_id) lid: vec3<u32>) {
    // Workgroup-uniform row, so every thread reaches every barrier.
    let rows = p.batch * p.q_len * p.n_heads;
    let row = wid.x + wid.y * nwg.x;
    let r = min(row, rows - 1u);
    let bi = r / p.n_heads;
    let b = bi / p.q_len;
    let n_keys = visible_keys(b, bi % p.q_len);
    let kvh = (r % p.n_heads) / p.group;
    let base = r * D;
    let st = stats[r];
    for (var d = lid.x; d < D; d = d + 64u) {
        a_sh[d] = q[base + d] * p.scale;
        b_sh[d] = d_out[base + d];
    }
    workgroupBarrier();
    let kv_stride = p.n_kv_heads * D;
    let kv_base = (b * p.kv_cap * p.n_kv_heads + kvh) * D;
    var acc: array<f32, DC>;
    for (var c = 0u; c < DC; c = c + 1u) {
        acc[c] = 0.0;
    }
    for (var t0 = 0u; t0 < n_keys; t0 = t0 + TILE) {
        let j = t0 + lid.x;
        var ds = 0.0;
        if (j < n_keys) {
            let kb = kv_base + j * kv_stride;
            var s = 0.0;
            var dp = 0.0;
            for (var d = 0u; d < D; d = d + 1u) {
                s = fma(a_sh[d], k[kb + d], s);
                dp = fma(b_sh[d], v[kb + d], dp);
            }
            ds = exp(s - st.x) * (dp - st.y);
        }
        ds_sh[lid.x] = ds;
        workgroupBarrier();
        let count = min(TILE, n_keys - t0);
        for (var c = 0u; c < DC; c = c + 1u) {
            let d = lid.x + 64u * c;
            if (d < D) {
                var sum = acc[c];
                for (var jj = 0u; jj < count; jj = jj + 1u) {
                    sum = fma(ds_sh[jj], k[kv_base + (t0 + jj) * kv_stride + d], sum);
                }
                acc[c] = sum;
            }
        }
        workgroupBarrier();
    }
    if (row >= rows) {
        return;
    }
    for (var c = 0u; c < DC; c = c + 1u) {
        let d = lid.x + 64u * c;
        if (d < D) {
            dq[base + d] = acc[c] * p.scale;
        }
    }
}

@compute @workgroup_size(64, 1, 1)
fn attention_backward_dkv_workgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                                    @builtin(local_invocation_id) lid: vec3<u32>) {
    let kv_rows = p.batch * p.kv_cap * p.n_kv_heads;
    let kv_row = wid.x + wid.y * nwg.x;
    let r = min(kv_row, kv_rows - 1u);
    let kvh = r % p.n_kv_heads;
    let bj = r / p.n_kv_heads;
    let b = bj / p.kv_cap;
    let base = r * D;
    for (var d = lid.x; d < D; d = d + 64u) {
        a_sh[d] = k[base + d] * p.scale;
        b_sh[d] = v[base + d];
    }
    workgroupBarrier();
    // (query row, head of the group) pairs, query-major, from the first query that sees j.
    let i0 = first_query(b, bj % p.kv_cap);
    let pairs = (p.q_len - i0) * p.group;
    let row0 = (b * p.q_len + i0) * p.n_heads + kvh * p.group;
    var dks: array<f32, DC>;
    var dvs: array<f32, DC>;
    for (var c = 0u; c < DC; c = c + 1u) {
        dks[c] = 0.0;
        dvs[c] = 0.0;
    }
    for (var t0 = 0u; t0 < pairs; t0 = t0 + TILE) {
        let t = t0 + lid.x;
        var pj = 0.0;
        var ds = 0.0;
        if (t < pairs) {
            let row = row0 + (t / p.group) * p.n_heads + t % p.group;
            let qb = row * D;
            var s = 0.0;
            var dp = 0.0;
            for (var d = 0u; d < D; d = d + 1u) {
                s = fma(a_sh[d], q[qb + d], s);
                dp = fma(b_sh[d], d_out[qb + d], dp);
            }
            let st = stats[row];
            pj = exp(s - st.x);
            ds = pj * (dp - st.y);
        }
        p_sh[lid.x] = pj;
        ds_sh[lid.x] = ds;
        workgroupBarrier();
        let count = min(TILE, pairs - t0);
        for (var c = 0u; c < DC; c = c + 1u) {
            let d = lid.x + 64u * c;
            if (d < D) {
                var sk = dks[c];
                var sv = dvs[c];
                for (var tt = 0u; tt < count; tt = tt + 1u) {
                    let t2 = t0 + tt;
                    let qb = (row0 + (t2 / p.group) * p.n_heads + t2 % p.group) * D + d;
                    sv = fma(p_sh[tt], d_out[qb], sv);
                    sk = fma(ds_sh[tt], q[qb], sk);
                }
                dks[c] = sk;
                dvs[c] = sv;
            }
        }
        workgroupBarrier();
    }
    if (kv_row >= kv_rows) {
        return;
    }
    for (var c = 0u; c < DC; c = c + 1u) {
        let d = lid.x + 64u * c;
        if (d < D) {
            dk[base + d] = dks[c] * p.scale;
            dv[base + d] = dvs[c];
        }
    }
}
