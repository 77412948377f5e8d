//! Crafted model files are errors, never panics, wraps, stack overflows or allocations the
//! file cannot back (issue 18, item 4). Every file is built here, byte by byte: GGUF tensor
//! offsets and sizes near 2^64, deeply nested GGUF arrays, a .pth zip entry whose name runs
//! past the end, a .pth stride-0 tensor of 2^40 elements, sizes whose product overflows, and
//! a pickle nested a million deep.
use std::path::Path;

use navagent_gpu::model::error::ModelError;
use navagent_gpu::model::loaders::gguf::GgufFile;
use navagent_gpu::model::loaders::torch_pth::TorchCheckpoint;

// ------------------------------------------------------------------ GGUF

fn gstr(out: &mut Vec<u8>, s: &str) {
    out.extend((s.len() as u64).to_le_bytes());
    out.extend(s.as_bytes());
}

/// A GGUF v3 file: `kv` is the raw metadata (`n_kv` pairs), one F32 tensor "t" of `dims`
/// at `offset`, then `data` after the (32-byte aligned) header.
fn gguf(n_kv: u64, kv: &[u8], dims: &[u64], offset: u64, data: &[u8]) -> Vec<u8> {
    gguf_typed(0, n_kv, kv, dims, offset, data)
}

/// [`gguf`] with the tensor's ggml type code.
fn gguf_typed(ty: u32, n_kv: u64, kv: &[u8], dims: &[u64], offset: u64, data: &[u8]) -> Vec<u8> {
    let mut b = b"GGUF".to_vec();
    b.extend(3u32.to_le_bytes());
    b.extend(1u64.to_le_bytes()); // tensors
    b.extend(n_kv.to_le_bytes());
    b.extend(kv);
    gstr(&mut b, "t");
    b.extend((dims.len() as u32).to_le_bytes());
    for d in dims {
        b.extend(d.to_le_bytes());
    }
    b.extend(ty.to_le_bytes());
    b.extend(offset.to_le_bytes());
    b.resize(b.len().div_ceil(32) * 32, 0);
    b.extend(data);
    b
}

fn parse_gguf(bytes: Vec<u8>) -> Result<GgufFile, ModelError> {
    GgufFile::parse(Path::new("crafted.gguf"), bytes)
}

/// The error a crafted GGUF must give (GgufFile has no Debug for `expect_err`).
#[track_caller]
fn gguf_error(bytes: Vec<u8>, why: &str) -> ModelError {
    match parse_gguf(bytes) {
        Ok(_) => panic!("accepted: {why}"),
        Err(e) => e,
    }
}

#[test]
fn gguf_a_sane_file_parses() {
    let f = parse_gguf(gguf(0, &[], &[4], 0, &[0u8; 16])).unwrap();
    assert_eq!(f.tensor_bytes(&f.tensors[0]).len(), 16);
}

#[test]
fn gguf_tensor_offset_near_2_pow_64_is_an_error() {
    for offset in [u64::MAX, u64::MAX - 15, 1 << 63] {
        let e = parse_gguf(gguf(0, &[], &[4], offset, &[0u8; 16]))
            .err()
            .unwrap_or_else(|| panic!("offset {offset} accepted"));
        let msg = e.to_string();
        assert!(
            msg.contains("crafted.gguf") && msg.contains("\"t\""),
            "{msg}"
        );
    }
    // An offset that wraps to the start of the file once the data offset is added: in a
    // release build it read header bytes as weights.
    let header = gguf(0, &[], &[4], 0, &[]).len() as u64;
    let e = gguf_error(
        gguf(0, &[], &[4], 0u64.wrapping_sub(header), &[0u8; 16]),
        "a wrapping offset",
    );
    assert!(e.to_string().contains("\"t\""), "{e}");
}

#[test]
fn gguf_dims_whose_product_overflows_are_an_error() {
    for dims in [
        vec![1u64 << 32, 1 << 32, 2],
        vec![u64::MAX, 2],
        vec![1 << 62, 1],
    ] {
        let e = parse_gguf(gguf(0, &[], &dims, 0, &[0u8; 16]))
            .err()
            .unwrap_or_else(|| panic!("dims {dims:?} accepted"));
        assert!(e.to_string().contains("\"t\""), "{e}");
    }
    // A quantized (Q8_0) tensor with no dims at all: one element, not a whole block.
    let e = gguf_error(
        gguf_typed(8, 0, &[], &[], 0, &[0u8; 64]),
        "a 0-dim Q8_0 tensor",
    );
    assert!(e.to_string().contains("\"t\""), "{e}");
}

