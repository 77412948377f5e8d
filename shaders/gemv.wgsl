// One-row products y = act(x · B + bias) for decode steps, where a tiled matmul would waste
// all but one row of its tile. Same Params and B addressing as matmul.wgsl (m = 1, batch = 1).
//   gemv_rows           – B transposed [n, k]: each invocation owns 4 outputs (any dtype).
//   gemv_rows_vec4      – the same with vec4 loads (f32 B, k a multiple of 4).
//   gemv_cols           – B [k, n]: each invocation owns 4 adjacent columns.
//   gemv_rows_workgroup – GPUs, B transposed: 64 threads share one output and reduce.
struct Params {
    m: u32, n: u32, k: u32, batch: u32,
    a_batch: u32, b_batch: u32, b_stride_k: u32, b_stride_n: u32,
    has_bias: u32, act: u32, _pad0: u32, _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<{{B_WORD}}>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(1) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b4: array<vec4<f32>>;

{{ACTIVATIONS}}

fn load_b(i: u32) -> f32 {
    {{B_LOAD}}
}

fn put(col: u32, v: f32) {
    if (col < p.n) {
        var r = v;
        if (p.has_bias != 0u) {
            r = r + bias[col];
        }
        y[col] = activate(r, p.act);
    }
}

fn put4(col0: u32, v: vec4<f32>) {
    put(col0, v.x);
    put(col0 + 1u, v.y);
    put(col0 + 2u, v.z);
    put(col0 + 3u, v.w);
}

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>, size: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * size + lid.x;
}

@compute @workgroup_size(64, 1, 1)
fn gemv_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let col0 = linear_id(wid, nwg, lid, 64u) * 4u;
    if (col0 >= p.n) {
        return;
    }
    let last = p.n - 1u;
    let r0 = min(col0, last) * p.k;
    let r1 = min(col0 + 1u, last) * p.k;
    let r2 = min(col0 + 2u, last) * p.k;
    let r3 = min(col0 + 3u, last) * p.k;
    var acc = vec4<f32>(0.0);
    for (var kk = 0u; kk < p.k; kk = kk + 1u) {
        let bv = vec4<f32>(load_b(r0 + kk), load_b(r1 + kk), load_b(r2 + kk), load_b(r3 + kk));
        acc = fma(vec4<f32>(x[kk]), bv, acc);
    }
    put4(col0, acc);
}

@compute @workgroup_size(64, 1, 1)
fn gemv_rows_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_id) lid: vec3<u32>) {
    let col0 = linear_id(wid, nwg, lid, 64u) * 4u;
    if (col0 >= p.n) {
        return;
    }
    let k4 = p.k / 4u;
    let last = p.n - 1u;
    let r0 = min(col0, last) * k4;
    let r1 = min(col0 + 1u, last) * k4;
    let r2 = min(col0 + 2u, last) * k4;
    let r3 = min(col0 + 3u, last) * k4;
    var acc = vec4<f32>(0.0);
    for (var kb = 0u; kb < k4; kb = kb + 1u) {
        let xv = x4[kb];
        acc = acc + vec4<f32>(dot(xv, b4[r0 + kb]), dot(xv, b4[r1 + kb]), dot(xv, b4[r2 + kb]), dot(xv, b4[r3 + kb]));
    }
    put4(col0, acc);
}

@compute @workgroup_size(64, 1, 1)
fn gemv_cols(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let col0 = linear_id(wid, nwg, lid, 64u) * 4u;
    if (col0 >= p.n) {
        return;
    }
    let last = p.n - 1u;
    let c0 = min(col0, last);
    let c1 = min(col0 + 1u, last);
    let c2 = min(col0 + 2u, last);
    let c3 = min(col0 + 3u, last);
    var acc = vec4<f32>(0.0);
    for (var kk = 0u; kk < p.k; kk = kk + 1u) {
        let row = kk * p.n;
        let bv = vec4<f32>(load_b(row + c0), load_b(row + c1), load_b(row + c2), load_b(row + c3));
        acc = fma(vec4<f32>(x[kk]), bv, acc);
    }
    put4(col0, acc);
}

var<workgroup> partial: array<f32, 64>;

@compute @workgroup_size(64, 1, 1)
fn gemv_rows_workgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                       @builtin(local_invocation_id) lid: vec3<u32>) {
    // Workgroup-uniform column so every thread reaches the barriers.
    let col = wid.x + wid.y * nwg.x;
    let row = min(col, p.n - 1u) * p.k;
    var sum = 0.0;
    for (var kk = lid.x; kk < p.k; kk = kk + 64u) {
        sum = fma(x[kk], load_b(row + kk), sum);
    }
    partial[lid.x] = sum;
    workgroupBarrier();
    for (var stride = 32u; stride > 0u; stride = stride / 2u) {
        if (lid.x < stride) {
            partial[lid.x] = partial[lid.x] + partial[lid.x + stride];
        }
        workgroupBarrier();
    }
    if (lid.x == 0u) {
        put(col, partial[0]);
    }
}
