// The products of a Linear layer's backward pass (gpu::kernels::matmul_backward):
//   product_register / product_workgroup – C (+)= op(A)·op(B), A f32, B f32 or f16, either
//       operand read transposed through strides: A(i, p) = a[i·a_si + p·a_sp],
//       B(p, j) = b[p·b_sk + j·b_sn]. Register: a 4x4 register tile per invocation (CPUs);
//       Workgroup: a 64x64 tile per workgroup staged through workgroup memory (GPUs).
//   linear_input_grad – dX = dY·W for W [out, in] stored as qmatmul reads it
//       (f32, f16, or Q8_0 / Q4_0 / Q4_1 in the device layout of gpu::DType), dequantized on
//       the fly.
//   reduce_splits – sums the partial products of a split reduction (see below).
// Few output tiles but a long reduction (dH = dLogits·E of the LM head: a few rows, 49,152
// terms) would leave most of a GPU idle, so the reduction is split into `splits` ranges of
// `chunk` terms (products: one per workgroup z; linear_input_grad: folded into x); each range
// writes its own [m, n] slice of a partial buffer and reduce_splits adds the slices (and
// the accumulate target) into C.
// With one range the kernels write C directly, adding its old value when p.accumulate != 0.
struct Params {
    m: u32, n: u32, k: u32, chunk: u32,
    a_si: u32, a_sp: u32, b_sk: u32, b_sn: u32,
    nb: u32, scale_base: u32, splits: u32, accumulate: u32,
}

@group(0) @binding(0) var<uniform> p: Params;
// A, dY, or the partial sums.
@group(0) @binding(1) var<storage, read> a: array<f32>;
// {{B_WORD}} is f32, or u32 holding two f16 (element i in word i/2, low half first).
@group(0) @binding(2) var<storage, read> b: array<{{B_WORD}}>;
// W of linear_input_grad as raw words, whatever its dtype.
@group(0) @binding(2) var<storage, read> w: array<u32>;
// C, or the partial buffer [splits, m, n].
@group(0) @binding(3) var<storage, read_write> c: array<f32>;
// reduce_splits: C.
@group(0) @binding(2) var<storage, read_write> sum_out: array<f32>;

fn load_b(i: u32) -> f32 {
    {{B_LOAD}}
}

// Columns col0..col0+3 of row `row` of the slice `split` (past m or n: nothing).
fn store4(split: u32, row: u32, col0: u32, v: vec4<f32>) {
    if (row >= p.m) {
        return;
    }
    let base = (split * p.m + row) * p.n;
    for (var j = 0u; j < 4u; j = j + 1u) {
        let col = col0 + j;
        if (col < p.n) {
            var x = v[j];
            if (p.accumulate != 0u) {
                x = x + c[base + col];
            }
            c[base + col] = x;
        }
    }
}

@compute @workgroup_size(8, 8, 1)
fn product_register(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * 4u;
    let col0 = gid.x * 4u;
    let split = gid.z;
    if (row0 >= p.m || col0 >= p.n) {
        return;
    }
    let k0 = split * p.chunk;
    let k1 = min(k0 + p.chunk, p.k);
    // Edge tiles clamp their loads to the last row/column and drop those stores.
    let last_row = p.m - 1u;
    let last_col = p.n - 1u;
    let ar0 = min(row0, last_row) * p.a_si;
    let ar1 = min(row0 + 1u, last_row) * p.a_si;
    let ar2 = min(row0 + 2u, last_row) * p.a_si;
    let ar3 = min(row0 + 3u, last_row) * p.a_si;
    let bc0 = min(col0, last_col) * p.b_sn;
    let bc1 = min(col0 + 1u, last_col) * p.b_sn;
    let bc2 = min(col0 + 2u, last_col) * p.b_sn;
    let bc3 = min(col0 + 3u, last_col) * p.b_sn;
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var kk = k0; kk < k1; kk = kk + 1u) {
        let ao = kk * p.a_sp;
        let bo = kk * p.b_sk;
        let bv = vec4<f32>(load_b(bc0 + bo), load_b(bc1 + bo), load_b(bc2 + bo), load_b(bc3 + bo));
        acc0 = fma(vec4<f32>(a[ar0 + ao]), bv, acc0);
        acc1 = fma(vec4<f32>(a[ar1 + ao]), bv, acc1);
        acc2 = fma(vec4<f32>(a[ar2 + ao]), bv, acc2);
        acc3 = fma(vec4<f32>(a[ar3 + ao]), bv, acc3);
    }
    store4(split, row0, col0, acc0);
    store4(split, row0 + 1u, col0, acc1);
    store4(split, row0 + 2u, col0, acc2);
    store4(split, row0 + 3u, col0, acc3);
}

