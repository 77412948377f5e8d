//! The seeded mutations: bit flips, byte sets, truncations, insertions, deletions, chunk
//! copies, line edits for text formats, and boundary values written into the size, length,
//! offset and count fields that a format's locator (fields.rs) found in the seed.
use navagent_gpu::rng::SplitMix64;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Endian {
    Little,
    Big,
}

/// Where a number sits in a seed.
#[derive(Clone, Copy, Debug)]
pub enum Field {
    /// A binary integer of `width` bytes (1, 2, 4 or 8) at `at`.
    Int {
        at: usize,
        width: usize,
        endian: Endian,
    },
    /// A decimal number written as text, `len` bytes at `at`.
    Text { at: usize, len: usize },
}

/// Numbers written as text in place of a decimal field: integer limits of every width, just
/// past them, floats at the edge of f64, NaN and infinities.
const TEXT_BOUNDARIES: &[&str] = &[
    "0",
    "1",
    "-1",
    "127",
    "128",
    "255",
    "256",
    "-128",
    "32767",
    "65535",
    "65536",
    "2147483647",
    "2147483648",
    "-2147483648",
    "4294967295",
    "4294967296",
    "9223372036854775807",
    "9223372036854775808",
    "-9223372036854775808",
    "18446744073709551615",
    "18446744073709551616",
    "340282366920938463463374607431768211456",
    "1e308",
    "-1e308",
    "1e309",
    "4.9e-324",
    "NaN",
    "nan",
    "inf",
    "-inf",
    "-0",
    "0.5",
    "1.0000000000000002",
    "",
    "-",
    "0x10",
];

/// Boundary values of a `width`-byte integer field; `file_len` and `at` add the values that
/// point exactly at, just past and far past the file's end.
fn int_boundaries(width: usize, file_len: usize, at: usize) -> Vec<u64> {
    let max = if width >= 8 {
        u64::MAX
    } else {
        (1u64 << (8 * width)) - 1
    };
    let mut v = vec![
        0,
        1,
        2,
        max >> 1,
        (max >> 1) + 1,
        max,
        max - 1,
        u32::MAX as u64,
        u32::MAX as u64 + 1,
        u64::MAX,
        u64::MAX - 7,
        file_len as u64,
        file_len as u64 + 1,
        file_len.saturating_sub(at) as u64,
        (file_len as u64).wrapping_neg(),
        1 << 40,
    ];
    for x in &mut v {
        *x &= max;
    }
    v
}

fn write_int(bytes: &mut [u8], at: usize, width: usize, endian: Endian, value: u64) {
    let le = value.to_le_bytes();
    for i in 0..width {
        let Some(b) = bytes.get_mut(at + i) else {
            return;
        };
        *b = match endian {
            Endian::Little => le[i],
            Endian::Big => le[width - 1 - i],
        };
    }
}

/// A byte that parsers treat specially.
fn interesting_byte(rng: &mut SplitMix64) -> u8 {
    const B: [u8; 12] = [
        0, 1, 0x7f, 0x80, 0xff, b'\n', b'"', b',', b'{', b']', b'\\', b'.',
    ];
    if rng.below(2) == 0 {
        B[rng.below(B.len())]
    } else {
        rng.next_u64() as u8
    }
}

