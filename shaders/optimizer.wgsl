// Optimizer kernels over flat f32 tensors (src/gpu/kernels/optimizer.rs); the *_vec4 twins run
// when the element count is a multiple of 4 (lavapipe pays per load instruction, not per byte).
//   sumsq_partial: partials[offset + g] = Σ x² over chunk g of one tensor (fixed tree order)
//   sumsq_final:   out[0] = Σ partials[0..count] in one workgroup (fixed order)
//   adamw:         one torch.optim.AdamW step in place, the clip factor read from sumsq[0]
//   fill_zero:     t = 0
//   add_scaled:    y += s·x
// Each entry uses only its own bindings; the launcher's KernelSpec lists them in order.
struct Params {
    n: u32, offset: u32, groups: u32, has_clip: u32,
    beta1: f32, one_minus_beta1: f32, beta2: f32, one_minus_beta2: f32,
    decay: f32, step_size: f32, bias2_sqrt: f32, eps: f32,
    max_norm: f32, scale: f32, clip_eps: f32, pad: u32,
}

@group(0) @binding(0) var<uniform> p: Params;

// sumsq_partial / sumsq_final / add_scaled: 1 src (read), 2 dst (read_write).
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(1) var<storage, read> src4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst4: array<vec4<f32>>;

// adamw: 1 grad, 2 sumsq (read), 3 param, 4 m, 5 v (read_write).
@group(0) @binding(1) var<storage, read> grad: array<f32>;
@group(0) @binding(1) var<storage, read> grad4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> sumsq: array<f32>;
@group(0) @binding(3) var<storage, read_write> param: array<f32>;
@group(0) @binding(3) var<storage, read_write> param4: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> m1: array<f32>;
@group(0) @binding(4) var<storage, read_write> m14: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> m2: array<f32>;
@group(0) @binding(5) var<storage, read_write> m24: array<vec4<f32>>;

// fill_zero: 1 t (read_write).
@group(0) @binding(1) var<storage, read_write> zeroed: array<f32>;
@group(0) @binding(1) var<storage, read_write> zeroed4: array<vec4<f32>>;

const WG: u32 = 256u;
// Elements (or vec4s) per thread in sumsq_partial: a chunk is WG * PER_THREAD.
const PER_THREAD: u32 = 16u;
var<workgroup> red: array<f32, 256>;

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>, size: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * size + lid.x;
}

// Tree sum of red[0..WG] into red[0]; every thread of the workgroup must call it.
fn reduce_workgroup(t: u32, s: f32) {
    red[t] = s;
    workgroupBarrier();
    for (var stride = WG / 2u; stride > 0u; stride = stride / 2u) {
        if (t < stride) {
            red[t] = red[t] + red[t + stride];
        }
        workgroupBarrier();
    }
}

// n in elements; one workgroup per chunk, strided so neighbouring threads load neighbours.
@compute @workgroup_size(256, 1, 1)
fn sumsq_partial(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_id) lid: vec3<u32>) {
    // Workgroup-uniform, so every thread reaches the barriers.
    let g = wid.x + wid.y * nwg.x;
    if (g >= p.groups) {
        return;
    }
    let t = lid.x;
    let base = g * WG * PER_THREAD;
    var s = 0.0;
    for (var j = 0u; j < PER_THREAD; j = j + 1u) {
        let i = base + j * WG + t;
        if (i < p.n) {
            let x = src[i];
            s = fma(x, x, s);
        }
    }
    reduce_workgroup(t, s);
    if (t == 0u) {
        dst[p.offset + g] = red[0];
    }
}

