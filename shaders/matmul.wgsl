// Batched matrix multiply C[b] = act(A[b] · B[b'] + bias), three variants:
//   matmul_register      – any shape/layout/dtype; each invocation owns a 4x4 register tile.
//   matmul_register_vec4 – f32 B, k and n multiples of 4: vec4 loads (lavapipe pays per load
//                          instruction, not per byte), a 4x8 tile (B rows) or 4x4 (B transposed).
//   matmul_workgroup     – GPUs: 64x64 output tile per workgroup staged through workgroup memory.
// B(k, j) lives at b_base + k * b_stride_k + j * b_stride_n, so one kernel reads B as [k, n]
// or transposed [n, k] (a Linear weight). b_batch = 0 shares one B across the batch.
// {{B_WORD}} is f32, or u32 holding two f16 (element i in word i/2, low half first).
struct Params {
    m: u32, n: u32, k: u32, batch: u32,
    a_batch: u32, b_batch: u32, b_stride_k: u32, b_stride_n: u32,
    has_bias: u32, act: u32, _pad0: u32, _pad1: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<{{B_WORD}}>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;

// The vec4 variant reads the same buffers four floats per load.
@group(0) @binding(1) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b4: array<vec4<f32>>;

{{ACTIVATIONS}}

fn load_b(i: u32) -> f32 {
    {{B_LOAD}}
}

fn finish(v: f32, col: u32) -> f32 {
    var x = v;
    if (p.has_bias != 0u) {
        x = x + bias[col];
    }
    return activate(x, p.act);
}

fn store_row(bz: u32, row: u32, col0: u32, v: vec4<f32>) {
    if (row >= p.m) {
        return;
    }
    let base = (bz * p.m + row) * p.n;
    for (var j = 0u; j < 4u; j = j + 1u) {
        let col = col0 + j;
        if (col < p.n) {
            c[base + col] = finish(v[j], col);
        }
    }
}

@compute @workgroup_size(8, 8, 1)
fn matmul_register(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * 4u;
    let col0 = gid.x * 4u;
    let bz = gid.z;
    if (row0 >= p.m || col0 >= p.n || bz >= p.batch) {
        return;
    }
    // Edge tiles clamp their loads to the last row/column and drop those stores.
    let last_row = p.m - 1u;
    let last_col = p.n - 1u;
    let a0 = bz * p.a_batch + min(row0, last_row) * p.k;
    let a1 = bz * p.a_batch + min(row0 + 1u, last_row) * p.k;
    let a2 = bz * p.a_batch + min(row0 + 2u, last_row) * p.k;
    let a3 = bz * p.a_batch + min(row0 + 3u, last_row) * p.k;
    let b_base = bz * p.b_batch;
    let bc0 = b_base + min(col0, last_col) * p.b_stride_n;
    let bc1 = b_base + min(col0 + 1u, last_col) * p.b_stride_n;
    let bc2 = b_base + min(col0 + 2u, last_col) * p.b_stride_n;
    let bc3 = b_base + min(col0 + 3u, last_col) * p.b_stride_n;
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var kk = 0u; kk < p.k; kk = kk + 1u) {
        let ko = kk * p.b_stride_k;
        let bv = vec4<f32>(load_b(bc0 + ko), load_b(bc1 + ko), load_b(bc2 + ko), load_b(bc3 + ko));
        acc0 = fma(vec4<f32>(a[a0 + kk]), bv, acc0);
        acc1 = fma(vec4<f32>(a[a1 + kk]), bv, acc1);
        acc2 = fma(vec4<f32>(a[a2 + kk]), bv, acc2);
        acc3 = fma(vec4<f32>(a[a3 + kk]), bv, acc3);
    }
    store_row(bz, row0, col0, acc0);
    store_row(bz, row0 + 1u, col0, acc1);
    store_row(bz, row0 + 2u, col0, acc2);
    store_row(bz, row0 + 3u, col0, acc3);
}

