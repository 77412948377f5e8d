// Inverted dropout with a counter-based mask, the same one forward and backward:
//   y[i] = (accumulate ? y[i] : 0) + x[i] * (kept(i) ? scale : 0),  scale = 1 / (1 - p)
//   kept(i) = mix32(key ^ i) >= threshold,  threshold = floor(p * 2^32)
// The mask is a pure function of (key, i), so the backward re-derives it instead of storing
// it, and a resumed run redraws exactly the masks of an uninterrupted one. mix32 is Chris
// Wellons' "lowbias32" integer hash (public domain); scripts/reference/dropout_fixtures.py
// computes the same masks in numpy.
struct Params {
    n: u32, key: u32, threshold: u32, accumulate: u32,
    scale: f32, _pad0: u32, _pad1: u32, _pad2: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@group(0) @binding(1) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> y4: array<vec4<f32>>;

fn mix32(v: u32) -> u32 {
    var h = v;
    h = h ^ (h >> 16u);
    h = h * 0x7feb352du;
    h = h ^ (h >> 15u);
    h = h * 0x846ca68bu;
    h = h ^ (h >> 16u);
    return h;
}

fn factor(i: u32) -> f32 {
    return select(0.0, p.scale, mix32(p.key ^ i) >= p.threshold);
}

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.x + wid.y * nwg.x) * 64u + lid.x;
}

@compute @workgroup_size(64, 1, 1)
fn dropout(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.n) {
        return;
    }
    let v = x[i] * factor(i);
    y[i] = select(v, y[i] + v, p.accumulate != 0u);
}

// n in vec4 units; element 4i + j keeps the mask of the scalar entry.
@compute @workgroup_size(64, 1, 1)
fn dropout_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.n) {
        return;
    }
    let e = 4u * i;
    let m = vec4<f32>(factor(e), factor(e + 1u), factor(e + 2u), factor(e + 3u));
    let v = x4[i] * m;
    y4[i] = select(v, y4[i] + v, p.accumulate != 0u);
}
