//! Parsing a GGUF file's bytes: the header, the metadata key/value pairs, the tensor table
//! and the data offset, every length and offset checked against the file before it is used.
use std::collections::BTreeMap;
use std::path::Path;

use super::types::{
    ggml_type_name, GgmlType, GgufTensorInfo, GgufValue, MAX_ARRAY_DEPTH, MIN_TENSOR_INFO_BYTES,
    SUPPORTED,
};
use super::GgufFile;
use crate::model::error::{ModelError, ModelResult};

struct Cursor<'a> {
    path: &'a Path,
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize, what: &str) -> ModelResult<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.bytes.len());
        match end {
            Some(end) => {
                let s = &self.bytes[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => Err(ModelError::Truncated {
                path: self.path.to_path_buf(),
                what: what.to_string(),
                needed: (self.pos as u64).saturating_add(n as u64),
                len: self.bytes.len() as u64,
            }),
        }
    }
    fn u8(&mut self, what: &str) -> ModelResult<u8> {
        Ok(self.take(1, what)?[0])
    }
    fn u16(&mut self, what: &str) -> ModelResult<u16> {
        Ok(u16::from_le_bytes(self.take(2, what)?.try_into().unwrap()))
    }
    fn u32(&mut self, what: &str) -> ModelResult<u32> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().unwrap()))
    }
    fn u64(&mut self, what: &str) -> ModelResult<u64> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().unwrap()))
    }
    fn len(&mut self, what: &str) -> ModelResult<usize> {
        let n = self.u64(what)?;
        // Any length beyond the file is a truncation (or garbage), not an allocation to try.
        if n > self.bytes.len() as u64 {
            return Err(ModelError::Truncated {
                path: self.path.to_path_buf(),
                what: format!("{what} (length {n})"),
                // Saturating: n comes straight from the file and may be near 2^64.
                needed: (self.pos as u64).saturating_add(n),
                len: self.bytes.len() as u64,
            });
        }
        Ok(n as usize)
    }
    fn string(&mut self, what: &str) -> ModelResult<String> {
        let n = self.len(what)?;
        let raw = self.take(n, what)?;
        Ok(String::from_utf8_lossy(raw).into_owned())
    }
    fn format_error(&self, message: String) -> ModelError {
        ModelError::Format {
            path: self.path.to_path_buf(),
            format: "GGUF",
            message,
        }
    }
    /// A value of type `ty`; `depth` counts the arrays it sits in.
    fn value(&mut self, ty: u32, what: &str, depth: usize) -> ModelResult<GgufValue> {
        Ok(match ty {
            0 => GgufValue::U8(self.u8(what)?),
            1 => GgufValue::I8(self.u8(what)? as i8),
            2 => GgufValue::U16(self.u16(what)?),
            3 => GgufValue::I16(self.u16(what)? as i16),
            4 => GgufValue::U32(self.u32(what)?),
            5 => GgufValue::I32(self.u32(what)? as i32),
            6 => GgufValue::F32(f32::from_bits(self.u32(what)?)),
            7 => GgufValue::Bool(self.u8(what)? != 0),
            8 => GgufValue::String(self.string(what)?),
            9 => {
                if depth >= MAX_ARRAY_DEPTH {
                    return Err(self.format_error(format!(
                        "{what}: metadata arrays nested deeper than {MAX_ARRAY_DEPTH} levels \
                         (at byte {}); the file is corrupt or crafted",
                        self.pos
                    )));
                }
                let item_ty = self.u32(what)?;
                let n = self.len(what)?;
                let mut items = Vec::with_capacity(n.min(1 << 20));
                for _ in 0..n {
                    items.push(self.value(item_ty, what, depth + 1)?);
                }
                GgufValue::Array(items)
            }
            10 => GgufValue::U64(self.u64(what)?),
            11 => GgufValue::I64(self.u64(what)? as i64),
            12 => GgufValue::F64(f64::from_bits(self.u64(what)?)),
            other => {
                return Err(
                    self.format_error(format!("{what}: unknown metadata value type {other}"))
                )
            }
        })
    }
}

