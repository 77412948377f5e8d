// 2-D convolutions over NHWC activations with a bias + activation epilogue:
//   conv2d[_vec4]     out[n,oy,ox,co] = act(b[co] + sum_{ky,kx,ci} x[n, iy, ix, ci] w[ky,kx,ci,co])
//   depthwise[_tile4] out[n,oy,ox,c]  = act(b[c]  + sum_{ky,kx}    x[n, iy, ix, c]  w[ky,kx,c])
// with iy = oy*stride + ky - pad_top, ix = ox*stride + kx - pad_left; taps outside the input
// read zero. The launcher computes TensorFlow "SAME" padding (extra row/column bottom/right).
// NHWC puts channels innermost, so the _vec4/_tile4 entries own four channels and read them
// with one load (lavapipe pays per load instruction), and 1x1 convs are plain matmuls over
// [H*W, C].
// One invocation per output element (or four channels); workgroups are spread with grid_1d.
struct Params {
    n: u32, h: u32, w: u32, cin: u32,
    oh: u32, ow: u32, cout: u32, kh: u32,
    kw: u32, stride: u32, pad_top: u32, pad_left: u32,
    has_bias: u32, act: u32, _pad0: u32, _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> wt: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

// The same buffers four floats per load (channel counts a multiple of 4).
@group(0) @binding(1) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> wt4: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias4: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> out4: array<vec4<f32>>;

{{ACTIVATIONS}}

fn linear_id(wid: vec3<u32>, nwg: vec3<u32>, lid: vec3<u32>) -> u32 {
    return (wid.x + wid.y * nwg.x) * 64u + lid.x;
}

// Output pixel (batch, oy, ox) of a linear pixel index.
fn pixel(pix: u32) -> vec3<u32> {
    let ox = pix % p.ow;
    let rest = pix / p.ow;
    return vec3<u32>(rest / p.oh, rest % p.oh, ox);
}

// Input pixel index (n*h + iy)*w + ix of tap (ky, kx), or -1 when it falls in the padding.
fn tap(px: vec3<u32>, ky: u32, kx: u32) -> i32 {
    let iy = i32(px.y * p.stride + ky) - i32(p.pad_top);
    let ix = i32(px.z * p.stride + kx) - i32(p.pad_left);
    if (iy < 0 || ix < 0 || iy >= i32(p.h) || ix >= i32(p.w)) {
        return -1;
    }
    return (i32(px.x * p.h) + iy) * i32(p.w) + ix;
}

fn act4(v: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(activate(v.x, p.act), activate(v.y, p.act), activate(v.z, p.act),
                     activate(v.w, p.act));
}

@compute @workgroup_size(64, 1, 1)
fn conv2d(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
          @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.n * p.oh * p.ow * p.cout) {
        return;
    }
    let co = i % p.cout;
    let px = pixel(i / p.cout);
    var acc = 0.0;
    for (var ky = 0u; ky < p.kh; ky = ky + 1u) {
        for (var kx = 0u; kx < p.kw; kx = kx + 1u) {
            let t = tap(px, ky, kx);
            if (t < 0) {
                continue;
            }
            let xb = u32(t) * p.cin;
            let wb = (ky * p.kw + kx) * p.cin * p.cout + co;
            for (var ci = 0u; ci < p.cin; ci = ci + 1u) {
                acc = fma(x[xb + ci], wt[wb + ci * p.cout], acc);
            }
        }
    }
    if (p.has_bias != 0u) {
        acc = acc + bias[co];
    }
    out[i] = activate(acc, p.act);
}

