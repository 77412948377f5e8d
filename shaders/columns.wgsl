// Strided column views of a row-major matrix, for splitting a fused projection's output
// (q | k | v side by side, gate/up interleaved) and for assembling its gradient.
//   gather_columns  – out[r, j] = src[r, first + j * step]  (out is [rows, width])
//   scatter_columns – dst[r, first + j * step] = src[r, j]  (dst is [rows, cols], written in place)
struct Params {
    rows: u32, cols: u32, width: u32, first: u32, step: u32, _pad0: u32, _pad1: u32, _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> src: array<f32>;
@group(0) @binding(2) var<storage, read_write> dst: array<f32>;

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.x + wid.y * nwg.x) * 64u + lid.x;
}

@compute @workgroup_size(64, 1, 1)
fn gather_columns(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.rows * p.width) {
        return;
    }
    let r = i / p.width;
    let j = i % p.width;
    dst[i] = src[r * p.cols + p.first + j * p.step];
}

@compute @workgroup_size(64, 1, 1)
fn scatter_columns(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.rows * p.width) {
        return;
    }
    let r = i / p.width;
    let j = i % p.width;
    dst[r * p.cols + p.first + j * p.step] = src[i];
}