// B stored [k, n] (b_stride_n == 1): each invocation owns 4 rows x 8 columns.
@compute @workgroup_size(8, 8, 1)
fn matmul_register_vec4(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * 4u;
    let col0 = gid.x * 8u;
    let bz = gid.z;
    if (row0 >= p.m || col0 >= p.n || bz >= p.batch) {
        return;
    }
    let k4 = p.k / 4u;
    let n4 = p.n / 4u;
    let last_row = p.m - 1u;
    // In vec4 units. The second column group clamps to the last one at the right edge.
    let ra0 = (bz * p.a_batch) / 4u + min(row0, last_row) * k4;
    let ra1 = (bz * p.a_batch) / 4u + min(row0 + 1u, last_row) * k4;
    let ra2 = (bz * p.a_batch) / 4u + min(row0 + 2u, last_row) * k4;
    let ra3 = (bz * p.a_batch) / 4u + min(row0 + 3u, last_row) * k4;
    let cb0 = (bz * p.b_batch) / 4u + col0 / 4u;
    let cb1 = (bz * p.b_batch) / 4u + min(col0 / 4u + 1u, n4 - 1u);
    var c00 = vec4<f32>(0.0); var c01 = vec4<f32>(0.0);
    var c10 = vec4<f32>(0.0); var c11 = vec4<f32>(0.0);
    var c20 = vec4<f32>(0.0); var c21 = vec4<f32>(0.0);
    var c30 = vec4<f32>(0.0); var c31 = vec4<f32>(0.0);
    for (var kb = 0u; kb < k4; kb = kb + 1u) {
        let x0 = a4[ra0 + kb];
        let x1 = a4[ra1 + kb];
        let x2 = a4[ra2 + kb];
        let x3 = a4[ra3 + kb];
        for (var t = 0u; t < 4u; t = t + 1u) {
            let brow = (kb * 4u + t) * n4;
            let y0 = b4[cb0 + brow];
            let y1 = b4[cb1 + brow];
            c00 = fma(vec4<f32>(x0[t]), y0, c00); c01 = fma(vec4<f32>(x0[t]), y1, c01);
            c10 = fma(vec4<f32>(x1[t]), y0, c10); c11 = fma(vec4<f32>(x1[t]), y1, c11);
            c20 = fma(vec4<f32>(x2[t]), y0, c20); c21 = fma(vec4<f32>(x2[t]), y1, c21);
            c30 = fma(vec4<f32>(x3[t]), y0, c30); c31 = fma(vec4<f32>(x3[t]), y1, c31);
        }
    }
    store_row(bz, row0, col0, c00); store_row(bz, row0, col0 + 4u, c01);
    store_row(bz, row0 + 1u, col0, c10); store_row(bz, row0 + 1u, col0 + 4u, c11);
    store_row(bz, row0 + 2u, col0, c20); store_row(bz, row0 + 2u, col0 + 4u, c21);
    store_row(bz, row0 + 3u, col0, c30); store_row(bz, row0 + 3u, col0 + 4u, c31);
}

// B stored transposed [n, k] (b_stride_k == 1): 4x4 tile of dot products along k.
@compute @workgroup_size(8, 8, 1)
fn matmul_register_vec4_bt(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * 4u;
    let col0 = gid.x * 4u;
    let bz = gid.z;
    if (row0 >= p.m || col0 >= p.n || bz >= p.batch) {
        return;
    }
    let k4 = p.k / 4u;
    let last_row = p.m - 1u;
    let last_col = p.n - 1u;
    let ra0 = (bz * p.a_batch) / 4u + min(row0, last_row) * k4;
    let ra1 = (bz * p.a_batch) / 4u + min(row0 + 1u, last_row) * k4;
    let ra2 = (bz * p.a_batch) / 4u + min(row0 + 2u, last_row) * k4;
    let ra3 = (bz * p.a_batch) / 4u + min(row0 + 3u, last_row) * k4;
    let rb0 = (bz * p.b_batch) / 4u + min(col0, last_col) * k4;
    let rb1 = (bz * p.b_batch) / 4u + min(col0 + 1u, last_col) * k4;
    let rb2 = (bz * p.b_batch) / 4u + min(col0 + 2u, last_col) * k4;
    let rb3 = (bz * p.b_batch) / 4u + min(col0 + 3u, last_col) * k4;
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var kb = 0u; kb < k4; kb = kb + 1u) {
        let y0 = b4[rb0 + kb];
        let y1 = b4[rb1 + kb];
        let y2 = b4[rb2 + kb];
        let y3 = b4[rb3 + kb];
        let x0 = a4[ra0 + kb];
        let x1 = a4[ra1 + kb];
        let x2 = a4[ra2 + kb];
        let x3 = a4[ra3 + kb];
        acc0 = acc0 + vec4<f32>(dot(x0, y0), dot(x0, y1), dot(x0, y2), dot(x0, y3));
        acc1 = acc1 + vec4<f32>(dot(x1, y0), dot(x1, y1), dot(x1, y2), dot(x1, y3));
        acc2 = acc2 + vec4<f32>(dot(x2, y0), dot(x2, y1), dot(x2, y2), dot(x2, y3));
        acc3 = acc3 + vec4<f32>(dot(x3, y0), dot(x3, y1), dot(x3, y2), dot(x3, y3));
    }
    store_row(bz, row0, col0, acc0);
    store_row(bz, row0 + 1u, col0, acc1);
    store_row(bz, row0 + 2u, col0, acc2);
    store_row(bz, row0 + 3u, col0, acc3);
}