// 64x64 of C per 16x16 workgroup, the reduction consumed TILE_K at a time through workgroup
// memory; each thread accumulates rows ty + 16i, columns tx + 16j (as shaders/matmul.wgsl).
const TILE: u32 = 64u;
const TILE_K: u32 = 16u;
var<workgroup> tile_a: array<array<f32, 64>, 16>; // [k][row]
var<workgroup> tile_b: array<array<f32, 64>, 16>; // [k][col]

@compute @workgroup_size(16, 16, 1)
fn product_workgroup(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let tile_row = wid.y * TILE;
    let tile_col = wid.x * TILE;
    let split = wid.z;
    let tx = lid.x;
    let ty = lid.y;
    let flat = ty * 16u + tx;
    let k_begin = split * p.chunk;
    let k_end = min(k_begin + p.chunk, p.k);
    var acc: array<vec4<f32>, 4>;
    for (var i = 0u; i < 4u; i = i + 1u) {
        acc[i] = vec4<f32>(0.0);
    }
    for (var k0 = k_begin; k0 < k_end; k0 = k0 + TILE_K) {
        // 256 threads stage 16x64 of op(A) and of op(B), four elements each; out of range is 0.
        for (var e = 0u; e < 4u; e = e + 1u) {
            let idx = flat + e * 256u;
            let kk = idx % TILE_K;
            let rr = idx / TILE_K;
            let gk = k0 + kk;
            let g_row = tile_row + rr;
            var va = 0.0;
            if (g_row < p.m && gk < k_end) {
                va = a[g_row * p.a_si + gk * p.a_sp];
            }
            tile_a[kk][rr] = va;
            let g_col = tile_col + rr;
            var vb = 0.0;
            if (g_col < p.n && gk < k_end) {
                vb = load_b(gk * p.b_sk + g_col * p.b_sn);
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
            let base = (split * p.m + row) * p.n;
            for (var j = 0u; j < 4u; j = j + 1u) {
                let col = tile_col + tx + 16u * j;
                if (col < p.n) {
                    var x = acc[i][j];
                    if (p.accumulate != 0u) {
                        x = x + c[base + col];
                    }
                    c[base + col] = x;
                }
            }
        }
    }
}

// ---- linear_input_grad (the launcher generates it into the LINEAR placeholder): dX[r, i] =
// Σ_o dY[r, o] · W[o, i] for W [out, in]; here m = rows, n = in, k = out, nb = column groups.
// One invocation owns a column group of dX (8 columns of a dense W, one 32-column block of a
// quantized one) for up to 4 rows and walks o through its split range: each piece of W is
// loaded and dequantized once for all the rows, and with out % 4 == 0 the scales and dY are
// read four values of o per 16-byte load (lavapipe pays per load instruction, not per byte).
// Invocation x is column group x % nb of split range x / nb, so a narrow W still fills
// whole workgroups. W_DENSE (scalar dense reads): 0 f32, 1 f16.
// The generated code reads W and dY through its own wl / wword / dyl / dya: from a4 and w4
// below, or on CPU adapters from texture copies (one vector gather per load on lavapipe, not
// a loop over the lanes: see gpu::kernels::linear_input_grad).
const W_DENSE: u32 = {{W_DENSE}}u;

@group(0) @binding(1) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> w4: array<vec4<u32>>;

// Byte j of a quant word holds element j (low nibble) and element j + 16 (high nibble).
fn nib_lo(q: u32) -> vec4<f32> {
    return vec4<f32>((vec4<u32>(q) >> vec4<u32>(0u, 8u, 16u, 24u)) & vec4<u32>(15u));
}
fn nib_hi(q: u32) -> vec4<f32> {
    return vec4<f32>((vec4<u32>(q) >> vec4<u32>(4u, 12u, 20u, 28u)) & vec4<u32>(15u));
}
fn i8x4(q: u32) -> vec4<f32> {
    return vec4<f32>(bitcast<vec4<i32>>(vec4<u32>(q) << vec4<u32>(24u, 16u, 8u, 0u)) >> vec4<u32>(24u));
}

// Quant-plane slot of block j of W's row o (gpu::tensor::quant_block_slot: rows in tiles of
// 64, block-major inside a tile).
fn quant_slot(o: u32, j: u32) -> u32 {
    let t0 = o & ~63u;
    return t0 * p.nb + j * min(64u, p.k - t0) + (o - t0);
}

{{LINEAR}}

// C[i] (+)= Σ_s partial[s · m · n + i], one element per invocation over a grid_1d grid.
@compute @workgroup_size(64, 1, 1)
fn reduce_splits(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_id) lid: vec3<u32>,
) {
    let i = (wid.x + wid.y * nwg.x) * 64u + lid.x;
    let total = p.m * p.n;
    if (i >= total) {
        return;
    }
    var s = 0.0;
    if (p.accumulate != 0u) {
        s = sum_out[i];
    }
    for (var z = 0u; z < p.splits; z = z + 1u) {
        s = s + a[z * total + i];
    }
    sum_out[i] = s;
}
