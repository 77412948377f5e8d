//! Locators: each walks a seed of its format leniently (stopping where the seed stops making
//! sense) and lists the size, length, offset and count fields it passed, for the boundary
//! mutations. Written from the formats' specifications, not from the project's readers.
use super::mutate::{Endian, Field};

fn le(at: usize, width: usize) -> Field {
    Field::Int {
        at,
        width,
        endian: Endian::Little,
    }
}

fn be(at: usize, width: usize) -> Field {
    Field::Int {
        at,
        width,
        endian: Endian::Big,
    }
}

fn get_le(b: &[u8], at: usize, width: usize) -> Option<u64> {
    let s = b.get(at..at.checked_add(width)?)?;
    Some(s.iter().rev().fold(0u64, |v, &x| (v << 8) | x as u64))
}

fn get_be(b: &[u8], at: usize, width: usize) -> Option<u64> {
    let s = b.get(at..at.checked_add(width)?)?;
    Some(s.iter().fold(0u64, |v, &x| (v << 8) | x as u64))
}

/// Every decimal number in a text (JSON lines, CSV-like graph files, safetensors headers).
pub fn text_numbers(b: &[u8], offset: usize) -> Vec<Field> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < b.len() {
        if b[i].is_ascii_digit() || (b[i] == b'-' && b.get(i + 1).is_some_and(u8::is_ascii_digit)) {
            let start = i;
            i += 1;
            while i < b.len() && (b[i].is_ascii_digit() || b"._eE+-".contains(&b[i])) {
                i += 1;
            }
            out.push(Field::Text {
                at: offset + start,
                len: i - start,
            });
        } else {
            i += 1;
        }
    }
    out
}

/// GGUF (ggml's gguf.md): version, counts, every key/string length, value and array item
/// types, array lengths, and each tensor's name length, dims count, dims, type and offset.
pub fn gguf(b: &[u8]) -> Vec<Field> {
    let mut f = vec![le(4, 4), le(8, 8), le(16, 8)];
    let (Some(n_tensors), Some(n_kv)) = (get_le(b, 8, 8), get_le(b, 16, 8)) else {
        return f;
    };
    let mut pos = 24usize;
    let string = |pos: &mut usize, f: &mut Vec<Field>| -> Option<()> {
        let n = get_le(b, *pos, 8)? as usize;
        f.push(le(*pos, 8));
        *pos = pos.checked_add(8 + n).filter(|&e| e <= b.len())?;
        Some(())
    };
    fn value(
        b: &[u8],
        ty: u64,
        pos: &mut usize,
        f: &mut Vec<Field>,
        string: &dyn Fn(&mut usize, &mut Vec<Field>) -> Option<()>,
        depth: usize,
    ) -> Option<()> {
        let size = match ty {
            0 | 1 | 7 => 1,
            2 | 3 => 2,
            4..=6 => 4,
            10..=12 => 8,
            8 => return string(pos, f),
            9 if depth < 4 => {
                let item = get_le(b, *pos, 4)?;
                f.push(le(*pos, 4));
                let n = get_le(b, *pos + 4, 8)?;
                f.push(le(*pos + 4, 8));
                *pos += 12;
                for _ in 0..n.min(b.len() as u64) {
                    value(b, item, pos, f, string, depth + 1)?;
                }
                return Some(());
            }
            _ => return None,
        };
        *pos = pos.checked_add(size).filter(|&e| e <= b.len())?;
        Some(())
    }
    let mut walk = || -> Option<()> {
        for _ in 0..n_kv.min(b.len() as u64) {
            string(&mut pos, &mut f)?;
            let ty = get_le(b, pos, 4)?;
            f.push(le(pos, 4));
            pos += 4;
            value(b, ty, &mut pos, &mut f, &string, 0)?;
        }
        for _ in 0..n_tensors.min(b.len() as u64) {
            string(&mut pos, &mut f)?;
            let n_dims = get_le(b, pos, 4)?;
            f.push(le(pos, 4));
            pos += 4;
            for _ in 0..n_dims.min(8) {
                f.push(le(pos, 8));
                pos += 8;
            }
            f.push(le(pos, 4)); // ggml type
            f.push(le(pos + 4, 8)); // offset
            pos += 12;
        }
        Some(())
    };
    walk();
    f.retain(|x| matches!(x, Field::Int { at, width, .. } if at + width <= b.len()));
    f
}

