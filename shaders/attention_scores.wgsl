// attention_scores + attention_weigh (pasted into shaders/attention.wgsl): few query rows
// (decode, the short steps of batched episodes) on CPU adapters. attention_register gives
// each (row, head) one invocation, so a one-token step of a 9-head model runs 9 lanes on one
// core. Here the work is two GEMV-shaped passes with little state per lane. On lavapipe a
// storage-buffer load costs a loop over the lanes whether or not they read the same address,
// so both passes keep what every lane shares (q, the scores) out of their per-key loops:
//   attention_scores – one invocation per (row, KV head, KEYS consecutive keys): q of the
//                      GROUP query heads that share the KV head is loaded once, then each
//                      key's k once for all of them; scaled scores go to `scores`, a vec4 of
//                      4 keys per store;
//   attention_weigh  – one invocation per (row, KV head, vec4 of the head dim): an online
//                      softmax over the row's scores, read 4 keys per load, weighting v.
// Layout of scores: [(row · n_heads + head) · p.score_stride + key], f32 as vec4s; the launcher
// makes score_stride a multiple of KEYS. It is the caller's bound on visible keys
// (AttentionOptions::max_keys, else kv_cap); a row that sees more keys than that writes NaN,
// so a wrong bound cannot pass as a plausible result.
const GROUP: u32 = {{GROUP}}u;
const KEYS: u32 = 8u;
const SCORE_WG: u32 = 8u;
const WEIGH_WG: u32 = 8u;

{{SCORES_DECL}}
// The output has a texel copy for the GEMV that reads it (gpu::texel_tensor): `ostore`.
const OUT_TEXELS: bool = {{OUT_TEXELS}};
{{OUT_TEXELS_DECL}}

// A quiet NaN, made at run time (shader compilers may refuse NaN constants).
fn nan_from(bits: u32) -> f32 {
    return bitcast<f32>(bits);
}

// Element offset of key j's row for KV head kvh of sequence b.
fn kv_row(b: u32, j: u32, kvh: u32) -> u32 {
    return ((b * p.kv_cap + j) * p.n_kv_heads + kvh) * D;
}

// Workgroup (x, y): x = SCORE_WG · KEYS keys, y = row · n_kv_heads + KV head. Keys past the
// row's count are scored with its last key (harmless values the weigh pass never uses).
@compute @workgroup_size(SCORE_WG, 1, 1)
fn attention_scores(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let j0 = (wid.x * SCORE_WG + lid.x) * KEYS;
    let bi = wid.y / p.n_kv_heads;
    let kvh = wid.y % p.n_kv_heads;
    let owner = row_owner(bi);
    let n_keys = min(visible_keys(owner.x, owner.y), p.score_stride);
    if (j0 >= n_keys) {
        return;
    }
    let last = n_keys - 1u;
    let q_head0 = bi * p.n_heads + kvh * GROUP;
    {{SCORES_BODY}}
}

// Workgroup (x, y): x = WEIGH_WG vec4s of the head dim, y = row · n_kv_heads + KV head.
@compute @workgroup_size(WEIGH_WG, 1, 1)
fn attention_weigh(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let c = wid.x * WEIGH_WG + lid.x;
    let bi = wid.y / p.n_kv_heads;
    let kvh = wid.y % p.n_kv_heads;
    if (c >= D4) {
        return;
    }
    let owner = row_owner(bi);
    let visible = visible_keys(owner.x, owner.y);
    let n_keys = min(visible, p.score_stride);
    let q_head0 = bi * p.n_heads + kvh * GROUP;
    let s_base = q_head0 * p.score_stride / 4u;
    let s_stride = p.score_stride / 4u;
    let last = max(n_keys, 1u) - 1u;
    {{WEIGH_INIT}}
    for (var j = 0u; j < n_keys; j = j + 4u) {
        let live = (vec4<u32>(j) + vec4<u32>(0u, 1u, 2u, 3u)) < vec4<u32>(n_keys);
        let v0 = load_v4(kv_row(owner.x, j, kvh), c);
        let v1 = load_v4(kv_row(owner.x, min(j + 1u, last), kvh), c);
        let v2 = load_v4(kv_row(owner.x, min(j + 2u, last), kvh), c);
        let v3 = load_v4(kv_row(owner.x, min(j + 3u, last), kvh), c);
        {{WEIGH_KEYS}}
    }
    {{WEIGH_WRITE}}
}
