// NavAgent's map loss through an inner-product adjacency decoder (see
// src/gpu/kernels/map_decoder.rs): the node embeddings z [nodes, d] of several maps stacked
// row-wise (map b owns rows offsets[b]..offsets[b+1]); for i ≠ j in one map
//   p_ij = sigmoid(s · z_i·z_j),  e_ij = p_ij − c_ij,  c_ij = 1 when j is in row i of the target CSR,
//   loss = Σ_b w_b Σ_{i≠j} e_ij²,  w_b = weight / (n_b (n_b − 1)).
// One invocation per node i writes its row's share of the loss and the whole dL/dz_i: s_ij is
// symmetric, so (i, j) and (j, i) both reach z_i and
//   dL/dz_i = Σ_j 2 w_b (e_ij + e_ji) p_ij (1 − p_ij) s z_j   (e_ij = e_ji for a symmetric target).
// DIM is the embedding width d (a launcher constant: the gradient row lives in registers).
struct Params { nodes: u32, d: u32, scale: f32, weight: f32 }

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> z: array<f32>;
@group(0) @binding(2) var<storage, read> map_of: array<u32>;
@group(0) @binding(3) var<storage, read> offsets: array<u32>;
@group(0) @binding(4) var<storage, read> row_ptr: array<u32>;
@group(0) @binding(5) var<storage, read> col: array<u32>;
@group(0) @binding(6) var<storage, read_write> row_loss: array<f32>;
@group(0) @binding(7) var<storage, read_write> d_z: array<f32>;

const DIM: u32 = {{DIM}}u;

fn is_target(i: u32, j: u32) -> bool {
    for (var e = row_ptr[i]; e < row_ptr[i + 1u]; e = e + 1u) {
        if (col[e] == j) {
            return true;
        }
    }
    return false;
}

@compute @workgroup_size(64, 1, 1)
fn adjacency_loss(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = (wid.x + wid.y * nwg.x) * 64u + lid.x;
    if (i >= p.nodes) {
        return;
    }
    let b = map_of[i];
    let lo = offsets[b];
    let hi = offsets[b + 1u];
    let n = hi - lo;
    var grad: array<f32, DIM>;
    for (var k = 0u; k < DIM; k = k + 1u) {
        grad[k] = 0.0;
    }
    var loss = 0.0;
    if (n > 1u) {
        let w = p.weight / f32(n * (n - 1u));
        for (var j = lo; j < hi; j = j + 1u) {
            if (j == i) {
                continue;
            }
            var dot = 0.0;
            for (var k = 0u; k < DIM; k = k + 1u) {
                dot = fma(z[i * DIM + k], z[j * DIM + k], dot);
            }
            // exp overflows to inf for very negative logits: pr = 0 then, as it should be.
            let pr = 1.0 / (1.0 + exp(-p.scale * dot));
            let e = pr - select(0.0, 1.0, is_target(i, j));
            let e_back = pr - select(0.0, 1.0, is_target(j, i));
            loss = fma(e, e, loss);
            let g = 2.0 * w * (e + e_back) * pr * (1.0 - pr) * p.scale;
            for (var k = 0u; k < DIM; k = k + 1u) {
                grad[k] = fma(g, z[j * DIM + k], grad[k]);
            }
        }
        loss = loss * w;
    }
    row_loss[i] = loss;
    for (var k = 0u; k < DIM; k = k + 1u) {
        d_z[i * DIM + k] = grad[k];
    }
}
