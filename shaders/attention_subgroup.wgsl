// attention_subgroup (pasted into shaders/attention.wgsl where the adapter has subgroups):
// the register variant with invocations ordered head-major (every query row of head 0, then
// head 1, ...), so the 8 lanes of a subgroup usually hold 8 query rows of one sequence and
// head and read the same keys. Then, per key, each lane loads PER = D4 / 8 vec4 of the k row
// and of the v row and subgroupBroadcast hands them to the other lanes: 2·PER loads per lane
// instead of 2·D4 (on lavapipe a load is a per-lane loop; a broadcast is a register move).
// Subgroups whose lanes differ in sequence or KV head, or of another size than 8, take the
// per-lane loop instead. Lanes past the last row compute a clamped row and write nothing.
const PER: u32 = {{PER_LANE}}u;

@compute @workgroup_size(64, 1, 1)
fn attention_subgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(local_invocation_id) lid: vec3<u32>,
                      @builtin(subgroup_invocation_id) lane: u32, @builtin(subgroup_size) sg_size: u32) {
    let rows = p.batch * p.q_len;
    let total = rows * p.n_heads;
    let id = (wid.x + wid.y * nwg.x) * 64u + lid.x;
    let live = id < total;
    let idc = min(id, total - 1u);
    let h = idc / rows;
    let bi = idc % rows;
    let owner = row_owner(bi);
    let b = owner.x;
    let n_keys = visible_keys(b, owner.y);
    let kvh = h / p.group;
    let row = bi * p.n_heads + h;
    let q_base = row * D;
    var qs: array<vec4<f32>, D4>;
    var acc: array<vec4<f32>, D4>;
    for (var c = 0u; c < D4; c = c + 1u) {
        qs[c] = q4[(q_base >> 2u) + c] * p.scale;
        acc[c] = vec4<f32>(0.0);
    }
    var m = NEG_BIG;
    var l = 0.0;
    let kv_stride = p.n_kv_heads * D;
    var kv_base = (b * p.kv_cap * p.n_kv_heads + kvh) * D;
    let source = b * p.n_kv_heads + kvh;
    let lanes_share = sg_size == 8u && subgroupAll(source == subgroupBroadcast(source, 0u));
    if (lanes_share) {
        // Branch-free online softmax: every key rescales (corr = 1 while the max holds); keys
        // a lane must not see (causal, past its own n_keys) score NEG_BIG and weigh 0.
        let n_loop = subgroupMax(n_keys);
        for (var j = 0u; j < n_loop; j = j + 1u) {
            let kv4 = kv_base >> 2u;
            let visible = j < n_keys;
            var s4 = vec4<f32>(0.0);
            {{SHARED_SCORE}}
            let s = select(NEG_BIG, s4.x + s4.y + s4.z + s4.w, visible);
            let m_new = max(m, s);
            let corr = exp(m - m_new);
            let pj = select(0.0, exp(s - m_new), visible);
            l = l * corr + pj;
            m = m_new;
            {{SHARED_ACC}}
            kv_base = kv_base + kv_stride;
        }
    } else {
        // Each lane on its own, as attention_register: rescale only when the max moves.
        for (var j = 0u; j < n_keys; j = j + 1u) {
            let kv4 = kv_base >> 2u;
            var s4 = vec4<f32>(0.0);
            {{OWN_SCORE}}
            let pj = online_fold(s4.x + s4.y + s4.z + s4.w, &m, &l, &acc);
            {{OWN_ACC}}
            kv_base = kv_base + kv_stride;
        }
    }
    if (live) {
        write_row(row, q_base, &acc, m, l);
    }
}