// n in vec4 units.
@compute @workgroup_size(256, 1, 1)
fn sumsq_partial_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(local_invocation_id) lid: vec3<u32>) {
    let g = wid.x + wid.y * nwg.x;
    if (g >= p.groups) {
        return;
    }
    let t = lid.x;
    let base = g * WG * PER_THREAD;
    var s = 0.0;
    for (var j = 0u; j < PER_THREAD; j = j + 1u) {
        let i = base + j * WG + t;
        if (i < p.n) {
            let x = src4[i];
            s = s + dot(x, x);
        }
    }
    reduce_workgroup(t, s);
    if (t == 0u) {
        dst[p.offset + g] = red[0];
    }
}

// n = the number of partials; one workgroup. Kahan-compensated per thread: with hundreds of
// tensors of millions of elements each thread adds a few hundred partials.
@compute @workgroup_size(256, 1, 1)
fn sumsq_final(@builtin(local_invocation_id) lid: vec3<u32>) {
    let t = lid.x;
    var s = 0.0;
    var c = 0.0;
    for (var i = t; i < p.n; i = i + WG) {
        let y = src[i] - c;
        let u = s + y;
        c = (u - s) - y;
        s = u;
    }
    reduce_workgroup(t, s);
    if (t == 0u) {
        dst[0] = red[0];
    }
}

// clip_grad_norm_'s factor: min(1, max_norm / (‖g‖ + 1e-6)), clip_eps = 1e-6.
fn clip_factor() -> f32 {
    if (p.has_clip == 0u) {
        return 1.0;
    }
    return min(1.0, p.max_norm / (sqrt(sumsq[0]) + p.clip_eps));
}

struct Moments {
    param: vec4<f32>,
    m: vec4<f32>,
    v: vec4<f32>,
}

// torch's _single_tensor_adamw in its order: decay, moments, then p -= step_size·m/denom
// with denom = sqrt(v)/sqrt(1-β2^t) + eps and step_size = lr/(1-β1^t) from the host (f64).
fn adamw_update(param_in: vec4<f32>, g_in: vec4<f32>, m_in: vec4<f32>, v_in: vec4<f32>,
                clip: f32) -> Moments {
    let g = g_in * clip;
    let m = p.beta1 * m_in + p.one_minus_beta1 * g;
    let v = p.beta2 * v_in + p.one_minus_beta2 * g * g;
    let decayed = param_in * p.decay;
    let denom = sqrt(v) / p.bias2_sqrt + p.eps;
    return Moments(decayed - p.step_size * (m / denom), m, v);
}

// The scalar entry runs the vec4 math on lane x so the formula exists once.
@compute @workgroup_size(64, 1, 1)
fn adamw(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid, 64u);
    if (i >= p.n) {
        return;
    }
    let r = adamw_update(vec4<f32>(param[i]), vec4<f32>(grad[i]), vec4<f32>(m1[i]),
                         vec4<f32>(m2[i]), clip_factor());
    param[i] = r.param.x;
    m1[i] = r.m.x;
    m2[i] = r.v.x;
}

// n in vec4 units.
@compute @workgroup_size(64, 1, 1)
fn adamw_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid, 64u);
    if (i >= p.n) {
        return;
    }
    let r = adamw_update(param4[i], grad4[i], m14[i], m24[i], clip_factor());
    param4[i] = r.param;
    m14[i] = r.m;
    m24[i] = r.v;
}

@compute @workgroup_size(64, 1, 1)
fn fill_zero(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid, 64u);
    if (i < p.n) {
        zeroed[i] = 0.0;
    }
}

@compute @workgroup_size(64, 1, 1)
fn fill_zero_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid, 64u);
    if (i < p.n) {
        zeroed4[i] = vec4<f32>(0.0);
    }
}

@compute @workgroup_size(64, 1, 1)
fn add_scaled(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid, 64u);
    if (i < p.n) {
        dst[i] = fma(p.scale, src[i], dst[i]);
    }
}

@compute @workgroup_size(64, 1, 1)
fn add_scaled_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid, 64u);
    if (i < p.n) {
        dst4[i] = fma(vec4<f32>(p.scale), src4[i], dst4[i]);
    }
}
