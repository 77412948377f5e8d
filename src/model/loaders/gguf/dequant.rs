//! ggml's host dequantization of the block formats, used for checks and the f32 fallback.
use super::types::GgmlType;
use crate::gpu::dtype::QUANT_BLOCK;

fn f16_at(b: &[u8], i: usize) -> f32 {
    half::f16::from_bits(u16::from_le_bytes([b[i], b[i + 1]])).to_f32()
}

/// ggml's reference dequantization (`dequantize_row_*` in ggml-quants.c) on the host.
pub fn dequantize_ggml(ty: GgmlType, bytes: &[u8]) -> Vec<f32> {
    let (be, bb) = ty.block();
    let mut out = Vec::with_capacity(bytes.len() / bb * be);
    for blk in bytes.chunks_exact(bb) {
        match ty {
            GgmlType::F32 => out.push(f32::from_le_bytes(blk.try_into().unwrap())),
            GgmlType::F16 => out.push(f16_at(blk, 0)),
            GgmlType::BF16 => out.push(f32::from_bits(
                (u16::from_le_bytes([blk[0], blk[1]]) as u32) << 16,
            )),
            GgmlType::Q8_0 => {
                let d = f16_at(blk, 0);
                out.extend(blk[2..].iter().map(|&q| (q as i8) as f32 * d));
            }
            GgmlType::Q4_0 | GgmlType::Q4_1 => {
                let d = f16_at(blk, 0);
                let (m, qs) = if ty == GgmlType::Q4_1 {
                    (f16_at(blk, 2), &blk[4..])
                } else {
                    (0.0, &blk[2..])
                };
                let off = if ty == GgmlType::Q4_0 { 8 } else { 0 };
                for shift in [0, 4] {
                    for &q in qs {
                        let v = ((q >> shift) & 0xf) as i32 - off;
                        out.push(if ty == GgmlType::Q4_1 {
                            v as f32 * d + m
                        } else {
                            v as f32 * d
                        });
                    }
                }
            }
        }
    }
    out
}

/// Elements per ggml block of a device quantized dtype (re-exported for loaders).
pub const BLOCK: usize = QUANT_BLOCK;
