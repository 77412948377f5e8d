//! The two containers: the legacy format (a sequence of pickles, then raw storages) and the
//! zip archive (`archive/data.pkl` plus `archive/data/<key>`, stored uncompressed).

use std::collections::{BTreeMap, HashMap};

use super::pickle::{tensor_entries, unpickle, Reader, Value};
use super::tensors::{element_size, materialize};
use super::TorchTensor;

pub(super) const LEGACY_MAGIC: i64 = 0x1950_a86a_20f9_469c_fc6c_u128 as i64;

pub(super) fn read_legacy_format(bytes: &[u8]) -> Result<BTreeMap<String, TorchTensor>, String> {
    let mut r = Reader { bytes, pos: 0 };
    match unpickle(&mut r) {
        Ok(Value::Int(m)) if m == LEGACY_MAGIC => {}
        _ => return Err("no torch magic number at the start (not a .pth/.pt file)".into()),
    }
    unpickle(&mut r)?; // protocol version
    unpickle(&mut r)?; // system info
    let entries = tensor_entries(unpickle(&mut r)?)?;
    let keys = match unpickle(&mut r)? {
        Value::List(k) => k,
        other => return Err(format!("storage key list is {other:?}")),
    };
    let types: HashMap<&str, &str> = entries
        .iter()
        .map(|(_, t)| (t.storage_key.as_str(), t.storage_type.as_str()))
        .collect();
    let mut storages: HashMap<String, &[u8]> = HashMap::new();
    for key in keys {
        let Value::Str(key) = key else {
            return Err("a storage key is not a string".into());
        };
        let numel = r.i64()?;
        let ty = types.get(key.as_str()).copied().unwrap_or("FloatStorage");
        let n = usize::try_from(numel).map_err(|_| format!("storage {key}: size {numel}"))?;
        let bytes = n
            .checked_mul(element_size(ty)?)
            .ok_or(format!("storage {key}: {numel} elements overflow"))?;
        let raw = r.take(bytes)?;
        storages.insert(key, raw);
    }
    entries
        .iter()
        .map(|(name, t)| Ok((name.clone(), materialize(name, t, &storages)?)))
        .collect()
}

/// Entries of a zip archive that are stored uncompressed (torch.save writes them that way).
pub(super) fn zip_entries(bytes: &[u8]) -> Result<HashMap<String, &[u8]>, String> {
    // Every field is read through `get`: sizes and offsets come straight from the file.
    let field = |at: usize, n: usize, what: &str| -> Result<usize, String> {
        let b = at
            .checked_add(n)
            .and_then(|end| bytes.get(at..end))
            .ok_or(format!(
                "zip: {what} at byte {at} lies beyond the end (truncated?)"
            ))?;
        Ok(b.iter().rev().fold(0usize, |v, &x| (v << 8) | x as usize))
    };
    let eocd = (0..bytes.len().saturating_sub(21))
        .rev()
        .find(|&i| bytes[i..].starts_with(b"PK\x05\x06"))
        .ok_or("zip: no end-of-central-directory record (truncated?)")?;
    let count = field(eocd + 10, 2, "entry count")?;
    let mut at = field(eocd + 16, 4, "central directory offset")?;
    let mut out = HashMap::new();
    for _ in 0..count {
        if !bytes
            .get(at..)
            .is_some_and(|b| b.starts_with(b"PK\x01\x02"))
        {
            return Err("zip: bad central directory (zip64 archives are not supported)".into());
        }
        let method = field(at + 10, 2, "compression method")?;
        let size = field(at + 20, 4, "entry size")?;
        let name_len = field(at + 28, 2, "name length")?;
        let extra_len = field(at + 30, 2, "extra field length")?;
        let comment_len = field(at + 32, 2, "comment length")?;
        let local = field(at + 42, 4, "local header offset")?;
        let name = bytes.get(at + 46..at + 46 + name_len).ok_or(format!(
            "zip: an entry name of {name_len} bytes at byte {} runs past the end (truncated?)",
            at + 46
        ))?;
        let name = String::from_utf8_lossy(name).into_owned();
        at += 46 + name_len + extra_len + comment_len;
        if method != 0 {
            return Err(format!("zip: entry {name} is compressed (method {method})"));
        }
        let local_name =
            field(local + 26, 2, "local name length").map_err(|e| format!("{e}: entry {name}"))?;
        let local_extra =
            field(local + 28, 2, "local extra length").map_err(|e| format!("{e}: entry {name}"))?;
        let start = local + 30 + local_name + local_extra;
        let data = bytes
            .get(start..start + size)
            .ok_or(format!("zip: entry {name} is truncated"))?;
        out.insert(name, data);
    }
    Ok(out)
}

pub(super) fn read_zip_format(bytes: &[u8]) -> Result<BTreeMap<String, TorchTensor>, String> {
    let entries = zip_entries(bytes)?;
    let (pkl_name, pkl) = entries
        .iter()
        .find(|(n, _)| n.ends_with("/data.pkl"))
        .ok_or("zip: no */data.pkl entry")?;
    let prefix = &pkl_name[..pkl_name.len() - "data.pkl".len()];
    let tensors = tensor_entries(unpickle(&mut Reader { bytes: pkl, pos: 0 })?)?;
    let mut storages: HashMap<String, &[u8]> = HashMap::new();
    for (_, t) in &tensors {
        let entry = format!("{prefix}data/{}", t.storage_key);
        let raw = entries
            .get(&entry)
            .ok_or(format!("zip: storage entry {entry} is missing"))?;
        storages.insert(t.storage_key.clone(), raw);
    }
    tensors
        .iter()
        .map(|(name, t)| Ok((name.clone(), materialize(name, t, &storages)?)))
        .collect()
}
