// Normalisation over the last dim of x [rows, d]:
//   mode 0, RMSNorm (LLaMA):   y = x / sqrt(mean(x^2) + eps) * w
//   mode 1, LayerNorm (BERT):  y = (x - mean) / sqrt(var + eps) * w + b   (biased variance)
// Both accumulate s1 = sum(x - k), s2 = sum((x - k)^2) in one pass, with k = 0 for RMSNorm and
// k = the row's first element for LayerNorm (the shifted-data method: no cancellation when the
// mean is large against the spread), then write in a second pass.
//   norm_register       – one invocation per row; CPUs.
//   norm_register_vec4  – the same with vec4 loads (d a multiple of 4).
//   norm_workgroup      – GPUs: 256 threads per row, tree reduction in workgroup memory.
struct Params {
    rows: u32, d: u32, eps: f32, mode: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read> b: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(1) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> w4: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> b4: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> y4: array<vec4<f32>>;

const MODE_RMS: u32 = 0u;
const MODE_LAYER: u32 = 1u;

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>, size: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * size + lid.x;
}

// (mean, 1/sqrt(var + eps)) from the shifted sums; RMSNorm's "mean" is 0 and var is mean(x^2).
fn row_stats(k: f32, s1: f32, s2: f32) -> vec2<f32> {
    let inv_d = 1.0 / f32(p.d);
    if (p.mode == MODE_LAYER) {
        let dm = s1 * inv_d;
        let var_ = max(s2 * inv_d - dm * dm, 0.0);
        return vec2<f32>(k + dm, inverseSqrt(var_ + p.eps));
    }
    return vec2<f32>(0.0, inverseSqrt(s2 * inv_d + p.eps));
}

fn shift(base: u32) -> f32 {
    return select(0.0, x[base], p.mode == MODE_LAYER);
}

@compute @workgroup_size(64, 1, 1)
fn norm_register(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = linear_id(wid, nwg, lid, 64u);
    if (row >= p.rows) {
        return;
    }
    let base = row * p.d;
    let k = shift(base);
    var s1 = 0.0;
    var s2 = 0.0;
    for (var j = 0u; j < p.d; j = j + 1u) {
        let v = x[base + j] - k;
        s1 = s1 + v;
        s2 = fma(v, v, s2);
    }
    let st = row_stats(k, s1, s2);
    let layer = p.mode == MODE_LAYER;
    for (var j = 0u; j < p.d; j = j + 1u) {
        var o = (x[base + j] - st.x) * st.y * w[j];
        if (layer) {
            o = o + b[j];
        }
        y[base + j] = o;
    }
}

@compute @workgroup_size(64, 1, 1)
fn norm_register_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = linear_id(wid, nwg, lid, 64u);
    if (row >= p.rows) {
        return;
    }
    let d4 = p.d / 4u;
    let base4 = row * d4;
    let first = x4[base4];
    let k = select(0.0, first.x, p.mode == MODE_LAYER);
    var s1 = vec4<f32>(0.0);
    var s2 = vec4<f32>(0.0);
    for (var j = 0u; j < d4; j = j + 1u) {
        let v = x4[base4 + j] - vec4<f32>(k);
        s1 = s1 + v;
        s2 = fma(v, v, s2);
    }
    let st = row_stats(k, (s1.x + s1.y) + (s1.z + s1.w), (s2.x + s2.y) + (s2.z + s2.w));
    let layer = p.mode == MODE_LAYER;
    for (var j = 0u; j < d4; j = j + 1u) {
        var o = (x4[base4 + j] - vec4<f32>(st.x)) * st.y * w4[j];
        if (layer) {
            o = o + b4[j];
        }
        y4[base4 + j] = o;
    }
}

const WG: u32 = 256u;
var<workgroup> red1: array<f32, 256>;
var<workgroup> red2: array<f32, 256>;