/// One mutation of `bytes` in place; `fields` are the seed's located numbers, `text` says the
/// format is line-oriented text.
fn mutate_once(rng: &mut SplitMix64, bytes: &mut Vec<u8>, fields: &[Field], text: bool) {
    let len = bytes.len();
    let pos = |rng: &mut SplitMix64, n: usize| if n == 0 { 0 } else { rng.below(n) };
    // Boundary values in located fields get the largest share: they are where sizes live.
    let kinds = if text { 10 } else { 8 };
    let pick = if !fields.is_empty() && rng.below(3) == 0 {
        0
    } else {
        1 + rng.below(kinds - 1)
    };
    match pick {
        0 => match fields[rng.below(fields.len())] {
            Field::Int { at, width, endian } => {
                let values = int_boundaries(width, len, at);
                let v = if rng.below(8) == 0 {
                    rng.next_u64()
                } else {
                    values[rng.below(values.len())]
                };
                write_int(bytes, at, width, endian, v);
            }
            Field::Text { at, len: n } => {
                if at + n <= bytes.len() {
                    let s = TEXT_BOUNDARIES[rng.below(TEXT_BOUNDARIES.len())];
                    bytes.splice(at..at + n, s.bytes());
                }
            }
        },
        1 if len > 0 => {
            for _ in 0..1 + rng.below(8) {
                let i = pos(rng, len);
                bytes[i] ^= 1 << rng.below(8);
            }
        }
        2 if len > 0 => {
            for _ in 0..1 + rng.below(4) {
                let i = pos(rng, len);
                bytes[i] = interesting_byte(rng);
            }
        }
        3 => {
            // Truncation: anywhere, with a bias to cutting only the tail.
            let keep = if rng.below(2) == 0 {
                pos(rng, len)
            } else {
                len.saturating_sub(1 + pos(rng, 16.min(len.max(1))))
            };
            bytes.truncate(keep);
        }
        4 => {
            let at = pos(rng, len + 1);
            let insert: Vec<u8> = if len > 0 && rng.below(2) == 0 {
                let from = pos(rng, len);
                let n = 1 + pos(rng, 256.min(len - from));
                bytes[from..from + n].to_vec()
            } else {
                (0..1 + rng.below(64))
                    .map(|_| interesting_byte(rng))
                    .collect()
            };
            bytes.splice(at..at, insert);
        }
        5 if len > 0 => {
            let at = pos(rng, len);
            let n = 1 + pos(rng, 64.min(len - at));
            bytes.drain(at..at + n);
        }
        6 if len > 1 => {
            // Copy a chunk over another place (repeats a header, a record, a length).
            let from = pos(rng, len);
            let to = pos(rng, len);
            let n = (1 + pos(rng, 64)).min(len - from).min(len - to);
            let chunk = bytes[from..from + n].to_vec();
            bytes[to..to + n].copy_from_slice(&chunk);
        }
        7 if len > 0 => {
            // A random 1/2/4/8-byte integer anywhere, little-endian.
            let width = 1 << rng.below(4);
            let at = pos(rng, len);
            let values = int_boundaries(width, len, at);
            let v = values[rng.below(values.len())];
            write_int(bytes, at, width, Endian::Little, v);
        }
        8 | 9 => line_edit(rng, bytes),
        _ => {}
    }
}

/// Duplicates, deletes or swaps whole lines (text formats: records are lines).
fn line_edit(rng: &mut SplitMix64, bytes: &mut Vec<u8>) {
    let mut lines: Vec<Vec<u8>> = bytes.split(|&b| b == b'\n').map(<[u8]>::to_vec).collect();
    if lines.is_empty() {
        return;
    }
    let n = lines.len();
    match rng.below(4) {
        0 => {
            let i = rng.below(n);
            let copy = lines[i].clone();
            lines.insert(rng.below(n + 1), copy);
        }
        1 if n > 1 => {
            lines.remove(rng.below(n));
        }
        2 => lines.swap(rng.below(n), rng.below(n)),
        _ => {
            // Split a line in two or join it with the next.
            let i = rng.below(n);
            if rng.below(2) == 0 && !lines[i].is_empty() {
                let cut = rng.below(lines[i].len());
                let tail = lines[i].split_off(cut);
                lines.insert(i + 1, tail);
            } else if i + 1 < n {
                let next = lines.remove(i + 1);
                lines[i].extend(next);
            }
        }
    }
    *bytes = lines.join(&b'\n');
}

/// Applies 1 to 4 stacked mutations (mostly one, so most cases stay close to a real file).
pub fn mutate(rng: &mut SplitMix64, seed: &[u8], fields: &[Field], text: bool) -> Vec<u8> {
    let mut bytes = seed.to_vec();
    let n = match rng.below(8) {
        0..=4 => 1,
        5 | 6 => 2,
        _ => 3 + rng.below(2),
    };
    for _ in 0..n {
        mutate_once(rng, &mut bytes, fields, text);
    }
    bytes
}