// cout a multiple of 4: each invocation owns four output channels of one pixel.
@compute @workgroup_size(64, 1, 1)
fn conv2d_vec4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    let c4 = p.cout / 4u;
    if (i >= p.n * p.oh * p.ow * c4) {
        return;
    }
    let co4 = i % c4;
    let px = pixel(i / c4);
    var acc = vec4<f32>(0.0);
    for (var ky = 0u; ky < p.kh; ky = ky + 1u) {
        for (var kx = 0u; kx < p.kw; kx = kx + 1u) {
            let t = tap(px, ky, kx);
            if (t < 0) {
                continue;
            }
            let xb = u32(t) * p.cin;
            let wb = (ky * p.kw + kx) * p.cin * c4 + co4;
            for (var ci = 0u; ci < p.cin; ci = ci + 1u) {
                acc = fma(vec4<f32>(x[xb + ci]), wt4[wb + ci * c4], acc);
            }
        }
    }
    if (p.has_bias != 0u) {
        acc = acc + bias4[co4];
    }
    out4[i] = act4(acc);
}

// Depthwise: p.cin == p.cout == channels; weights [kh, kw, c].
@compute @workgroup_size(64, 1, 1)
fn depthwise(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    if (i >= p.n * p.oh * p.ow * p.cout) {
        return;
    }
    let c = i % p.cout;
    let px = pixel(i / p.cout);
    var acc = 0.0;
    for (var ky = 0u; ky < p.kh; ky = ky + 1u) {
        for (var kx = 0u; kx < p.kw; kx = kx + 1u) {
            let t = tap(px, ky, kx);
            if (t >= 0) {
                acc = fma(x[u32(t) * p.cout + c], wt[(ky * p.kw + kx) * p.cout + c], acc);
            }
        }
    }
    if (p.has_bias != 0u) {
        acc = acc + bias[c];
    }
    out[i] = activate(acc, p.act);
}

// Channels a multiple of 4, kernel size K and stride S fixed per pipeline ({{K}}, {{STRIDE}}):
// each invocation owns four channels of four horizontally adjacent output pixels, so each
// input vec4 in the window row is loaded once for all four and the row's K weights stay in
// registers (constant loop bounds let the compiler unroll and index them statically).
const K: u32 = {{K}}u;
const S: u32 = {{STRIDE}}u;
const TILE: u32 = 4u;

@compute @workgroup_size(64, 1, 1)
fn depthwise_tile4(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = linear_id(wid, nwg, lid);
    let c4 = p.cout / 4u;
    let tiles = (p.ow + TILE - 1u) / TILE;
    if (i >= p.n * p.oh * tiles * c4) {
        return;
    }
    let c = i % c4;
    let rest = i / c4;
    let ox0 = (rest % tiles) * TILE;
    let oy = (rest / tiles) % p.oh;
    let nb = rest / (tiles * p.oh);
    var acc: array<vec4<f32>, 4>;
    let b = select(vec4<f32>(0.0), bias4[c], p.has_bias != 0u);
    for (var j = 0u; j < TILE; j = j + 1u) {
        acc[j] = b;
    }
    for (var ky = 0u; ky < K; ky = ky + 1u) {
        let iy = i32(oy * S + ky) - i32(p.pad_top);
        if (iy < 0 || iy >= i32(p.h)) {
            continue;
        }
        var wr: array<vec4<f32>, K>;
        for (var kx = 0u; kx < K; kx = kx + 1u) {
            wr[kx] = wt4[(ky * K + kx) * c4 + c];
        }
        let row = (nb * p.h + u32(iy)) * p.w;
        for (var ic = 0u; ic < (TILE - 1u) * S + K; ic = ic + 1u) {
            let ix = i32(ox0 * S + ic) - i32(p.pad_left);
            if (ix < 0 || ix >= i32(p.w)) {
                continue;
            }
            let xv = x4[(row + u32(ix)) * c4 + c];
            for (var j = 0u; j < TILE; j = j + 1u) {
                let kx = i32(ic) - i32(j * S);
                if (kx >= 0 && kx < i32(K)) {
                    acc[j] = fma(xv, wr[kx], acc[j]);
                }
            }
        }
    }
    for (var j = 0u; j < TILE; j = j + 1u) {
        if (ox0 + j < p.ow) {
            out4[((nb * p.oh + oy) * p.ow + ox0 + j) * c4 + c] = act4(acc[j]);
        }
    }
}
