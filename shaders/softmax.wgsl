// Row-wise softmax y[i, j] = exp(l_ij - max_j l) / sum_j exp(l_ij - max_j l), with the logit
//   l_ij = scale * x[i, j] + mask[mask_row(i), j],   mask_row(i) = (i / mask_group) % mask_rows.
// An element is masked when the causal rule drops it (j > i % causal_rows + causal_offset) or
// its logit is at or below MASKED (-inf, f32::MIN, ...). Masked elements are never exponentiated,
// so no inf - inf arithmetic happens; a row with every element masked is written as zeros.
//   softmax_register       – one invocation per row, two passes (online max+sum, write); CPUs.
//   softmax_register_vec4  – the same with vec4 loads (cols a multiple of 4).
//   softmax_workgroup      – GPUs: 256 threads per row, tree reductions in workgroup memory.
// Softmax cross-entropy at selected rows (x = logits [rows, cols], no scale or mask), one
// workgroup per row with strided max/sum reductions: for target t and row weight w,
//   loss[row] = w * ((m - x_t) + log(s)),  d[row, j] = w * (exp(x_j - m) / s - (j == t)),
// m the row max and s = sum exp(x_j - m). (m - x_t) first: exact for nearby values, so a large
// common offset of the logits costs nothing. A row of weight 0 writes zeros; a target >= cols
// (only a device-side target can be) writes a NaN loss, so it is seen, and a zero gradient, so
// it corrupts nothing.
//   cross_entropy_register   – 64 threads per row; CPUs (fewer barrier rounds).
//   cross_entropy_workgroup  – GPUs: 256 threads per row.
struct Params {
    rows: u32, cols: u32, mask_rows: u32, mask_group: u32,
    has_mask: u32, causal: u32, causal_rows: u32, causal_offset: u32,
    scale: f32, _pad0: u32, _pad1: u32, _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> mask: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
// The vec4 variant reads and writes the same buffers four floats at a time.
@group(0) @binding(1) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> mask4: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> y4: array<vec4<f32>>;

// Logits at or below this count as masked (documented in kernels/softmax.rs).
const MASKED: f32 = -1.0e30;

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>, size: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * size + lid.x;
}

// Columns [0, valid_cols) may be unmasked; the causal rule drops the rest.
fn valid_cols(row: u32) -> u32 {
    if (p.causal == 0u) {
        return p.cols;
    }
    return min(p.cols, row % p.causal_rows + p.causal_offset + 1u);
}

fn mask_base(row: u32) -> u32 {
    return ((row / p.mask_group) % p.mask_rows) * p.cols;
}

fn logit(v: f32, mask_index: u32) -> f32 {
    var l = v * p.scale;
    if (p.has_mask != 0u) {
        l = l + mask[mask_index];
    }
    return l;
}

fn logit4(v: vec4<f32>, mask_index4: u32, col0: u32, n: u32) -> vec4<f32> {
    var l = v * p.scale;
    if (p.has_mask != 0u) {
        l = l + mask4[mask_index4];
    }
    let cols = vec4<u32>(col0, col0 + 1u, col0 + 2u, col0 + 3u);
    let keep = (cols < vec4<u32>(n)) & (l > vec4<f32>(MASKED));
    return select(vec4<f32>(MASKED), l, keep);
}

@compute @workgroup_size(64, 1, 1)
fn softmax_register(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                    @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = linear_id(wid, nwg, lid, 64u);
    if (row >= p.rows) {
        return;
    }
    let base = row * p.cols;
    let mbase = mask_base(row);
    let n = valid_cols(row);
    // Online max and sum: s is the sum of exp(l - m) over the unmasked logits seen so far.
    var m = MASKED;
    var s = 0.0;
    for (var j = 0u; j < n; j = j + 1u) {
        let l = logit(x[base + j], mbase + j);
        if (l > MASKED) {
            let m_new = max(m, l);
            s = s * exp(m - m_new) + exp(l - m_new);
            m = m_new;
        }
    }
    let inv = select(0.0, 1.0 / s, s > 0.0);
    for (var j = 0u; j < p.cols; j = j + 1u) {
        let l = logit(x[base + j], mbase + j);
        y[base + j] = select(0.0, exp(l - m) * inv, j < n && l > MASKED);
    }
}

@compute @workgroup_size(64, 1, 1)
fn softmax_register_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                         @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = linear_id(wid, nwg, lid, 64u);
    if (row >= p.rows) {
        return;
    }
    let cols4 = p.cols / 4u;
    let base4 = row * cols4;
    let mbase4 = mask_base(row) / 4u;
    let n = valid_cols(row);
    let n4 = (n + 3u) / 4u;
    var m = MASKED;
    var s = 0.0;
    for (var jb = 0u; jb < n4; jb = jb + 1u) {
        let l = logit4(x4[base4 + jb], mbase4 + jb, jb * 4u, n);
        let lm = max(max(l.x, l.y), max(l.z, l.w));
        if (lm > MASKED) {
            let m_new = max(m, lm);
            let e = select(vec4<f32>(0.0), exp(l - vec4<f32>(m_new)), l > vec4<f32>(MASKED));
            s = s * exp(m - m_new) + (e.x + e.y) + (e.z + e.w);
            m = m_new;
        }
    }
    let inv = select(0.0, 1.0 / s, s > 0.0);
    for (var jb = 0u; jb < cols4; jb = jb + 1u) {
        let l = logit4(x4[base4 + jb], mbase4 + jb, jb * 4u, n);
        y4[base4 + jb] = select(vec4<f32>(0.0), exp(l - vec4<f32>(m)) * inv, l > vec4<f32>(MASKED));
    }
}

