//! GGUF (v2 and v3) reader: metadata, tensor infos, alignment, and the tensors' bytes.
//!
//! Layout (ggml's gguf.md): magic "GGUF", version u32, tensor count u64, metadata count u64,
//! metadata key/value pairs, tensor infos (name, dims innermost first, ggml type, offset),
//! padding to `general.alignment` (default 32), then the tensor data. All little-endian.
//! A tensor's `dims` are ggml's `ne` order: `dims[0]` is the contiguous one, so a Linear
//! weight `[out, in]` row-major is stored with `dims = [in, out]`.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::gpu::dtype::QUANT_BLOCK;
use crate::gpu::DType;
use crate::model::error::{io_err, ModelError, ModelResult};

/// A metadata value.
#[derive(Clone, Debug, PartialEq)]
pub enum GgufValue {
    U8(u8),
    I8(i8),
    U16(u16),
    I16(i16),
    U32(u32),
    I32(i32),
    U64(u64),
    I64(i64),
    F32(f32),
    F64(f64),
    Bool(bool),
    String(String),
    Array(Vec<GgufValue>),
}

impl GgufValue {
    pub fn as_u64(&self) -> Option<u64> {
        Some(match *self {
            GgufValue::U8(v) => v as u64,
            GgufValue::U16(v) => v as u64,
            GgufValue::U32(v) => v as u64,
            GgufValue::U64(v) => v,
            GgufValue::I8(v) if v >= 0 => v as u64,
            GgufValue::I16(v) if v >= 0 => v as u64,
            GgufValue::I32(v) if v >= 0 => v as u64,
            GgufValue::I64(v) if v >= 0 => v as u64,
            _ => return None,
        })
    }
    pub fn as_i64(&self) -> Option<i64> {
        match *self {
            GgufValue::I8(v) => Some(v as i64),
            GgufValue::I16(v) => Some(v as i64),
            GgufValue::I32(v) => Some(v as i64),
            GgufValue::I64(v) => Some(v),
            _ => self.as_u64().map(|v| v as i64),
        }
    }
    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            GgufValue::F32(v) => Some(v as f64),
            GgufValue::F64(v) => Some(v),
            _ => self.as_i64().map(|v| v as f64),
        }
    }
    pub fn as_str(&self) -> Option<&str> {
        match self {
            GgufValue::String(s) => Some(s),
            _ => None,
        }
    }
    pub fn as_bool(&self) -> Option<bool> {
        match *self {
            GgufValue::Bool(b) => Some(b),
            _ => None,
        }
    }
    pub fn as_array(&self) -> Option<&[GgufValue]> {
        match self {
            GgufValue::Array(a) => Some(a),
            _ => None,
        }
    }
}

/// ggml tensor types this reader knows (the numbers are ggml's `GGML_TYPE_*`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GgmlType {
    F32,
    F16,
    Q4_0,
    Q4_1,
    Q8_0,
    BF16,
}

impl GgmlType {
    fn from_code(code: u32) -> Option<GgmlType> {
        Some(match code {
            0 => GgmlType::F32,
            1 => GgmlType::F16,
            2 => GgmlType::Q4_0,
            3 => GgmlType::Q4_1,
            8 => GgmlType::Q8_0,
            30 => GgmlType::BF16,
            _ => return None,
        })
    }

    /// (elements, bytes) of one block.
    fn block(self) -> (usize, usize) {
        match self {
            GgmlType::F32 => (1, 4),
            GgmlType::F16 | GgmlType::BF16 => (1, 2),
            GgmlType::Q4_0 => (32, 18),
            GgmlType::Q4_1 => (32, 20),
            GgmlType::Q8_0 => (32, 34),
        }
    }

    /// The device dtype that keeps this type's blocks as they are (quantized types only).
    pub fn device_dtype(self) -> Option<DType> {
        match self {
            GgmlType::Q4_0 => Some(DType::Q4_0),
            GgmlType::Q4_1 => Some(DType::Q4_1),
            GgmlType::Q8_0 => Some(DType::Q8_0),
            _ => None,
        }
    }
}

const SUPPORTED: &str = "F32, F16, BF16, Q8_0, Q4_0, Q4_1";

/// Deepest nesting of metadata arrays read (real files nest none; ggml's reader refuses any):
/// the reader recurses once per level, so a crafted file must not choose the depth.
pub const MAX_ARRAY_DEPTH: usize = 8;