/// safetensors: the u64 header length, then every number of the JSON header (shapes,
/// data_offsets).
pub fn safetensors(b: &[u8]) -> Vec<Field> {
    let mut f = vec![le(0, 8)];
    if let Some(n) = get_le(b, 0, 8) {
        let end = (8 + n as usize).min(b.len());
        f.extend(text_numbers(&b[8.min(end)..end], 8));
    }
    f
}

/// A pickle (protocol 2+) from `start` to its STOP: the arguments of opcodes that carry a
/// length, an index or an integer. Returns the fields and where the pickle ended.
pub fn pickle(b: &[u8], start: usize, f: &mut Vec<Field>) -> Option<usize> {
    let mut pos = start;
    loop {
        let op = *b.get(pos)?;
        pos += 1;
        let (width, skip_len) = match op {
            b'.' => return Some(pos),
            0x80 | b'q' | b'h' | b'K' => (1, false),
            0x95 => (8, false),
            b'r' | b'j' | b'J' => (4, false),
            b'M' => (2, false),
            b'X' | b'T' | b'B' => (4, true),
            0x8c | b'U' | b'C' | 0x8a => (1, true),
            b'G' => {
                pos += 8;
                continue;
            }
            b'c' => {
                for _ in 0..2 {
                    pos += b.get(pos..)?.iter().position(|&c| c == b'\n')? + 1;
                }
                continue;
            }
            _ => (0, false),
        };
        if width > 0 {
            f.push(le(pos, width));
            let n = get_le(b, pos, width)? as usize;
            pos += width;
            if skip_len {
                pos = pos.checked_add(n)?;
            }
        }
    }
}

/// torch.save's zip: end-of-central-directory counts, size and offset; each central record's
/// method, sizes, name/extra/comment lengths and local offset; each local header's method,
/// sizes and name/extra lengths; and the pickle inside `*/data.pkl`.
pub fn zip(b: &[u8]) -> Vec<Field> {
    let mut f = Vec::new();
    let Some(eocd) = (0..b.len().saturating_sub(21))
        .rev()
        .find(|&i| b[i..].starts_with(b"PK\x05\x06"))
    else {
        return f;
    };
    f.extend([
        le(eocd + 8, 2),
        le(eocd + 10, 2),
        le(eocd + 12, 4),
        le(eocd + 16, 4),
    ]);
    let mut at = get_le(b, eocd + 16, 4).unwrap_or(0) as usize;
    while b.get(at..).is_some_and(|s| s.starts_with(b"PK\x01\x02")) {
        f.extend([10, 20, 24, 28, 30, 32, 42].map(|o| {
            le(
                at + o,
                if o >= 20 && o != 28 && o != 30 && o != 32 {
                    4
                } else {
                    2
                },
            )
        }));
        let name_len = get_le(b, at + 28, 2).unwrap_or(0) as usize;
        let extra = get_le(b, at + 30, 2).unwrap_or(0) as usize
            + get_le(b, at + 32, 2).unwrap_or(0) as usize;
        let name = b.get(at + 46..at + 46 + name_len).unwrap_or_default();
        let local = get_le(b, at + 42, 4).unwrap_or(0) as usize;
        f.extend(
            [8, 18, 22, 26, 28].map(|o| le(local + o, if o == 18 || o == 22 { 4 } else { 2 })),
        );
        if name.ends_with(b"data.pkl") {
            let start = local
                + 30
                + get_le(b, local + 26, 2).unwrap_or(0) as usize
                + get_le(b, local + 28, 2).unwrap_or(0) as usize;
            pickle(b, start, &mut f);
        }
        at += 46 + name_len + extra;
    }
    f.retain(|x| matches!(x, Field::Int { at, width, .. } if at + width <= b.len()));
    f
}