impl GgufFile {
    pub fn parse(path: &Path, bytes: Vec<u8>) -> ModelResult<GgufFile> {
        let mut c = Cursor {
            path,
            bytes: &bytes,
            pos: 0,
        };
        let magic = c.take(4, "magic")?;
        if magic != b"GGUF" {
            return Err(ModelError::Format {
                path: path.to_path_buf(),
                format: "GGUF",
                message: format!("magic is {magic:?}, not \"GGUF\""),
            });
        }
        let version = c.u32("version")?;
        if !(2..=3).contains(&version) {
            return Err(ModelError::Format {
                path: path.to_path_buf(),
                format: "GGUF",
                message: format!("version {version}; this reader reads versions 2 and 3"),
            });
        }
        let n_tensors = c.len("tensor count")?;
        let n_kv = c.len("metadata count")?;
        let mut metadata = BTreeMap::new();
        for i in 0..n_kv {
            let key = c.string(&format!("metadata key {i}"))?;
            let ty = c.u32(&key)?;
            let value = c.value(ty, &key, 0)?;
            metadata.insert(key, value);
        }
        let mut tensors =
            Vec::with_capacity(n_tensors.min((bytes.len() - c.pos) / MIN_TENSOR_INFO_BYTES));
        for i in 0..n_tensors {
            let name = c.string(&format!("tensor info {i}"))?;
            let n_dims = c.u32(&name)? as usize;
            if n_dims > 4 {
                return Err(ModelError::Format {
                    path: path.to_path_buf(),
                    format: "GGUF",
                    message: format!("tensor {name:?} has {n_dims} dims (at most 4)"),
                });
            }
            let mut dims = Vec::with_capacity(n_dims);
            for _ in 0..n_dims {
                dims.push(c.u64(&name)? as usize);
            }
            let code = c.u32(&name)?;
            let offset = c.u64(&name)?;
            let ggml_type = GgmlType::from_code(code).ok_or_else(|| ModelError::UnknownDType {
                path: path.to_path_buf(),
                tensor: name.clone(),
                dtype: ggml_type_name(code),
                supported: SUPPORTED,
            })?;
            let info = GgufTensorInfo {
                name,
                dims,
                ggml_type,
                offset,
            };
            let (be, bb) = ggml_type.block();
            // Checked: dims come straight from the file (a release build would wrap).
            let numel = info
                .dims
                .iter()
                .try_fold(1usize, |n, &d| n.checked_mul(d))
                .filter(|&n| (n / be).checked_mul(bb).is_some());
            let Some(numel) = numel else {
                return Err(c.format_error(format!(
                    "tensor {:?} dims {:?}: the element count overflows",
                    info.name, info.dims
                )));
            };
            let row = info.dims.first().copied().unwrap_or(1);
            if !numel.is_multiple_of(be) || (be > 1 && !row.is_multiple_of(be)) {
                return Err(ModelError::Format {
                    path: path.to_path_buf(),
                    format: "GGUF",
                    message: format!(
                        "tensor {:?} {:?} rows are not whole {be}-element blocks",
                        info.name, info.dims
                    ),
                });
            }
            tensors.push(info);
        }
        let alignment = metadata
            .get("general.alignment")
            .and_then(GgufValue::as_u64)
            .unwrap_or(32)
            .max(1);
        let file_len = bytes.len() as u64;
        let data_offset = (c.pos as u64)
            .div_ceil(alignment)
            .checked_mul(alignment)
            .ok_or_else(|| {
                c.format_error(format!(
                    "general.alignment {alignment} puts the data section beyond 2^64 bytes"
                ))
            })?;
        for t in &tensors {
            // Checked: an offset near 2^64 would wrap to the header in a release build.
            let end = data_offset
                .checked_add(t.offset)
                .and_then(|e| e.checked_add(t.byte_len() as u64));
            let Some(end) = end else {
                return Err(c.format_error(format!(
                    "tensor {:?}: offset {} + {} bytes after the data section at {data_offset} \
                     overflows 64 bits",
                    t.name,
                    t.offset,
                    t.byte_len()
                )));
            };
            if end > file_len {
                return Err(ModelError::Truncated {
                    path: path.to_path_buf(),
                    what: format!("tensor {:?} (offset {})", t.name, t.offset),
                    needed: end,
                    len: file_len,
                });
            }
        }
        Ok(GgufFile {
            path: path.to_path_buf(),
            version,
            metadata,
            tensors,
            alignment,
            data_offset: data_offset as usize,
            bytes,
        })
    }
}
