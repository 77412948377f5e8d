//! Element types on the device and the host-side conversions into and out of their device
//! layouts (f16 packing, GGUF block repacking, dequantization).

/// Element types on the device. F16 is stored two to a u32 (element `i` in word `i / 2`, low
/// half first) and read with `unpack2x16float`, so no `shader-f16` feature is needed.
///
/// The quantized dtypes hold GGUF (ggml) blocks of 32 consecutive elements of a row, repacked
/// on upload so the kernels can use 16-byte loads: a *quant plane* (each block owns
/// `quant_words()` u32 words, the block's bytes in ggml order, at the slot
/// [`quant_block_slot`] gives: rows in tiles of [`QUANT_ROW_TILE`], block-major inside a
/// tile, so the GEMV lanes that each own some of a tile's rows read one ascending stream),
/// then a *scale plane* (one u32 per block, block-major: the scale of block `j` of row `r` at
/// `blocks * quant_words() + j * rows + r`, so the scales of consecutive rows at one block
/// are adjacent and a kernel owning 4 rows reads them with one 16-byte load): Q8_0 and Q4_0 hold the
/// scale `d` as f32, Q4_1 holds `d` (low half) and the minimum `m` (high half) as two f16.
/// A row's length must be a multiple of 32 so blocks never straddle rows.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    F32,
    F16,
    U32,
    /// x = d · q, q a signed byte.
    Q8_0,
    /// x = d · (q - 8), q a nibble: byte j of a block holds element j (low) and j + 16 (high).
    Q4_0,
    /// x = d · q + m, nibbles as in Q4_0.
    Q4_1,
}

/// Elements per quantized block (ggml's QK8_0 = QK4_0 = QK4_1 = 32).
pub const QUANT_BLOCK: usize = 32;

/// Rows per tile of the quant plane: the 8 lanes of a qmatmul subgroup own 64 consecutive
/// rows (8 each), so block `j` of all of them is one contiguous run. Row-major blocks put
/// the lanes' loads 64 rows apart: 64 interleaved streams, more than a CPU's prefetchers
/// follow (a 576x49152 Q4_1 GEMV past the cache ran 1.25x slower on lavapipe).
pub const QUANT_ROW_TILE: usize = 64;

/// Quant-plane slot (in blocks) of block `j` of row `r` of a tensor with `rows` rows of `nb`
/// blocks: tile `t0 = r - r % QUANT_ROW_TILE` starts at `t0 · nb`, and inside it block `j` of
/// its `width` rows (QUANT_ROW_TILE, fewer in a last partial tile) is `width` slots long.
pub fn quant_block_slot(r: usize, j: usize, rows: usize, nb: usize) -> usize {
    let t0 = r - r % QUANT_ROW_TILE;
    let width = QUANT_ROW_TILE.min(rows - t0);
    t0 * nb + j * width + (r - t0)
}

impl DType {
    /// Bytes a buffer needs for `numel` elements (rounded up to whole u32 words).
    /// Saturates instead of wrapping, so a size too large for any adapter stays too large.
    pub fn storage_bytes(self, numel: usize) -> u64 {
        let bytes = match self {
            DType::F32 | DType::U32 => numel.saturating_mul(4),
            DType::F16 => numel.div_ceil(2).saturating_mul(4),
            // Quant plane + scale plane, padded to whole vec4<u32> for 16-byte loads.
            DType::Q8_0 | DType::Q4_0 | DType::Q4_1 => {
                let blocks = numel.div_ceil(QUANT_BLOCK);
                blocks
                    .saturating_mul(self.quant_words() + 1)
                    .div_ceil(4)
                    .saturating_mul(16)
            }
        };
        // wgpu refuses zero-sized bindings; keep one word.
        bytes.max(4) as u64
    }

    /// The word pattern of a quiet NaN (used to poison outputs).
    pub(crate) fn nan_word(self) -> u32 {
        match self {
            DType::F32 => 0x7fc0_0000,
            DType::F16 => 0x7e00_7e00,
            DType::U32 => 0xffff_ffff,
            // NaN scales (f32, or both f16 halves) poison every element of the block.
            DType::Q8_0 | DType::Q4_0 => 0x7fc0_0000,
            DType::Q4_1 => 0x7e00_7e00,
        }
    }

    pub fn is_quantized(self) -> bool {
        matches!(self, DType::Q8_0 | DType::Q4_0 | DType::Q4_1)
    }

    /// u32 words of one block in the quant plane (0 for unquantized dtypes).
    pub fn quant_words(self) -> usize {
        match self {
            DType::Q8_0 => 8,
            DType::Q4_0 | DType::Q4_1 => 4,
            _ => 0,
        }
    }