/// torch.save's legacy layout: five pickles, then per storage an i64 element count and its
/// bytes (the element size is guessed as the one that lands on the next count or the end).
pub fn legacy_pth(b: &[u8]) -> Vec<Field> {
    let mut f = Vec::new();
    let mut pos = 0;
    for _ in 0..5 {
        match pickle(b, pos, &mut f) {
            Some(end) => pos = end,
            None => return f,
        }
    }
    while let Some(n) = get_le(b, pos, 8) {
        f.push(le(pos, 8));
        let lands = |size: u64| {
            let end = (pos as u64 + 8).checked_add(n.checked_mul(size)?)?;
            (end == b.len() as u64 || get_le(b, end as usize, 8).is_some_and(|m| m < 1 << 32))
                .then_some(end as usize)
        };
        match [4, 2, 8].into_iter().find_map(lands) {
            Some(end) => pos = end,
            None => break,
        }
    }
    f
}

/// PNG: every chunk's length, IHDR's width, height, bit depth, colour type and interlace.
pub fn png(b: &[u8]) -> Vec<Field> {
    let mut f = Vec::new();
    let mut at = 8;
    while let Some(n) = get_be(b, at, 4) {
        f.push(be(at, 4));
        if b.get(at + 4..at + 8) == Some(b"IHDR") {
            f.extend([
                be(at + 8, 4),
                be(at + 12, 4),
                be(at + 16, 1),
                be(at + 17, 1),
                be(at + 20, 1),
            ]);
        }
        at += 12 + n as usize;
    }
    f.retain(|x| matches!(x, Field::Int { at, width, .. } if at + width <= b.len()));
    f
}

/// JPEG: every marker segment's length; a frame header's precision, height, width, component
/// count and sampling factors; a scan header's component count; Huffman table counts.
pub fn jpeg(b: &[u8]) -> Vec<Field> {
    let mut f = Vec::new();
    let mut at = 2;
    while b.get(at) == Some(&0xFF) {
        let marker = b.get(at + 1).copied().unwrap_or(0);
        let Some(len) = get_be(b, at + 2, 2) else {
            break;
        };
        f.push(be(at + 2, 2));
        let body = at + 4;
        match marker {
            0xC0..=0xC3 => {
                f.extend([
                    be(body, 1),
                    be(body + 1, 2),
                    be(body + 3, 2),
                    be(body + 5, 1),
                ]);
                let n = b.get(body + 5).copied().unwrap_or(0) as usize;
                f.extend((0..n).map(|c| be(body + 6 + 3 * c + 1, 1)));
            }
            0xC4 => f.extend((0..16).map(|i| be(body + 1 + i, 1))),
            0xDA => f.push(be(body, 1)),
            _ => {}
        }
        at += 2 + len as usize;
        if marker == 0xDA {
            // Entropy-coded data runs to the next marker that is not a stuffed 0 or a restart.
            while at + 1 < b.len()
                && !(b[at] == 0xFF && b[at + 1] != 0 && !(0xD0..=0xD7).contains(&b[at + 1]))
            {
                at += 1;
            }
        }
    }
    f.retain(|x| matches!(x, Field::Int { at, width, .. } if at + width <= b.len()));
    f
}

/// CRC-32 (ISO 3309, as PNG uses it), bit by bit: seeds are small.
fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// Recomputes the CRC of every PNG chunk that lies wholly inside the file.
pub fn png_fix_crcs(b: &mut [u8]) {
    let mut at = 8;
    while let Some(n) = get_be(b, at, 4) {
        let Some(end) = (at + 8)
            .checked_add(n as usize)
            .filter(|&e| e + 4 <= b.len())
        else {
            return;
        };
        let crc = crc32(&b[at + 4..end]);
        b[end..end + 4].copy_from_slice(&crc.to_be_bytes());
        at = end + 4;
    }
}
