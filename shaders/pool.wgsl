// Pooling over the rows of x [batch, rows, d] with an optional mask [batch, rows]
// (u32: nonzero keeps the row; f32: the value is the row's weight, nonzero keeps it):
//   mode 0, mean: out[b, c] = sum_r m_br x[b, r, c] / sum_r m_br, zeros when sum_r m_br == 0
//   mode 1, max:  out[b, c] = max over kept rows of x[b, r, c], zeros when no row is kept
// One invocation per (batch, column), or per (batch, 4 columns) with vec4 loads.
// mean_pool_backward: dx[b, r, c] = m_br / sum_r m_br * dy[b, c] (zeros when sum_r m_br == 0),
// with x bound to dy [batch, d] and out to dx [batch, rows, d]; one invocation per (b, c).
struct Params {
    batch: u32, rows: u32, d: u32, mode: u32,
    has_mask: u32, mask_f32: u32, _pad0: u32, _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> mask: array<u32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
@group(0) @binding(1) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> out4: array<vec4<f32>>;

const MODE_MAX: u32 = 1u;

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.x + wid.y * nwg.x) * 64u + lid.x;
}

fn weight(i: u32) -> f32 {
    if (p.has_mask == 0u) {
        return 1.0;
    }
    let w = mask[i];
    if (p.mask_f32 != 0u) {
        return bitcast<f32>(w);
    }
    return select(0.0, 1.0, w != 0u);
}

// Columns in units of `width` (1 or 4): cols = d / width.
@compute @workgroup_size(64, 1, 1)
fn pool(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.batch * p.d) {
        return;
    }
    let bz = i / p.d;
    let col = i % p.d;
    var acc = 0.0;
    var total = 0.0;
    var best = 0.0;
    var seen = false;
    for (var r = 0u; r < p.rows; r = r + 1u) {
        let w = weight(bz * p.rows + r);
        let v = x[(bz * p.rows + r) * p.d + col];
        if (w != 0.0) {
            best = select(v, max(best, v), seen);
            seen = true;
        }
        acc = fma(w, v, acc);
        total = total + w;
    }
    if (p.mode == MODE_MAX) {
        out[i] = best;
    } else {
        out[i] = select(0.0, acc / total, total != 0.0);
    }
}

// The same with p.d counted in vec4 units (d a multiple of 4).
@compute @workgroup_size(64, 1, 1)
fn pool_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.batch * p.d) {
        return;
    }
    let bz = i / p.d;
    let col = i % p.d;
    var acc = vec4<f32>(0.0);
    var total = 0.0;
    var best = vec4<f32>(0.0);
    var seen = false;
    for (var r = 0u; r < p.rows; r = r + 1u) {
        let w = weight(bz * p.rows + r);
        let v = x4[(bz * p.rows + r) * p.d + col];
        if (w != 0.0) {
            best = select(v, max(best, v), seen);
            seen = true;
        }
        acc = fma(vec4<f32>(w), v, acc);
        total = total + w;
    }
    if (p.mode == MODE_MAX) {
        out4[i] = best;
    } else {
        out4[i] = select(vec4<f32>(0.0), acc / total, total != 0.0);
    }
}

@compute @workgroup_size(64, 1, 1)
fn mean_pool_backward(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                      @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.batch * p.d) {
        return;
    }
    let bz = i / p.d;
    let col = i % p.d;
    var total = 0.0;
    for (var r = 0u; r < p.rows; r = r + 1u) {
        total = total + weight(bz * p.rows + r);
    }
    // The forward's sum(m x) / sum(m), summed the same way, so its zero rule carries over.
    let g = select(0.0, x[i] / total, total != 0.0);
    for (var r = 0u; r < p.rows; r = r + 1u) {
        out[(bz * p.rows + r) * p.d + col] = weight(bz * p.rows + r) * g;
    }
}
