// Backward of shaders/gcn.wgsl (launcher: src/gpu/kernels/gcn_backward.rs):
//   gcn_act_backward        – dz = dy · act'(z), the derivative read from the saved output y
//                             (defined for none, ReLU, ReLU6 only);
//   gcn_aggregate_t_{dense,csr} – out_j = Σ_i c_ij t_i, the transpose of the forward's
//                             aggregation (c_ij = dinv_i Â_ij dinv_j, or Â_ij without normalize);
//   gcn_weight_grad         – out[a, o] = Σ_r x[r, a] t[r, o] (Xᵀ·T; column sums of T without x),
//                             one workgroup per output element, reduced in a fixed order.
// Â and dinv are the forward's (row sums of A (+ I)): Cᵀ is not C for a directed graph, so the
// dense entry walks column j of A and the CSR one walks node j's in-edges, a transposed CSR
// built on the host (in_src: the edge's source row i, in_edge: its index into the forward's
// values). t, x and out are row-major; aggregate invocations own 4 adjacent features of a node.
struct Params {
    n: u32, f: u32, graphs: u32, normalize: u32,
    self_loops: u32, has_values: u32, act: u32, rows: u32,
    f_in: u32, f_out: u32, has_x: u32, transpose_out: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> adj: array<f32>;     // dense [graphs, n, n]
@group(0) @binding(1) var<storage, read> in_ptr: array<u32>;  // CSR of Aᵀ, [n + 1]
@group(0) @binding(2) var<storage, read> in_src: array<u32>;
@group(0) @binding(3) var<storage, read> in_edge: array<u32>;
@group(0) @binding(4) var<storage, read> values: array<f32>;
@group(0) @binding(5) var<storage, read> t: array<f32>;
@group(0) @binding(6) var<storage, read> dinv: array<f32>;
@group(0) @binding(7) var<storage, read> x: array<f32>;
@group(0) @binding(8) var<storage, read_write> out: array<f32>;

const ACT_NONE: u32 = 0u;
const ACT_RELU: u32 = 4u;
const ACT_RELU6: u32 = 5u;
const WG: u32 = 64u;

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.x + wid.y * nwg.x) * WG + lid.x;
}

// t = dy, x = y, p.rows = element count.
@compute @workgroup_size(64, 1, 1)
fn gcn_act_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                    @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.rows) {
        return;
    }
    let y = x[i];
    var keep = true;
    if (p.act == ACT_RELU) {
        keep = y > 0.0;
    } else if (p.act == ACT_RELU6) {
        keep = y > 0.0 && y < 6.0;
    }
    out[i] = select(0.0, t[i], keep);
}

fn edge_weight(e: u32) -> f32 {
    if (p.has_values != 0u) {
        return values[e];
    }
    return 1.0;
}

// Features c0..c0+3 of node `node` of t (clamped to the last feature; those stores are dropped).
fn load_t4(node: u32, c0: u32) -> vec4<f32> {
    let row = node * p.f;
    let last = p.f - 1u;
    return vec4<f32>(t[row + c0], t[row + min(c0 + 1u, last)], t[row + min(c0 + 2u, last)],
                     t[row + min(c0 + 3u, last)]);
}

// The source row's dinv_i (the target's dinv_j is applied once, in finish).
fn coeff(a: f32, node_i: u32) -> f32 {
    if (p.normalize != 0u) {
        return a * dinv[node_i];
    }
    return a;
}

// Adds the self-loop term and the outer dinv_j, then stores 4 features.
fn finish(node: u32, c0: u32, sum: vec4<f32>) {
    var acc = sum;
    var dj = 1.0;
    if (p.normalize != 0u) {
        dj = dinv[node];
    }
    if (p.self_loops != 0u) {
        acc = fma(vec4<f32>(dj), load_t4(node, c0), acc);
    }
    acc = acc * dj;
    for (var u = 0u; u < 4u; u = u + 1u) {
        if (c0 + u < p.f) {
            out[node * p.f + c0 + u] = acc[u];
        }
    }
}

@compute @workgroup_size(64, 1, 1)
fn gcn_aggregate_t_dense(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                         @builtin(local_invocation_id) lid: vec3<u32>) {
    let f4 = (p.f + 3u) / 4u;
    let id = linear_id(wid, nwg, lid);
    if (id >= p.graphs * p.n * f4) {
        return;
    }
    let node = id / f4; // g * n + j
    let c0 = (id % f4) * 4u;
    let g0 = (node / p.n) * p.n; // first node of this graph
    let j = node - g0;
    var acc = vec4<f32>(0.0);
    for (var i = 0u; i < p.n; i = i + 1u) {
        let a = adj[(g0 + i) * p.n + j]; // column j: who sends to j
        if (a != 0.0) {
            acc = fma(vec4<f32>(coeff(a, g0 + i)), load_t4(g0 + i, c0), acc);
        }
    }
    finish(node, c0, acc);
}

@compute @workgroup_size(64, 1, 1)
fn gcn_aggregate_t_csr(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                       @builtin(local_invocation_id) lid: vec3<u32>) {
    let f4 = (p.f + 3u) / 4u;
    let id = linear_id(wid, nwg, lid);
    if (id >= p.n * f4) {
        return;
    }
    let j = id / f4;
    let c0 = (id % f4) * 4u;
    var acc = vec4<f32>(0.0);
    for (var q = in_ptr[j]; q < in_ptr[j + 1u]; q = q + 1u) {
        let i = in_src[q];
        acc = fma(vec4<f32>(coeff(edge_weight(in_edge[q]), i)), load_t4(i, c0), acc);
    }
    finish(j, c0, acc);
}

var<workgroup> partial: array<f32, WG>;

// x [rows, f_in] (or ones when has_x is 0), t [rows, f_out]; out [f_in, f_out], or
// [f_out, f_in] with transpose_out (a weight stored transposed gets its gradient the same way).
@compute @workgroup_size(64, 1, 1)
fn gcn_weight_grad(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_id) lid: vec3<u32>) {
    let k = wid.x + wid.y * nwg.x; // output element [a, o], the same for the whole workgroup
    let inside = k < p.f_in * p.f_out;
    let a = k / p.f_out;
    let o = k % p.f_out;
    var acc = 0.0;
    if (inside) {
        for (var r = lid.x; r < p.rows; r = r + WG) {
            var xv = 1.0;
            if (p.has_x != 0u) {
                xv = x[r * p.f_in + a];
            }
            acc = fma(xv, t[r * p.f_out + o], acc);
        }
    }
    // Fixed-shape tree: the same sum in the same order on every run.
    partial[lid.x] = acc;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s = s >> 1u) {
        if (lid.x < s) {
            partial[lid.x] = partial[lid.x] + partial[lid.x + s];
        }
        workgroupBarrier();
    }
    if (inside && lid.x == 0u) {
        out[select(a * p.f_out + o, o * p.f_in + a, p.transpose_out != 0u)] = partial[0];
    }
}
