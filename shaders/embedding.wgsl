// Embedding gather: out[r, c] = table[ids[r], c] for a table [vocab, d] of {{TABLE_WORD}}
// words (f32, or u32 holding two f16, element i in word i/2, low half first). The launcher
// has checked every id against vocab on the host.
//   gather        – one output element per invocation (any d, either dtype).
//   gather_vec4   – f32 table, d a multiple of 4: one vec4 per invocation.
//   gather_f16x4  – f16 table, d a multiple of 4: two words (four halves) per invocation.
struct Params {
    total: u32, d: u32, _pad0: u32, _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> ids: array<u32>;
@group(0) @binding(2) var<storage, read> table: array<{{TABLE_WORD}}>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
@group(0) @binding(2) var<storage, read> table4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> table_h4: array<vec2<u32>>;
@group(0) @binding(3) var<storage, read_write> out4: array<vec4<f32>>;

fn load_table(i: u32) -> f32 {
    {{TABLE_LOAD}}
}

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.x + wid.y * nwg.x) * 64u + lid.x;
}

@compute @workgroup_size(64, 1, 1)
fn gather(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.total) {
        return;
    }
    let row = i / p.d;
    let col = i % p.d;
    out[i] = load_table(ids[row] * p.d + col);
}

// total and d in vec4 units.
@compute @workgroup_size(64, 1, 1)
fn gather_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.total) {
        return;
    }
    let row = i / p.d;
    let col = i % p.d;
    out4[i] = table4[ids[row] * p.d + col];
}

// total and d in units of four halves (one vec2<u32>).
@compute @workgroup_size(64, 1, 1)
fn gather_f16x4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.total) {
        return;
    }
    let row = i / p.d;
    let col = i % p.d;
    let w = table_h4[ids[row] * p.d + col];
    out4[i] = vec4<f32>(unpack2x16float(w.x), unpack2x16float(w.y));
}
