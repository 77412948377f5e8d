// attention_split + attention_split_combine (pasted into shaders/attention.wgsl): decode-shaped
// work (few query rows) on CPU adapters. attention_register gives each (row, head) one
// invocation, so a one-token step of a 9-head model runs 9 lanes on one core, and the query
// heads that share a KV head each re-read its keys. Here one invocation owns (row, KV head,
// chunk of p.chunk keys): it reads each key's k and v once for all GROUP query heads that share
// them, and the chunks spread over the cores. Pass 1 writes each (row, head, chunk)'s running
// max m, sum l and unnormalised output to `part`; pass 2 rescales the chunks to a common max
// and writes out and lse. Layout of part: per (row · n_heads + head, chunk), D4 vec4 of output
// then one vec4 (m, l, 0, 0).
const GROUP: u32 = {{GROUP}}u;
const GD4: u32 = {{GROUP}}u * D4;

@group(0) @binding(8) var<storage, read_write> part: array<vec4<f32>>;

fn split_chunks() -> u32 {
    return (p.kv_cap + p.chunk - 1u) / p.chunk;
}

@compute @workgroup_size(8, 1, 1)
fn attention_split(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_id) lid: vec3<u32>) {
    let n_chunks = split_chunks();
    let id = (wid.x + wid.y * nwg.x) * 8u + lid.x;
    if (id >= p.batch * p.q_len * p.n_kv_heads * n_chunks) {
        return;
    }
    let chunk = id % n_chunks;
    let kvh = (id / n_chunks) % p.n_kv_heads;
    let bi = id / (n_chunks * p.n_kv_heads);
    let owner = row_owner(bi);
    let j0 = chunk * p.chunk;
    let j1 = min(j0 + p.chunk, visible_keys(owner.x, owner.y));
    // Unrolled by the launcher over the GROUP heads and D4 vec4s: constant indices keep qs
    // and acc in registers (a dynamically indexed private array is per-lane memory on lavapipe).
    var qs: array<vec4<f32>, GD4>;
    var acc: array<vec4<f32>, GD4>;
    {{SPLIT_INIT}}
    let kv_stride = p.n_kv_heads * D;
    var kv_base = ((owner.x * p.kv_cap + j0) * p.n_kv_heads + kvh) * D;
    for (var j = j0; j < j1; j = j + 1u) {
        // The online softmax of online_fold, per query head of the group.
        {{SPLIT_KEY}}
        kv_base = kv_base + kv_stride;
    }
    let slot0 = ((bi * p.n_heads + kvh * GROUP) * n_chunks + chunk) * (D4 + 1u);
    let head_stride = n_chunks * (D4 + 1u);
    {{SPLIT_WRITE}}
}

@compute @workgroup_size(8, 1, 1)
fn attention_split_combine(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                           @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = (wid.x + wid.y * nwg.x) * 8u + lid.x; // (b * q_len + i) * n_heads + h
    if (row >= p.batch * p.q_len * p.n_heads) {
        return;
    }
    let n_chunks = split_chunks();
    let base = row * n_chunks * (D4 + 1u);
    var m = NEG_BIG;
    for (var c = 0u; c < n_chunks; c = c + 1u) {
        let ml = part[base + c * (D4 + 1u) + D4];
        if (ml.y > 0.0) {
            m = max(m, ml.x);
        }
    }
    var l = 0.0;
    var acc: array<vec4<f32>, D4>;
    for (var c = 0u; c < D4; c = c + 1u) {
        acc[c] = vec4<f32>(0.0);
    }
    for (var c = 0u; c < n_chunks; c = c + 1u) {
        let slot = base + c * (D4 + 1u);
        let ml = part[slot + D4];
        if (ml.y > 0.0) {
            let w = exp(ml.x - m);
            l = l + ml.y * w;
            for (var t = 0u; t < D4; t = t + 1u) {
                acc[t] = fma(part[slot + t], vec4<f32>(w), acc[t]);
            }
        }
    }
    write_row(row, row * D, &acc, m, l);
}
