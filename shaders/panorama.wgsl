// Gnomonic (rectilinear) views cut from an equirectangular panorama with bilinear sampling.
// Panorama: [h, w] RGBA8 packed in u32 (R in the low byte). Column x (pixel centres at i + 0.5)
// faces the heading (x / w - 0.5) * 360 degrees relative to the panorama's centre column;
// row y has pitch (0.5 - y / h) * 180 degrees. View v looks level at heading headings[v]
// (radians, relative to the centre column); output pixel (row, col) is the ray
// (xc, yc, 1) in camera coordinates with xc, yc spanning tan(fov / 2) at the pixel centres.
// Columns wrap around the panorama's seam; rows clamp at the poles.
// out[v, row, col, c] = scale * rgb_unorm[c] + offset (scale 255, offset 0 gives 0..255).
struct Params {
    pano_w: u32, pano_h: u32, out_w: u32, out_h: u32,
    views: u32, _pad0: u32, _pad1: u32, _pad2: u32,
    tan_half_w: f32, tan_half_h: f32, scale: f32, offset: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> pano: array<u32>;
@group(0) @binding(2) var<storage, read> headings: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

const TWO_PI: f32 = 6.283185307179586;
const PI: f32 = 3.141592653589793;

fn texel(x: i32, y: i32) -> vec3<f32> {
    let w = i32(p.pano_w);
    let xi = ((x % w) + w) % w;
    let yi = clamp(y, 0, i32(p.pano_h) - 1);
    return unpack4x8unorm(pano[u32(yi) * p.pano_w + u32(xi)]).xyz;
}

@compute @workgroup_size(64, 1, 1)
fn gnomonic(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_id) lid: vec3<u32>) {
    let i = (wid.x + wid.y * nwg.x) * 64u + lid.x;
    if (i >= p.views * p.out_h * p.out_w) {
        return;
    }
    let col = i % p.out_w;
    let row = (i / p.out_w) % p.out_h;
    let v = i / (p.out_w * p.out_h);
    let xc = (2.0 * (f32(col) + 0.5) / f32(p.out_w) - 1.0) * p.tan_half_w;
    let yc = (1.0 - 2.0 * (f32(row) + 0.5) / f32(p.out_h)) * p.tan_half_h;
    // A level camera: the ray's heading is the view's plus atan(xc); its pitch atan of yc
    // over the horizontal length of (xc, 1).
    let lon = headings[v] + atan2(xc, 1.0);
    let lat = atan2(yc, sqrt(xc * xc + 1.0));
    let wf = f32(p.pano_w);
    // Fractional position in pixel-index units (pixel i's centre at i).
    var u = (lon / TWO_PI + 0.5) * wf - 0.5;
    u = u - floor(u / wf) * wf;
    let t = (0.5 - lat / PI) * f32(p.pano_h) - 0.5;
    let x0 = floor(u);
    let y0 = floor(t);
    let fx = u - x0;
    let fy = t - y0;
    let xi = i32(x0);
    let yi = i32(y0);
    let top = mix(texel(xi, yi), texel(xi + 1, yi), fx);
    let bottom = mix(texel(xi, yi + 1), texel(xi + 1, yi + 1), fx);
    let c = mix(top, bottom, fy) * p.scale + vec3<f32>(p.offset);
    out[i * 3u] = c.x;
    out[i * 3u + 1u] = c.y;
    out[i * 3u + 2u] = c.z;
}