#[test]
fn gguf_deeply_nested_metadata_arrays_are_an_error() {
    // key "deep": array of array of ... (12 bytes a level), the innermost empty.
    let depth = 200_000;
    let mut kv = Vec::new();
    gstr(&mut kv, "deep");
    kv.extend(9u32.to_le_bytes());
    for _ in 0..depth {
        kv.extend(9u32.to_le_bytes()); // item type: array
        kv.extend(1u64.to_le_bytes()); // one item
    }
    kv.extend(0u32.to_le_bytes()); // innermost item type u8 ...
    kv.extend(0u64.to_le_bytes()); // ... and no items
    let e = gguf_error(
        gguf(1, &kv, &[4], 0, &[0u8; 16]),
        "nesting beyond the limit",
    );
    let msg = e.to_string();
    assert!(msg.contains("deep") && msg.contains("nested"), "{msg}");

    // A few levels are fine.
    let mut kv = Vec::new();
    gstr(&mut kv, "shallow");
    kv.extend(9u32.to_le_bytes());
    kv.extend(9u32.to_le_bytes());
    kv.extend(1u64.to_le_bytes());
    kv.extend(4u32.to_le_bytes());
    kv.extend(1u64.to_le_bytes());
    kv.extend(7u32.to_le_bytes());
    let f = parse_gguf(gguf(1, &kv, &[4], 0, &[0u8; 16])).unwrap();
    assert!(f.get("shallow").is_some());
}

// ------------------------------------------------------------------ .pth (zip and pickle)

/// A stored (uncompressed) zip of `entries`, as torch.save writes them (no CRC check here).
fn zip(entries: &[(&str, &[u8])]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut central = Vec::new();
    for (name, data) in entries {
        let local = out.len() as u32;
        out.extend(b"PK\x03\x04");
        out.extend([20, 0, 0, 0, 0, 0, 0, 0, 0, 0]); // version, flags, method 0, time, date
        out.extend(0u32.to_le_bytes()); // crc
        out.extend((data.len() as u32).to_le_bytes());
        out.extend((data.len() as u32).to_le_bytes());
        out.extend((name.len() as u16).to_le_bytes());
        out.extend(0u16.to_le_bytes());
        out.extend(name.as_bytes());
        out.extend(*data);
        central.extend(b"PK\x01\x02");
        central.extend([20, 0, 20, 0, 0, 0, 0, 0, 0, 0, 0, 0]); // versions, flags, method, time, date
        central.extend(0u32.to_le_bytes());
        central.extend((data.len() as u32).to_le_bytes());
        central.extend((data.len() as u32).to_le_bytes());
        central.extend((name.len() as u16).to_le_bytes());
        central.extend([0u8; 12]); // extra, comment, disk, internal and external attributes
        central.extend(local.to_le_bytes());
        central.extend(name.as_bytes());
    }
    let cd_at = out.len() as u32;
    out.extend(&central);
    out.extend(b"PK\x05\x06");
    out.extend([0u8; 4]);
    out.extend((entries.len() as u16).to_le_bytes());
    out.extend((entries.len() as u16).to_le_bytes());
    out.extend((central.len() as u32).to_le_bytes());
    out.extend(cd_at.to_le_bytes());
    out.extend(0u16.to_le_bytes());
    out
}

/// A pickled int: BININT1, BININT or LONG1 (8 bytes).
fn pint(p: &mut Vec<u8>, v: u64) {
    if v < 256 {
        p.extend([b'K', v as u8]);
    } else if v < 1 << 31 {
        p.push(b'J');
        p.extend((v as u32).to_le_bytes());
    } else {
        p.extend([0x8a, 8]);
        p.extend(v.to_le_bytes());
    }
}

fn pstr(p: &mut Vec<u8>, s: &str) {
    p.push(0x8c);
    p.push(s.len() as u8);
    p.extend(s.as_bytes());
}

/// data.pkl of {"w": tensor(FloatStorage "0", offset 0, size, stride)}.
fn state_dict_pickle(size: &[u64], stride: &[u64]) -> Vec<u8> {
    let mut p = vec![0x80, 2, b'}'];
    pstr(&mut p, "w");
    p.extend(b"ctorch._utils\n_rebuild_tensor_v2\n(");
    p.push(b'(');
    pstr(&mut p, "storage");
    p.extend(b"ctorch\nFloatStorage\n");
    pstr(&mut p, "0");
    pstr(&mut p, "cpu");
    pint(&mut p, 1);
    p.extend(b"tQ");
    pint(&mut p, 0);
    p.push(b'(');
    for &s in size {
        pint(&mut p, s);
    }
    p.extend(b"t(");
    for &s in stride {
        pint(&mut p, s);
    }
    // requires_grad False, empty backward hooks, close the arguments; rebuild; d["w"] = it.
    p.extend(b"t\x89ccollections\nOrderedDict\n)RtRs.");
    p
}

