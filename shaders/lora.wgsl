// LoRA without merging: the launcher computes base = x·W + bias and u = x·A with the matmul
// kernels, then
//   lora_update     – y = act(base + scale · u·B), each invocation owns 4 adjacent outputs of a row;
//   lora_merge_f32  – W' = W + scale · A·B elementwise in W's own layout (for --merge-lora);
//   lora_merge_f16  – the same for an f16 W, two elements per u32 word (low half first).
// A(i, t) = a[i * a_stride_i + t * a_stride_t], B(t, o) = lb[t * b_stride_t + o * b_stride_o],
// so one kernel reads PEFT's lora_A [r, in] / lora_B [out, r] or plain A [in, r] / B [r, out].
// W (merge) is [in, out], or [out, in] (a Linear weight) when w_transposed.
struct Params {
    rows: u32, n_in: u32, n_out: u32, r: u32,
    a_stride_i: u32, a_stride_t: u32, b_stride_t: u32, b_stride_o: u32,
    w_transposed: u32, act: u32, scale: f32, _pad0: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> base: array<f32>;   // update: x·W + bias
@group(0) @binding(1) var<storage, read> w16: array<u32>;    // merge_f16: W, 2 halves a word
@group(0) @binding(2) var<storage, read> u: array<f32>;      // update: x·A [rows, r]
@group(0) @binding(2) var<storage, read> a: array<f32>;      // merge: A
@group(0) @binding(3) var<storage, read> lb: array<f32>;     // B
@group(0) @binding(4) var<storage, read_write> out: array<f32>;
@group(0) @binding(4) var<storage, read_write> out16: array<u32>;

{{ACTIVATIONS}}

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.x + wid.y * nwg.x) * 64u + lid.x;
}

@compute @workgroup_size(64, 1, 1)
fn lora_update(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_id) lid: vec3<u32>) {
    let groups_per_row = (p.n_out + 3u) / 4u;
    let id = linear_id(wid, nwg, lid);
    if (id >= p.rows * groups_per_row) {
        return;
    }
    let row = id / groups_per_row;
    let o0 = (id % groups_per_row) * 4u;
    let last = p.n_out - 1u;
    let c0 = o0 * p.b_stride_o;
    let c1 = min(o0 + 1u, last) * p.b_stride_o;
    let c2 = min(o0 + 2u, last) * p.b_stride_o;
    let c3 = min(o0 + 3u, last) * p.b_stride_o;
    var acc = vec4<f32>(0.0);
    for (var t = 0u; t < p.r; t = t + 1u) {
        let bt = t * p.b_stride_t;
        let bv = vec4<f32>(lb[bt + c0], lb[bt + c1], lb[bt + c2], lb[bt + c3]);
        acc = fma(vec4<f32>(u[row * p.r + t]), bv, acc);
    }
    for (var j = 0u; j < 4u; j = j + 1u) {
        let o = o0 + j;
        if (o < p.n_out) {
            let at = row * p.n_out + o;
            out[at] = activate(fma(p.scale, acc[j], base[at]), p.act);
        }
    }
}

// scale · (A·B)(i, o) for the W element at storage index e.
fn delta(e: u32) -> f32 {
    var i = e / p.n_out;
    var o = e % p.n_out;
    if (p.w_transposed != 0u) {
        o = e / p.n_in;
        i = e % p.n_in;
    }
    var s = 0.0;
    for (var t = 0u; t < p.r; t = t + 1u) {
        s = fma(a[i * p.a_stride_i + t * p.a_stride_t], lb[t * p.b_stride_t + o * p.b_stride_o], s);
    }
    return p.scale * s;
}

@compute @workgroup_size(64, 1, 1)
fn lora_merge_f32(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_id) lid: vec3<u32>) {
    let e = linear_id(wid, nwg, lid);
    if (e >= p.n_in * p.n_out) {
        return;
    }
    out[e] = base[e] + delta(e);
}

@compute @workgroup_size(64, 1, 1)
fn lora_merge_f16(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_id) lid: vec3<u32>) {
    let word = linear_id(wid, nwg, lid);
    let total = p.n_in * p.n_out;
    let e0 = word * 2u;
    if (e0 >= total) {
        return;
    }
    var pair = unpack2x16float(w16[word]);
    pair.x = pair.x + delta(e0);
    if (e0 + 1u < total) {
        pair.y = pair.y + delta(e0 + 1u);
    }
    out16[word] = pack2x16float(pair);
}
