// Elementwise ops over flat f32 tensors; every entry has a vec4 twin the launcher picks when
// the sizes are multiples of 4 (lavapipe pays per load instruction, not per byte).
//   binary:  y[i] = a[i] op b[i % b_len]   (op 0 add, 1 mul; b_len = n, or d to broadcast a row)
//   unary:   y[i] = act(scale * x[i])      (scale alone, or an activation)
//   swiglu:  y[r, c] = silu(g[r * stride + c]) * u[r * stride + up_offset + c], c < d
//            (two [rows, d] tensors: stride d, offset 0; one [rows, 2d] tensor: stride 2d, offset d)
//   swiglu_backward:  with s = sigmoid(g): d_up = dy * g * s, d_gate = dy * u * s * (1 + g (1 - s))
//                     (gate a, up b, d_gate y, d_up at 4, dy at 5; two [n] tensors, no fusion)
//   squared_error:    d = a - b written to y, loss[0] = 0.5 * sum(d^2) by one workgroup
//   unary_backward:   y[i] = b[i] * act'(a[i])  (x at a, dy at b: the activation's backward)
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
// The backward and loss entries' extra bindings (each keeps one access mode in the file).
@group(0) @binding(4) var<storage, read_write> y2: array<f32>;
@group(0) @binding(5) var<storage, read> dy: array<f32>;
@group(0) @binding(4) var<storage, read_write> y24: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> dy4: array<vec4<f32>>;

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

// n elements. exp(-g) overflows to inf for g < -88, giving s = 0 and both gradients 0 (their
// true size is below f32's range there); for large g, s rounds to 1 and 1 - s to 0, as it should.
@compute @workgroup_size(64, 1, 1)
fn swiglu_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.n) {
        return;
    }
    let g = a[i];
    let s = 1.0 / (1.0 + exp(-g));
    let d = dy[i];
    y[i] = d * b[i] * s * fma(g, 1.0 - s, 1.0);
    y2[i] = d * g * s;
}

@compute @workgroup_size(64, 1, 1)
fn unary_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.n) {
        return;
    }
    y[i] = b[i] * activate_grad(a[i], p.act);
}

// n in vec4 units.
@compute @workgroup_size(64, 1, 1)
fn swiglu_backward_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                        @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.n) {
        return;
    }
    let g = a4[i];
    let one = vec4<f32>(1.0);
    let s = one / (one + exp(-g));
    let d = dy4[i];
    y4[i] = d * b4[i] * s * fma(g, one - s, one);
    y24[i] = d * g * s;
}

const SE_WG: u32 = 256u;
var<workgroup> se_partial: array<f32, 256>;

// One workgroup for the whole tensor: a fixed split (thread t sums i = t mod 256) and a fixed
// tree, so the loss is bit-identical run to run (no atomics). y2 is loss [1].
@compute @workgroup_size(256, 1, 1)
fn squared_error(@builtin(local_invocation_id) lid: vec3<u32>) {
    let t = lid.x;
    var sum = 0.0;
    for (var i = t; i < p.n; i = i + SE_WG) {
        let d = a[i] - b[i];
        y[i] = d;
        sum = fma(d, d, sum);
    }
    se_partial[t] = sum;
    workgroupBarrier();
    for (var stride = SE_WG / 2u; stride > 0u; stride = stride / 2u) {
        if (t < stride) {
            se_partial[t] = se_partial[t] + se_partial[t + stride];
        }
        workgroupBarrier();
    }
    if (t == 0u) {
        y2[0] = 0.5 * se_partial[0];
    }
}