// GPU variant: a 64x64 tile of C per 16x16 workgroup, K consumed 16 at a time through
// workgroup memory; each thread accumulates a 4x4 sub-tile (rows ty+16i, columns tx+16j so
// neighbouring threads touch neighbouring addresses).
const TILE: u32 = 64u;
const TILE_K: u32 = 16u;
var<workgroup> tile_a: array<array<f32, 64>, 16>; // [k][row]
var<workgroup> tile_b: array<array<f32, 64>, 16>; // [k][col]

@compute @workgroup_size(16, 16, 1)
fn matmul_workgroup(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let bz = wid.z;
    let tile_row = wid.y * TILE;
    let tile_col = wid.x * TILE;
    let tx = lid.x;
    let ty = lid.y;
    let flat = ty * 16u + tx;
    let a_base = bz * p.a_batch;
    let b_base = bz * p.b_batch;
    var acc: array<vec4<f32>, 4>;
    for (var i = 0u; i < 4u; i = i + 1u) {
        acc[i] = vec4<f32>(0.0);
    }
    for (var k0 = 0u; k0 < p.k; k0 = k0 + TILE_K) {
        // 256 threads stage 16x64 of A and of B, four elements each; out of range reads as 0.
        for (var e = 0u; e < 4u; e = e + 1u) {
            let idx = flat + e * 256u;
            let kk = idx % TILE_K;
            let rr = idx / TILE_K;
            let ga_row = tile_row + rr;
            let ga_k = k0 + kk;
            var va = 0.0;
            if (ga_row < p.m && ga_k < p.k) {
                va = a[a_base + ga_row * p.k + ga_k];
            }
            tile_a[kk][rr] = va;
            let gb_col = tile_col + rr;
            var vb = 0.0;
            if (gb_col < p.n && ga_k < p.k) {
                vb = load_b(b_base + ga_k * p.b_stride_k + gb_col * p.b_stride_n);
            }
            tile_b[kk][rr] = vb;
        }
        workgroupBarrier();
        for (var kk = 0u; kk < TILE_K; kk = kk + 1u) {
            let bv = vec4<f32>(tile_b[kk][tx], tile_b[kk][tx + 16u], tile_b[kk][tx + 32u], tile_b[kk][tx + 48u]);
            for (var i = 0u; i < 4u; i = i + 1u) {
                acc[i] = fma(vec4<f32>(tile_a[kk][ty + 16u * i]), bv, acc[i]);
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i = i + 1u) {
        let row = tile_row + ty + 16u * i;
        if (row < p.m) {
            for (var j = 0u; j < 4u; j = j + 1u) {
                let col = tile_col + tx + 16u * j;
                if (col < p.n) {
                    c[(bz * p.m + row) * p.n + col] = finish(acc[i][j], col);
                }
            }
        }
    }
}

// ---- Texture variant (CPU adapters). Mesa's lavapipe turns each storage-buffer load into a
// bounds-checked per-lane loop; texel fetches of rgba32float are cheaper per four floats.
// Operands are first packed into textures: texel (x, y) holds row y, columns 4x..4x+3.
@group(0) @binding(1) var a_tex: texture_storage_2d<rgba32float, read>;
@group(0) @binding(2) var b_tex: texture_storage_2d<rgba32float, read>;
@group(0) @binding(2) var packed_out: texture_storage_2d<rgba32float, write>;

// Pack a row-major [rows, cols] f32 buffer (bound as `a`) into a texture; p.m = rows,
// p.k = cols; columns past the end are zero.
@compute @workgroup_size(8, 8, 1)
fn pack_rows_rgba(@builtin(global_invocation_id) gid: vec3<u32>) {
    let x = gid.x;
    let y = gid.y;
    let width = (p.k + 3u) / 4u;
    if (x >= width || y >= p.m) {
        return;
    }
    var v = vec4<f32>(0.0);
    for (var j = 0u; j < 4u; j = j + 1u) {
        let col = x * 4u + j;
        if (col < p.k) {
            v[j] = a[y * p.k + col];
        }
    }
    textureStore(packed_out, vec2<u32>(x, y), v);
}

// 8 rows x 8 columns per invocation: per 4 values of k, 8 A texels + 8 B texels feed 256 FMAs.
@compute @workgroup_size(8, 8, 1)
fn matmul_texture(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * 8u;
    let col0 = gid.x * 8u;
    if (row0 >= p.m || col0 >= p.n) {
        return;
    }
    let k4 = (p.k + 3u) / 4u;
    let nb0 = col0 / 4u;
    let nb1 = min(nb0 + 1u, (p.n + 3u) / 4u - 1u);
    let last_row = p.m - 1u;
    var c00 = vec4<f32>(0.0); var c01 = vec4<f32>(0.0);
    var c10 = vec4<f32>(0.0); var c11 = vec4<f32>(0.0);
    var c20 = vec4<f32>(0.0); var c21 = vec4<f32>(0.0);
    var c30 = vec4<f32>(0.0); var c31 = vec4<f32>(0.0);
    var c40 = vec4<f32>(0.0); var c41 = vec4<f32>(0.0);
    var c50 = vec4<f32>(0.0); var c51 = vec4<f32>(0.0);
    var c60 = vec4<f32>(0.0); var c61 = vec4<f32>(0.0);
    var c70 = vec4<f32>(0.0); var c71 = vec4<f32>(0.0);
    // Unrolled by hand: a private array indexed in a loop spills on lavapipe.
    for (var kb = 0u; kb < k4; kb = kb + 1u) {
        let ky = kb * 4u;
        let kl = p.k - 1u;
        let b00 = textureLoad(b_tex, vec2<u32>(nb0, ky));
        let b01 = textureLoad(b_tex, vec2<u32>(nb1, ky));
        let b10 = textureLoad(b_tex, vec2<u32>(nb0, min(ky + 1u, kl)));
        let b11 = textureLoad(b_tex, vec2<u32>(nb1, min(ky + 1u, kl)));
        let b20 = textureLoad(b_tex, vec2<u32>(nb0, min(ky + 2u, kl)));
        let b21 = textureLoad(b_tex, vec2<u32>(nb1, min(ky + 2u, kl)));
        let b30 = textureLoad(b_tex, vec2<u32>(nb0, min(ky + 3u, kl)));
        let b31 = textureLoad(b_tex, vec2<u32>(nb1, min(ky + 3u, kl)));
        // Padded A columns are zero, so clamped B rows past k contribute nothing.
        let x0 = textureLoad(a_tex, vec2<u32>(kb, min(row0 + 0u, last_row)));
        c00 = fma(vec4<f32>(x0.x), b00, fma(vec4<f32>(x0.y), b10, fma(vec4<f32>(x0.z), b20, fma(vec4<f32>(x0.w), b30, c00))));
        c01 = fma(vec4<f32>(x0.x), b01, fma(vec4<f32>(x0.y), b11, fma(vec4<f32>(x0.z), b21, fma(vec4<f32>(x0.w), b31, c01))));
        let x1 = textureLoad(a_tex, vec2<u32>(kb, min(row0 + 1u, last_row)));
        c10 = fma(vec4<f32>(x1.x), b00, fma(vec4<f32>(x1.y), b10, fma(vec4<f32>(x1.z), b20, fma(vec4<f32>(x1.w), b30, c10))));
        c11 = fma(vec4<f32>(x1.x), b01, fma(vec4<f32>(x1.y), b11, fma(vec4<f32>(x1.z), b21, fma(vec4<f32>(x1.w), b31, c11))));
        let x2 = textureLoad(a_tex, vec2<u32>(kb, min(row0 + 2u, last_row)));
        c20 = fma(vec4<f32>(x2.x), b00, fma(vec4<f32>(x2.y), b10, fma(vec4<f32>(x2.z), b20, fma(vec4<f32>(x2.w), b30, c20))));
        c21 = fma(vec4<f32>(x2.x), b01, fma(vec4<f32>(x2.y), b11, fma(vec4<f32>(x2.z), b21, fma(vec4<f32>(x2.w), b31, c21))));
        let x3 = textureLoad(a_tex, vec2<u32>(kb, min(row0 + 3u, last_row)));
        c30 = fma(vec4<f32>(x3.x), b00, fma(vec4<f32>(x3.y), b10, fma(vec4<f32>(x3.z), b20, fma(vec4<f32>(x3.w), b30, c30))));
        c31 = fma(vec4<f32>(x3.x), b01, fma(vec4<f32>(x3.y), b11, fma(vec4<f32>(x3.z), b21, fma(vec4<f32>(x3.w), b31, c31))));
        let x4 = textureLoad(a_tex, vec2<u32>(kb, min(row0 + 4u, last_row)));
        c40 = fma(vec4<f32>(x4.x), b00, fma(vec4<f32>(x4.y), b10, fma(vec4<f32>(x4.z), b20, fma(vec4<f32>(x4.w), b30, c40))));
        c41 = fma(vec4<f32>(x4.x), b01, fma(vec4<f32>(x4.y), b11, fma(vec4<f32>(x4.z), b21, fma(vec4<f32>(x4.w), b31, c41))));
        let x5 = textureLoad(a_tex, vec2<u32>(kb, min(row0 + 5u, last_row)));
        c50 = fma(vec4<f32>(x5.x), b00, fma(vec4<f32>(x5.y), b10, fma(vec4<f32>(x5.z), b20, fma(vec4<f32>(x5.w), b30, c50))));
        c51 = fma(vec4<f32>(x5.x), b01, fma(vec4<f32>(x5.y), b11, fma(vec4<f32>(x5.z), b21, fma(vec4<f32>(x5.w), b31, c51))));
        let x6 = textureLoad(a_tex, vec2<u32>(kb, min(row0 + 6u, last_row)));
        c60 = fma(vec4<f32>(x6.x), b00, fma(vec4<f32>(x6.y), b10, fma(vec4<f32>(x6.z), b20, fma(vec4<f32>(x6.w), b30, c60))));
        c61 = fma(vec4<f32>(x6.x), b01, fma(vec4<f32>(x6.y), b11, fma(vec4<f32>(x6.z), b21, fma(vec4<f32>(x6.w), b31, c61))));
        let x7 = textureLoad(a_tex, vec2<u32>(kb, min(row0 + 7u, last_row)));
        c70 = fma(vec4<f32>(x7.x), b00, fma(vec4<f32>(x7.y), b10, fma(vec4<f32>(x7.z), b20, fma(vec4<f32>(x7.w), b30, c70))));
        c71 = fma(vec4<f32>(x7.x), b01, fma(vec4<f32>(x7.y), b11, fma(vec4<f32>(x7.z), b21, fma(vec4<f32>(x7.w), b31, c71))));
    }
    store_row(0u, row0 + 0u, col0, c00); store_row(0u, row0 + 0u, col0 + 4u, c01);
    store_row(0u, row0 + 1u, col0, c10); store_row(0u, row0 + 1u, col0 + 4u, c11);
    store_row(0u, row0 + 2u, col0, c20); store_row(0u, row0 + 2u, col0 + 4u, c21);
    store_row(0u, row0 + 3u, col0, c30); store_row(0u, row0 + 3u, col0 + 4u, c31);
    store_row(0u, row0 + 4u, col0, c40); store_row(0u, row0 + 4u, col0 + 4u, c41);
    store_row(0u, row0 + 5u, col0, c50); store_row(0u, row0 + 5u, col0 + 4u, c51);
    store_row(0u, row0 + 6u, col0, c60); store_row(0u, row0 + 6u, col0 + 4u, c61);
    store_row(0u, row0 + 7u, col0, c70); store_row(0u, row0 + 7u, col0 + 4u, c71);
}