@compute @workgroup_size(256, 1, 1)
fn norm_workgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_id) lid: vec3<u32>) {
    // Workgroup-uniform row so every thread reaches the barriers.
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) {
        return;
    }
    let t = lid.x;
    let base = row * p.d;
    let k = shift(base);
    var s1 = 0.0;
    var s2 = 0.0;
    for (var j = t; j < p.d; j = j + WG) {
        let v = x[base + j] - k;
        s1 = s1 + v;
        s2 = fma(v, v, s2);
    }
    red1[t] = s1;
    red2[t] = s2;
    workgroupBarrier();
    for (var stride = WG / 2u; stride > 0u; stride = stride / 2u) {
        if (t < stride) {
            red1[t] = red1[t] + red1[t + stride];
            red2[t] = red2[t] + red2[t + stride];
        }
        workgroupBarrier();
    }
    let st = row_stats(k, red1[0], red2[0]);
    let layer = p.mode == MODE_LAYER;
    for (var j = t; j < p.d; j = j + WG) {
        var o = (x[base + j] - st.x) * st.y * w[j];
        if (layer) {
            o = o + b[j];
        }
        y[base + j] = o;
    }
}

// RMSNorm backward with the weight frozen (dx only). With r = 1/sqrt(mean(x^2) + eps),
// g = w * dy and c = mean(g * x):   dx = r * (g - x * c / (mean(x^2) + eps)).
// Bindings: x (1), w (2), dy (3, the forward's bias slot), dx (4, the forward's y).
//   rms_backward_register   – one invocation per row; CPUs.
//   rms_backward_workgroup  – GPUs: 256 threads per row, tree reduction in workgroup memory.
@group(0) @binding(3) var<storage, read> dy: array<f32>;

// (r, c / (mean(x^2) + eps)) from s2 = sum(x^2) and sgx = sum(w * dy * x).
fn rms_backward_stats(s2: f32, sgx: f32) -> vec2<f32> {
    let inv_d = 1.0 / f32(p.d);
    let ms_eps = s2 * inv_d + p.eps;
    return vec2<f32>(inverseSqrt(ms_eps), sgx * inv_d / ms_eps);
}

@compute @workgroup_size(64, 1, 1)
fn rms_backward_register(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                         @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = linear_id(wid, nwg, lid, 64u);
    if (row >= p.rows) {
        return;
    }
    let base = row * p.d;
    var s2 = 0.0;
    var sgx = 0.0;
    for (var j = 0u; j < p.d; j = j + 1u) {
        let v = x[base + j];
        s2 = fma(v, v, s2);
        sgx = fma(w[j] * dy[base + j], v, sgx);
    }
    let st = rms_backward_stats(s2, sgx);
    for (var j = 0u; j < p.d; j = j + 1u) {
        y[base + j] = st.x * fma(-x[base + j], st.y, w[j] * dy[base + j]);
    }
}

@compute @workgroup_size(256, 1, 1)
fn rms_backward_workgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                          @builtin(local_invocation_id) lid: vec3<u32>) {
    // Workgroup-uniform row so every thread reaches the barriers.
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) {
        return;
    }
    let t = lid.x;
    let base = row * p.d;
    var s2 = 0.0;
    var sgx = 0.0;
    for (var j = t; j < p.d; j = j + WG) {
        let v = x[base + j];
        s2 = fma(v, v, s2);
        sgx = fma(w[j] * dy[base + j], v, sgx);
    }
    red1[t] = s2;
    red2[t] = sgx;
    workgroupBarrier();
    for (var stride = WG / 2u; stride > 0u; stride = stride / 2u) {
        if (t < stride) {
            red1[t] = red1[t] + red1[t + stride];
            red2[t] = red2[t] + red2[t + stride];
        }
        workgroupBarrier();
    }
    let st = rms_backward_stats(red1[0], red2[0]);
    for (var j = t; j < p.d; j = j + WG) {
        y[base + j] = st.x * fma(-x[base + j], st.y, w[j] * dy[base + j]);
    }
}
