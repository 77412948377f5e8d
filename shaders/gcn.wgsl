// Graph propagation for the topology-map encoder, dense [graphs, n, n] or CSR adjacency:
//   gcn_degree_{dense,csr}    – dinv_i = (Σ_j Â_ij)^-1/2 with Â = A (+ I), 0 when the degree is <= 0;
//   gcn_aggregate_{dense,csr} – out_i = act(base_i + bias + Σ_j c_ij t_j) with
//                               c_ij = dinv_i Â_ij dinv_j (normalize) or Â_ij (plain neighbour sum).
// Entry (i, j) of A weights node j's message to node i (row i lists i's neighbours). Â adds
// exactly 1 to every diagonal entry when self_loops is set (Kipf & Welling's A + I), on top of
// any diagonal A already has. CSR columns >= n are skipped (the host cannot check them).
// Every entry point has the same bindings (unused ones get a stand-in tensor); t, base and out
// are [graphs, n, f] row-major; each aggregate invocation owns 4 adjacent features of a node.
struct Params {
    n: u32, f: u32, graphs: u32, normalize: u32,
    self_loops: u32, has_values: u32, has_base: u32, has_bias: u32,
    act: u32, _pad0: u32, _pad1: u32, _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> adj: array<f32>;      // dense entries
@group(0) @binding(1) var<storage, read> row_ptr: array<u32>;  // CSR entries
@group(0) @binding(2) var<storage, read> col_idx: array<u32>;
@group(0) @binding(3) var<storage, read> values: array<f32>;
@group(0) @binding(4) var<storage, read> t: array<f32>;
@group(0) @binding(5) var<storage, read> dinv: array<f32>;
@group(0) @binding(6) var<storage, read> base: array<f32>;
@group(0) @binding(7) var<storage, read> bias: array<f32>;
@group(0) @binding(8) var<storage, read_write> out: array<f32>;

{{ACTIVATIONS}}

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.x + wid.y * nwg.x) * 64u + lid.x;
}

fn inv_sqrt_degree(deg: f32) -> f32 {
    if (deg > 0.0) {
        return inverseSqrt(deg);
    }
    return 0.0;
}

fn edge_weight(e: u32) -> f32 {
    if (p.has_values != 0u) {
        return values[e];
    }
    return 1.0;
}

@compute @workgroup_size(64, 1, 1)
fn gcn_degree_dense(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                    @builtin(local_invocation_id) lid: vec3<u32>) {
    let node = linear_id(wid, nwg, lid); // g * n + i
    if (node >= p.graphs * p.n) {
        return;
    }
    var deg = f32(p.self_loops);
    let row = node * p.n;
    for (var j = 0u; j < p.n; j = j + 1u) {
        deg = deg + adj[row + j];
    }
    out[node] = inv_sqrt_degree(deg);
}

@compute @workgroup_size(64, 1, 1)
fn gcn_degree_csr(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.n) {
        return;
    }
    var deg = f32(p.self_loops);
    for (var e = row_ptr[i]; e < row_ptr[i + 1u]; e = e + 1u) {
        if (col_idx[e] < p.n) {
            deg = deg + edge_weight(e);
        }
    }
    out[i] = inv_sqrt_degree(deg);
}

// Features c0..c0+3 of node `node` of t (clamped to the last feature; those stores are dropped).
fn load_t4(node: u32, c0: u32) -> vec4<f32> {
    let row = node * p.f;
    let last = p.f - 1u;
    return vec4<f32>(t[row + c0], t[row + min(c0 + 1u, last)], t[row + min(c0 + 2u, last)],
                     t[row + min(c0 + 3u, last)]);
}

fn coeff(a: f32, node_j: u32) -> f32 {
    if (p.normalize != 0u) {
        return a * dinv[node_j];
    }
    return a;
}

// Adds the self-loop term, the outer dinv_i, base and bias, then stores 4 features.
fn finish(node: u32, c0: u32, sum: vec4<f32>) {
    var acc = sum;
    var di = 1.0;
    if (p.normalize != 0u) {
        di = dinv[node];
    }
    if (p.self_loops != 0u) {
        acc = fma(vec4<f32>(di), load_t4(node, c0), acc);
    }
    acc = acc * di;
    for (var u = 0u; u < 4u; u = u + 1u) {
        let c = c0 + u;
        if (c < p.f) {
            var x = acc[u];
            if (p.has_base != 0u) {
                x = x + base[node * p.f + c];
            }
            if (p.has_bias != 0u) {
                x = x + bias[c];
            }
            out[node * p.f + c] = activate(x, p.act);
        }
    }
}

@compute @workgroup_size(64, 1, 1)
fn gcn_aggregate_dense(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                       @builtin(local_invocation_id) lid: vec3<u32>) {
    let f4 = (p.f + 3u) / 4u;
    let id = linear_id(wid, nwg, lid);
    if (id >= p.graphs * p.n * f4) {
        return;
    }
    let node = id / f4; // g * n + i
    let c0 = (id % f4) * 4u;
    let g0 = (node / p.n) * p.n; // first node of this graph
    let row = node * p.n;
    var acc = vec4<f32>(0.0);
    for (var j = 0u; j < p.n; j = j + 1u) {
        let a = adj[row + j];
        if (a != 0.0) {
            acc = fma(vec4<f32>(coeff(a, g0 + j)), load_t4(g0 + j, c0), acc);
        }
    }
    finish(node, c0, acc);
}

@compute @workgroup_size(64, 1, 1)
fn gcn_aggregate_csr(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                     @builtin(local_invocation_id) lid: vec3<u32>) {
    let f4 = (p.f + 3u) / 4u;
    let id = linear_id(wid, nwg, lid);
    if (id >= p.n * f4) {
        return;
    }
    let i = id / f4;
    let c0 = (id % f4) * 4u;
    var acc = vec4<f32>(0.0);
    for (var e = row_ptr[i]; e < row_ptr[i + 1u]; e = e + 1u) {
        let j = col_idx[e];
        if (j < p.n) {
            acc = fma(vec4<f32>(coeff(edge_weight(e), j)), load_t4(j, c0), acc);
        }
    }
    finish(i, c0, acc);
}