    /// Bytes of one block in a GGUF file (d and m are f16 there).
    pub fn ggml_block_bytes(self) -> usize {
        match self {
            DType::Q8_0 => 34,
            DType::Q4_0 => 18,
            DType::Q4_1 => 20,
            _ => 0,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F16 => "f16",
            DType::U32 => "u32",
            DType::Q8_0 => "q8_0",
            DType::Q4_0 => "q4_0",
            DType::Q4_1 => "q4_1",
        }
    }
}

pub fn pack_f16(data: &[half::f16]) -> Vec<u32> {
    data.chunks(2)
        .map(|p| {
            let lo = p[0].to_bits() as u32;
            let hi = p.get(1).map_or(0, |h| h.to_bits() as u32);
            lo | (hi << 16)
        })
        .collect()
}

pub fn unpack_f16(words: &[u32], n: usize) -> Vec<half::f16> {
    (0..n)
        .map(|i| half::f16::from_bits((words[i / 2] >> (16 * (i % 2))) as u16))
        .collect()
}

fn f16_bits(lo: u8, hi: u8) -> f32 {
    half::f16::from_bits(u16::from_le_bytes([lo, hi])).to_f32()
}

/// GGUF block bytes to the device layout of [`DType`] (quant plane, then scale plane, padded
/// to whole vec4<u32>).
/// `row_len` is the elements of one row (a multiple of 32).
pub fn repack_ggml_blocks(dtype: DType, ggml: &[u8], row_len: usize) -> Vec<u32> {
    let bb = dtype.ggml_block_bytes();
    let qw = dtype.quant_words();
    assert!(
        bb > 0,
        "repack_ggml_blocks: {} is not a block format",
        dtype.name()
    );
    let blocks = ggml.len() / bb;
    let nb = row_len / QUANT_BLOCK;
    let rows = blocks / nb.max(1);
    let mut words = vec![0u32; (blocks * (qw + 1)).div_ceil(4) * 4];
    let (quants, scales) = words.split_at_mut(blocks * qw);
    for (b, blk) in ggml.chunks_exact(bb).enumerate() {
        let (scale_word, qs) = match dtype {
            DType::Q4_1 => (
                u32::from_le_bytes([blk[0], blk[1], blk[2], blk[3]]),
                &blk[4..],
            ),
            _ => (f16_bits(blk[0], blk[1]).to_bits(), &blk[2..]),
        };
        let (r, j) = (b / nb, b % nb);
        scales[j * rows + r] = scale_word;
        let slot = quant_block_slot(r, j, rows, nb);
        for (w, q) in quants[slot * qw..(slot + 1) * qw]
            .iter_mut()
            .zip(qs.chunks_exact(4))
        {
            *w = u32::from_le_bytes([q[0], q[1], q[2], q[3]]);
        }
    }
    words
}

/// The values of a device-layout quantized tensor of `n` elements in rows of `row_len`,
/// dequantized on the host.
pub fn dequantize_words(dtype: DType, words: &[u32], n: usize, row_len: usize) -> Vec<f32> {
    let qw = dtype.quant_words();
    let blocks = n.div_ceil(QUANT_BLOCK);
    let scale_base = blocks * qw;
    let nb = (row_len / QUANT_BLOCK).max(1);
    let rows = blocks / nb;
    let mut out = Vec::with_capacity(blocks * QUANT_BLOCK);
    for b in 0..blocks {
        let (r, j) = (b / nb, b % nb);
        let slot = quant_block_slot(r, j, rows, nb);
        let bytes: Vec<u8> = words[slot * qw..(slot + 1) * qw]
            .iter()
            .flat_map(|w| w.to_le_bytes())
            .collect();
        let s = words[scale_base + j * rows + r];
        match dtype {
            DType::Q8_0 => {
                let d = f32::from_bits(s);
                out.extend(bytes.iter().map(|&q| d * (q as i8) as f32));
            }
            DType::Q4_0 | DType::Q4_1 => {
                let (d, m) = if dtype == DType::Q4_1 {
                    (
                        half::f16::from_bits(s as u16).to_f32(),
                        half::f16::from_bits((s >> 16) as u16).to_f32(),
                    )
                } else {
                    (f32::from_bits(s), -8.0 * f32::from_bits(s))
                };
                for half_sel in 0..2 {
                    for &q in &bytes {
                        let nib = if half_sel == 0 { q & 0xf } else { q >> 4 };
                        out.push(d * nib as f32 + m);
                    }
                }
            }
            _ => unreachable!("dequantize_words: {} is not quantized", dtype.name()),
        }
    }
    out.truncate(n);
    out
}