fn pth(pickle: &[u8], storage: &[u8]) -> Vec<u8> {
    zip(&[("archive/data.pkl", pickle), ("archive/data/0", storage)])
}

fn open_pth(bytes: &[u8]) -> Result<TorchCheckpoint, ModelError> {
    TorchCheckpoint::from_bytes(bytes, Path::new("crafted.pth"))
}

#[test]
fn pth_a_sane_file_parses() {
    let storage: Vec<u8> = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let ck = open_pth(&pth(&state_dict_pickle(&[2, 3], &[1, 2]), &storage)).unwrap();
    let w = ck.get("w").unwrap();
    assert_eq!(w.shape, vec![2, 3]);
    assert_eq!(w.data, vec![1.0, 3.0, 5.0, 2.0, 4.0, 6.0]);
}

#[test]
fn pth_zip_name_length_past_the_end_is_an_error() {
    let mut bytes = pth(&state_dict_pickle(&[1], &[1]), &[0u8; 4]);
    // The first central-directory record's name length (offset 28) becomes 0xFFFF.
    let cd = (0..bytes.len())
        .find(|&i| bytes[i..].starts_with(b"PK\x01\x02"))
        .unwrap();
    bytes[cd + 28] = 0xff;
    bytes[cd + 29] = 0xff;
    let e = open_pth(&bytes).expect_err("a name past the end is refused");
    assert!(e.to_string().contains("crafted.pth"), "{e}");
    // The same for the extra-field length and for the local header's name length.
    let mut bytes = pth(&state_dict_pickle(&[1], &[1]), &[0u8; 4]);
    bytes[26] = 0xff;
    bytes[27] = 0xff;
    assert!(open_pth(&bytes).is_err());
    // A central directory offset beyond the file.
    let mut bytes = pth(&state_dict_pickle(&[1], &[1]), &[0u8; 4]);
    let n = bytes.len();
    bytes[n - 6..n - 2].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(open_pth(&bytes).is_err());
}

#[test]
fn pth_stride_0_tensor_of_2_pow_40_elements_is_an_error() {
    let e = open_pth(&pth(&state_dict_pickle(&[1 << 40], &[0]), &[0u8; 4]))
        .expect_err("2^40 elements from a 4-byte storage are refused before allocating");
    let msg = e.to_string();
    assert!(
        msg.contains("\"w\"") && msg.contains("1099511627776"),
        "{msg}"
    );
}

#[test]
fn pth_sizes_whose_product_or_reach_overflows_are_an_error() {
    for (size, stride) in [
        (vec![1u64 << 32, 1 << 32, 2], vec![0u64, 0, 0]),
        (vec![2], vec![1 << 62]),
        (vec![3, 1 << 40], vec![1 << 40, 1 << 30]),
    ] {
        let r = open_pth(&pth(&state_dict_pickle(&size, &stride), &[0u8; 4]));
        assert!(r.is_err(), "size {size:?} stride {stride:?} accepted");
    }
}

#[test]
fn pth_deeply_nested_pickle_is_an_error() {
    // () then TUPLE1 a million times: a tuple nested a million deep, one byte a level.
    let mut p = vec![0x80, 2, b')'];
    p.extend(std::iter::repeat_n(0x85u8, 1_000_000));
    p.push(b'.');
    let e = open_pth(&pth(&p, &[0u8; 4])).expect_err("nesting beyond the limit is refused");
    assert!(e.to_string().contains("nested"), "{e}");
}

#[test]
fn pth_memo_copies_that_double_are_an_error() {
    // A list, memoized; then 40 times: get it twice, pair them, memoize the pair. Each step
    // is 6 bytes and doubles the object: 2^40 elements from a 300-byte pickle.
    let mut p = vec![0x80, 2, b']', b'q', 0];
    for i in 0..40u8 {
        p.extend([b'h', i, b'h', i, 0x86, b'q', i + 1]);
    }
    p.push(b'.');
    let e =
        open_pth(&pth(&p, &[0u8; 4])).expect_err("a pickle that grows beyond its file is refused");
    assert!(e.to_string().contains("crafted.pth"), "{e}");
}