/// Bytes of a tensor info without its name: dims count, one dim, type, offset.
const MIN_TENSOR_INFO_BYTES: usize = 8 + 4 + 8 + 4 + 8;

fn ggml_type_name(code: u32) -> String {
    let known = [
        "F32", "F16", "Q4_0", "Q4_1", "Q4_2", "Q4_3", "Q5_0", "Q5_1", "Q8_0", "Q8_1", "Q2_K",
        "Q3_K", "Q4_K", "Q5_K", "Q6_K", "Q8_K",
    ];
    known.get(code as usize).map_or_else(
        || format!("ggml type {code}"),
        |s| format!("{s} (ggml type {code})"),
    )
}

#[derive(Clone, Debug)]
pub struct GgufTensorInfo {
    pub name: String,
    /// ggml order: `dims[0]` is contiguous.
    pub dims: Vec<usize>,
    pub ggml_type: GgmlType,
    /// Byte offset from the start of the data section.
    pub offset: u64,
}

impl GgufTensorInfo {
    pub fn numel(&self) -> usize {
        self.dims.iter().product()
    }
    /// Row-major shape (outermost first), e.g. `[out, in]` for a Linear weight.
    pub fn shape(&self) -> Vec<usize> {
        self.dims.iter().rev().copied().collect()
    }
    pub fn byte_len(&self) -> usize {
        let (be, bb) = self.ggml_type.block();
        self.numel() / be * bb
    }
}

pub struct GgufFile {
    pub path: PathBuf,
    pub version: u32,
    pub metadata: BTreeMap<String, GgufValue>,
    pub tensors: Vec<GgufTensorInfo>,
    pub alignment: u64,
    data_offset: usize,
    bytes: Vec<u8>,
}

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
    pub fn open(path: impl AsRef<Path>) -> ModelResult<GgufFile> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(io_err(path))?;
        Self::parse(path, bytes)
    }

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

    pub fn get(&self, key: &str) -> Option<&GgufValue> {
        self.metadata.get(key)
    }

    fn meta_err(&self, key: &str, message: &str) -> ModelError {
        ModelError::Metadata {
            path: self.path.clone(),
            key: key.to_string(),
            message: message.to_string(),
        }
    }

    pub fn get_u64(&self, key: &str) -> ModelResult<u64> {
        self.get(key)
            .ok_or_else(|| self.meta_err(key, "absent"))?
            .as_u64()
            .ok_or_else(|| self.meta_err(key, "not a non-negative integer"))
    }

    pub fn get_f64(&self, key: &str) -> ModelResult<f64> {
        self.get(key)
            .ok_or_else(|| self.meta_err(key, "absent"))?
            .as_f64()
            .ok_or_else(|| self.meta_err(key, "not a number"))
    }

    pub fn get_str(&self, key: &str) -> ModelResult<&str> {
        self.get(key)
            .ok_or_else(|| self.meta_err(key, "absent"))?
            .as_str()
            .ok_or_else(|| self.meta_err(key, "not a string"))
    }

    /// A string array (tokens, merges).
    pub fn get_strings(&self, key: &str) -> ModelResult<Vec<&str>> {
        let arr = self
            .get(key)
            .ok_or_else(|| self.meta_err(key, "absent"))?
            .as_array()
            .ok_or_else(|| self.meta_err(key, "not an array"))?;
        arr.iter()
            .map(|v| {
                v.as_str()
                    .ok_or_else(|| self.meta_err(key, "not all strings"))
            })
            .collect()
    }

    pub fn tensor_info(&self, name: &str) -> ModelResult<&GgufTensorInfo> {
        self.tensors
            .iter()
            .find(|t| t.name == name)
            .ok_or_else(|| ModelError::MissingTensor {
                path: self.path.clone(),
                tensor: name.to_string(),
                fix: "is it a complete llama-architecture GGUF (every layer's tensors)?",
            })
    }

    /// The tensor's bytes as stored.
    pub fn tensor_bytes(&self, info: &GgufTensorInfo) -> &[u8] {
        let start = self.data_offset + info.offset as usize;
        &self.bytes[start..start + info.byte_len()]
    }

    /// The tensor's values as f32 (dequantized on the host, exactly as ggml does in f32).
    pub fn dequantize(&self, name: &str) -> ModelResult<Vec<f32>> {
        let info = self.tensor_info(name)?;
        Ok(dequantize_ggml(info.ggml_type, self.tensor_bytes(info)))
    }
}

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
