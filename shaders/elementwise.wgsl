// Elementwise ops over flat f32 tensors; every entry has a vec4 twin the launcher picks when
// the sizes are multiples of 4 (lavapipe pays per load instruction, not per byte).
//   binary:  y[i] = a[i] op b[i % b_len]   (op 0 add, 1 mul; b_len = n, or d to broadcast a row)
//   unary:   y[i] = act(scale * x[i])      (scale alone, or an activation)
//   swiglu:  y[r, c] = silu(g[r * stride + c]) * u[r * stride + up_offset + c], c < d
//            (two [rows, d] tensors: stride d, offset 0; one [rows, 2d] tensor: stride 2d, offset d)
struct Params {
    n: u32, b_len: u32, op: u32, act: u32,
    scale: f32, d: u32, stride: u32, up_offset: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@group(0) @binding(1) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b4: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> y4: array<vec4<f32>>;

{{ACTIVATIONS}}

const OP_ADD: u32 = 0u;

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.x + wid.y * nwg.x) * 64u + lid.x;
}

fn silu(v: f32) -> f32 {
    return v / (1.0 + exp(-v));
}

@compute @workgroup_size(64, 1, 1)
fn binary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.n) {
        return;
    }
    let u = a[i];
    let v = b[i % p.b_len];
    y[i] = select(u * v, u + v, p.op == OP_ADD);
}

// n and b_len in vec4 units.
@compute @workgroup_size(64, 1, 1)
fn binary_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.n) {
        return;
    }
    let u = a4[i];
    let v = b4[i % p.b_len];
    y4[i] = select(u * v, u + v, p.op == OP_ADD);
}

@compute @workgroup_size(64, 1, 1)
fn unary(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.n) {
        return;
    }
    y[i] = activate(p.scale * a[i], p.act);
}

@compute @workgroup_size(64, 1, 1)
fn unary_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.n) {
        return;
    }
    let v = p.scale * a4[i];
    y4[i] = vec4<f32>(activate(v.x, p.act), activate(v.y, p.act), activate(v.z, p.act), activate(v.w, p.act));
}

// n = rows * d outputs.
@compute @workgroup_size(64, 1, 1)
fn swiglu(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.n) {
        return;
    }
    let row = i / p.d;
    let col = i % p.d;
    let g = a[row * p.stride + col];
    let u = b[row * p.stride + p.up_offset + col];
    y[i] = silu(g) * u;
}

// n, d, stride and up_offset in vec4 units.
@compute @workgroup_size(64, 1, 1)
fn swiglu_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.n) {
        return;
    }
    let row = i / p.d;
    let col = i % p.d;
    let g = a4[row * p.stride + col];
    let u = b4[row * p.stride + p.up_offset + col];
    y4[i] = g / (vec4<f32>(1.0) + exp(-g)) * u;
}