const WG: u32 = 256u;
var<workgroup> red_m: array<f32, 256>;
var<workgroup> red_s: array<f32, 256>;

@compute @workgroup_size(256, 1, 1)
fn softmax_workgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                     @builtin(local_invocation_id) lid: vec3<u32>) {
    // Workgroup-uniform row so every thread reaches the barriers.
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) {
        return;
    }
    let t = lid.x;
    let base = row * p.cols;
    let mbase = mask_base(row);
    let n = valid_cols(row);
    var m = MASKED;
    var s = 0.0;
    for (var j = t; j < n; j = j + WG) {
        let l = logit(x[base + j], mbase + j);
        if (l > MASKED) {
            let m_new = max(m, l);
            s = s * exp(m - m_new) + exp(l - m_new);
            m = m_new;
        }
    }
    red_m[t] = m;
    red_s[t] = s;
    workgroupBarrier();
    // Merge (max, sum) pairs: both sums are rescaled to the larger max.
    for (var stride = WG / 2u; stride > 0u; stride = stride / 2u) {
        if (t < stride) {
            let m1 = red_m[t];
            let m2 = red_m[t + stride];
            let mm = max(m1, m2);
            red_s[t] = red_s[t] * exp(m1 - mm) + red_s[t + stride] * exp(m2 - mm);
            red_m[t] = mm;
        }
        workgroupBarrier();
    }
    let row_m = red_m[0];
    let row_s = red_s[0];
    let inv = select(0.0, 1.0 / row_s, row_s > 0.0);
    for (var j = t; j < p.cols; j = j + WG) {
        let l = logit(x[base + j], mbase + j);
        y[base + j] = select(0.0, exp(l - row_m) * inv, j < n && l > MASKED);
    }
}

// Cross-entropy bindings: logits x (1), targets (2), d_logits y (3), row_weight (4), loss (5).
@group(0) @binding(2) var<storage, read> targets: array<u32>;
@group(0) @binding(4) var<storage, read> row_weight: array<f32>;
@group(0) @binding(5) var<storage, read_write> loss: array<f32>;

// One row with `wg` threads of the workgroup (wg <= WG, a power of two).
fn cross_entropy_row(row: u32, t: u32, wg: u32) {
    let base = row * p.cols;
    var m = MASKED;
    var s = 0.0;
    for (var j = t; j < p.cols; j = j + wg) {
        let l = x[base + j];
        let m_new = max(m, l);
        s = s * exp(m - m_new) + exp(l - m_new);
        m = m_new;
    }
    red_m[t] = m;
    red_s[t] = s;
    workgroupBarrier();
    // Constant bounds keep the barriers in uniform control flow; strides >= wg merge nothing.
    for (var stride = WG / 2u; stride > 0u; stride = stride / 2u) {
        if (t < stride && stride < wg) {
            let m1 = red_m[t];
            let m2 = red_m[t + stride];
            let mm = max(m1, m2);
            red_s[t] = red_s[t] * exp(m1 - mm) + red_s[t + stride] * exp(m2 - mm);
            red_m[t] = mm;
        }
        workgroupBarrier();
    }
    let row_m = red_m[0];
    let row_s = red_s[0];
    let tgt = targets[row];
    let w = row_weight[row];
    let live = tgt < p.cols && w != 0.0;
    let inv = 1.0 / row_s;
    for (var j = t; j < p.cols; j = j + wg) {
        let q = exp(x[base + j] - row_m) * inv - select(0.0, 1.0, j == tgt);
        y[base + j] = select(0.0, w * q, live);
    }
    if (t == 0u) {
        let x_t = x[base + min(tgt, p.cols - 1u)];
        let l = select(0.0, w * ((row_m - x_t) + log(row_s)), w != 0.0);
        var nan_bits = 0x7fc00000u;
        loss[row] = select(bitcast<f32>(nan_bits), l, tgt < p.cols);
    }
}

@compute @workgroup_size(64, 1, 1)
fn cross_entropy_register(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                          @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = wid.x + wid.y * nwg.x;
    if (row < p.rows) {
        cross_entropy_row(row, lid.x, 64u);
    }
}

@compute @workgroup_size(256, 1, 1)
fn cross_entropy_workgroup(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                           @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = wid.x + wid.y * nwg.x;
    if (row < p.rows) {
        cross_entropy_row(row, lid.x, WG);
    }
}
