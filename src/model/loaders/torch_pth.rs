//! PyTorch checkpoints (`torch.save` of a state dict) read without torch: the legacy format
//! (before torch 1.6: pickles for magic, protocol, system info, the object and the storage
//! keys, then each storage as a little-endian i64 element count and raw bytes) and the zip
//! format (`archive/data.pkl` plus `archive/data/<key>`, stored uncompressed).
//!
//! The pickle machine below knows only what a state dict uses: containers, numbers, strings,
//! `collections.OrderedDict`, `torch._utils._rebuild_tensor_v2` and persistent storage ids.
//! Tensors come back contiguous row-major f32 in their logical shape: strides are applied here,
//! which matters because some checkpoints (EfficientNet-Lite0's, converted from TensorFlow)
//! store conv weights with channels-last strides.
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use crate::model::error::{io_err, ModelError, ModelResult};

const FORMAT: &str = "PyTorch checkpoint";

/// One tensor of the checkpoint: logical shape, contiguous row-major values.
#[derive(Clone, Debug)]
pub struct TorchTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

#[derive(Debug)]
pub struct TorchCheckpoint {
    pub path: PathBuf,
    tensors: BTreeMap<String, TorchTensor>,
}

impl TorchCheckpoint {
    pub fn open(path: &Path) -> ModelResult<Self> {
        let bytes = std::fs::read(path).map_err(io_err(path))?;
        Self::from_bytes(&bytes, path)
    }

    /// Parse checkpoint bytes; `path` only names the file in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> ModelResult<Self> {
        let fail = |message: String| ModelError::Format {
            path: path.to_path_buf(),
            format: FORMAT,
            message,
        };
        let tensors = if bytes.starts_with(b"PK\x03\x04") {
            read_zip_format(bytes).map_err(fail)?
        } else {
            read_legacy_format(bytes).map_err(fail)?
        };
        Ok(Self {
            path: path.to_path_buf(),
            tensors,
        })
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(|s| s.as_str())
    }

    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    pub fn get(&self, name: &str) -> ModelResult<&TorchTensor> {
        self.tensors
            .get(name)
            .ok_or_else(|| ModelError::MissingTensor {
                path: self.path.clone(),
                tensor: name.to_string(),
            })
    }

    /// The tensor `name`, checked to have exactly shape `want`.
    pub fn get_shaped(&self, name: &str, want: &[usize]) -> ModelResult<&TorchTensor> {
        let t = self.get(name)?;
        if t.shape != want {
            return Err(ModelError::ShapeMismatch {
                path: self.path.clone(),
                tensor: name.to_string(),
                got: t.shape.clone(),
                want: want.to_vec(),
            });
        }
        Ok(t)
    }

    /// Insert or replace a tensor (tests build broken checkpoints this way).
    pub fn insert(&mut self, name: &str, tensor: TorchTensor) {
        self.tensors.insert(name.to_string(), tensor);
    }

    pub fn remove(&mut self, name: &str) -> Option<TorchTensor> {
        self.tensors.remove(name)
    }
}

// ------------------------------------------------------------------ pickle machine

#[derive(Clone, Debug)]
enum Value {
    None,
    Int(i64),
    Str(String),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    Dict(Vec<(Value, Value)>),
    Global(String, String),
    /// A persistent storage id: (key, storage type name such as "FloatStorage").
    Storage(String, String),
    Tensor(TensorRef),
    Other,
}

#[derive(Clone, Debug)]
struct TensorRef {
    storage_key: String,
    storage_type: String,
    offset: usize,
    shape: Vec<usize>,
    stride: Vec<usize>,
}

/// Deepest nesting of containers a pickle may build (a state dict nests 3-4 levels): values
/// are dropped, printed and walked recursively, so a crafted file must not choose the depth.
const MAX_PICKLE_DEPTH: usize = 64;

/// Containers around `v`'s innermost value (0 for a scalar). Recursion is bounded: every
/// container is checked against [`MAX_PICKLE_DEPTH`] when it is built.
fn depth(v: &Value) -> usize {
    match v {
        Value::Tuple(items) | Value::List(items) => 1 + items.iter().map(depth).max().unwrap_or(0),
        Value::Dict(items) => {
            1 + items
                .iter()
                .map(|(k, v)| depth(k).max(depth(v)))
                .max()
                .unwrap_or(0)
        }
        _ => 0,
    }
}

/// Values in `v`, itself included: what cloning it costs.
fn nodes(v: &Value) -> usize {
    match v {
        Value::Tuple(items) | Value::List(items) => 1 + items.iter().map(nodes).sum::<usize>(),
        Value::Dict(items) => {
            1 + items
                .iter()
                .map(|(k, v)| nodes(k) + nodes(v))
                .sum::<usize>()
        }
        _ => 1,
    }
}

/// `items` are to go into one more container: refuse a nesting beyond the limit.
fn check_nesting<'v>(items: impl IntoIterator<Item = &'v Value>) -> Result<(), String> {
    if items.into_iter().any(|v| depth(v) >= MAX_PICKLE_DEPTH) {
        return Err(format!(
            "pickle containers nested deeper than {MAX_PICKLE_DEPTH} levels; the file is \
             corrupt or crafted"
        ));
    }
    Ok(())
}

struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.bytes.len());
        let end = end.ok_or_else(|| {
            format!(
                "truncated: needs {n} bytes at offset {} but the data ends at {}",
                self.pos,
                self.bytes.len()
            )
        })?;
        let s = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, String> {
        Ok(u16::from_le_bytes(self.take(2)?.try_into().unwrap()))
    }
    fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn i64(&mut self) -> Result<i64, String> {
        Ok(i64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }
    fn line(&mut self) -> Result<String, String> {
        let rest = &self.bytes[self.pos..];
        let n = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or("truncated: unterminated GLOBAL name")?;
        let s = String::from_utf8_lossy(&rest[..n]).into_owned();
        self.pos += n + 1;
        Ok(s)
    }
    fn string(&mut self, n: usize) -> Result<String, String> {
        Ok(String::from_utf8_lossy(self.take(n)?).into_owned())
    }
}

fn as_usize_list(v: &Value, what: &str) -> Result<Vec<usize>, String> {
    match v {
        Value::Tuple(items) | Value::List(items) => items
            .iter()
            .map(|i| match i {
                Value::Int(n) if *n >= 0 => Ok(*n as usize),
                other => Err(format!(
                    "{what}: expected a non-negative int, got {other:?}"
                )),
            })
            .collect(),
        other => Err(format!("{what}: expected a tuple, got {other:?}")),
    }
}

fn reduce(callable: Value, args: Value) -> Result<Value, String> {
    let Value::Global(module, name) = &callable else {
        return Ok(Value::Other);
    };
    match (module.as_str(), name.as_str()) {
        ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
            let Value::Tuple(a) = args else {
                return Err("tensor rebuild without an argument tuple".into());
            };
            if a.len() < 4 {
                return Err(format!("tensor rebuild with {} arguments", a.len()));
            }
            let Value::Storage(storage_key, storage_type) = &a[0] else {
                return Err(format!("tensor rebuild from {:?}, not a storage", a[0]));
            };
            let offset = match a[1] {
                Value::Int(o) if o >= 0 => o as usize,
                _ => return Err("tensor storage offset is not a non-negative int".into()),
            };
            Ok(Value::Tensor(TensorRef {
                storage_key: storage_key.clone(),
                storage_type: storage_type.clone(),
                offset,
                shape: as_usize_list(&a[2], "tensor size")?,
                stride: as_usize_list(&a[3], "tensor stride")?,
            }))
        }
        ("collections", "OrderedDict") | ("builtins", "dict") => Ok(Value::Dict(Vec::new())),
        _ => Ok(Value::Other),
    }
}

/// Run one pickle from `r.pos` to its STOP; returns the object.
fn unpickle(r: &mut Reader) -> Result<Value, String> {
    let mut stack: Vec<Value> = Vec::new();
    let mut marks: Vec<usize> = Vec::new();
    let mut memo: HashMap<u32, Value> = HashMap::new();
    // Memo gets and puts copy values; a pickle that doubles an object per get would grow
    // exponentially. A state dict copies about its own size; refuse far more.
    let budget = r.bytes.len().saturating_mul(16).saturating_add(1 << 16);
    let mut copied = 0usize;
    let mut copy = |v: &Value| -> Result<Value, String> {
        copied = copied.saturating_add(nodes(v));
        if copied > budget {
            return Err(format!(
                "pickle memo copies exceed {budget} values, far more than its {} bytes hold; \
                 the file is corrupt or crafted",
                r.bytes.len()
            ));
        }
        Ok(v.clone())
    };
    fn pop(stack: &mut Vec<Value>) -> Result<Value, String> {
        stack
            .pop()
            .ok_or_else(|| "pickle stack underflow".to_string())
    }
    fn pop_mark(stack: &mut Vec<Value>, marks: &mut Vec<usize>) -> Result<Vec<Value>, String> {
        let m = marks.pop().ok_or("pickle MARK missing")?;
        if m > stack.len() {
            return Err("pickle MARK beyond the stack".into());
        }
        Ok(stack.split_off(m))
    }
    loop {
        let op = r.u8()?;
        match op {
            0x80 => {
                r.u8()?; // PROTO
            }
            0x95 => {
                r.take(8)?; // FRAME
            }
            b'.' => return pop(&mut stack),
            b'c' => {
                let module = r.line()?;
                let name = r.line()?;
                stack.push(Value::Global(module, name));
            }
            b'q' | b'r' | 0x94 => {
                let i = match op {
                    b'q' => r.u8()? as u32,
                    b'r' => r.u32()?,
                    _ => memo.len() as u32,
                };
                let top = stack.last().ok_or("BINPUT/MEMOIZE on empty stack")?;
                memo.insert(i, copy(top)?);
            }
            b'h' | b'j' => {
                let i = if op == b'h' { r.u8()? as u32 } else { r.u32()? };
                let v = memo.get(&i).ok_or(format!("memo {i} unset"))?;
                stack.push(copy(v)?);
            }
            b')' => stack.push(Value::Tuple(Vec::new())),
            b'}' => stack.push(Value::Dict(Vec::new())),
            b']' => stack.push(Value::List(Vec::new())),
            b'(' => marks.push(stack.len()),
            b't' => {
                let items = pop_mark(&mut stack, &mut marks)?;
                check_nesting(&items)?;
                stack.push(Value::Tuple(items));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if stack.len() < n {
                    return Err("pickle stack underflow in TUPLEn".into());
                }
                let items = stack.split_off(stack.len() - n);
                check_nesting(&items)?;
                stack.push(Value::Tuple(items));
            }
            b'X' => {
                let n = r.u32()? as usize;
                stack.push(Value::Str(r.string(n)?));
            }
            0x8c | b'U' => {
                let n = r.u8()? as usize;
                stack.push(Value::Str(r.string(n)?));
            }
            b'T' => {
                let n = r.u32()? as usize;
                stack.push(Value::Str(r.string(n)?));
            }
            b'C' => {
                let n = r.u8()? as usize;
                r.take(n)?;
                stack.push(Value::Other);
            }
            b'B' => {
                let n = r.u32()? as usize;
                r.take(n)?;
                stack.push(Value::Other);
            }
            b'J' => stack.push(Value::Int(r.u32()? as i32 as i64)),
            b'K' => stack.push(Value::Int(r.u8()? as i64)),
            b'M' => stack.push(Value::Int(r.u16()? as i64)),
            0x8a => {
                let n = r.u8()? as usize;
                let b = r.take(n)?;
                // Only small longs (the file magic) matter; wider ones keep their low 64 bits.
                let mut v: i64 = 0;
                for (i, &byte) in b.iter().enumerate().take(8) {
                    v |= (byte as i64) << (8 * i);
                }
                stack.push(Value::Int(v));
            }
            b'G' => {
                r.take(8)?; // BINFLOAT: no float a state dict needs
                stack.push(Value::Other);
            }
            b'N' => stack.push(Value::None),
            0x88 | 0x89 => stack.push(Value::Other), // NEWTRUE/NEWFALSE (requires_grad)
            b'R' | 0x81 => {
                let args = pop(&mut stack)?;
                let callable = pop(&mut stack)?;
                stack.push(reduce(callable, args)?);
            }
            b'Q' => {
                let pid = pop(&mut stack)?;
                // ('storage', storage type, key, location, numel[, view metadata])
                let storage = match &pid {
                    Value::Tuple(t) if t.len() >= 3 => match (&t[1], &t[2]) {
                        (Value::Global(_, ty), Value::Str(key)) => {
                            Some(Value::Storage(key.clone(), ty.clone()))
                        }
                        _ => None,
                    },
                    _ => None,
                };
                stack.push(storage.ok_or(format!("unknown persistent id {pid:?}"))?);
            }
            b'b' => {
                pop(&mut stack)?; // BUILD: state for the object below (OrderedDict metadata)
            }
            b's' => {
                let v = pop(&mut stack)?;
                let k = pop(&mut stack)?;
                check_nesting([&k, &v])?;
                if let Some(Value::Dict(d)) = stack.last_mut() {
                    d.push((k, v));
                }
            }
            b'u' => {
                let items = pop_mark(&mut stack, &mut marks)?;
                check_nesting(&items)?;
                if let Some(Value::Dict(d)) = stack.last_mut() {
                    let mut it = items.into_iter();
                    while let (Some(k), Some(v)) = (it.next(), it.next()) {
                        d.push((k, v));
                    }
                }
            }
            b'a' => {
                let v = pop(&mut stack)?;
                check_nesting([&v])?;
                if let Some(Value::List(l)) = stack.last_mut() {
                    l.push(v);
                }
            }
            b'e' => {
                let items = pop_mark(&mut stack, &mut marks)?;
                check_nesting(&items)?;
                if let Some(Value::List(l)) = stack.last_mut() {
                    l.extend(items);
                }
            }
            other => {
                return Err(format!(
                    "pickle opcode 0x{other:02x} at offset {} is not one a state dict uses",
                    r.pos - 1
                ))
            }
        }
    }
}

/// The (name, tensor) pairs of a state dict, possibly nested as {"state_dict": {...}}.
fn tensor_entries(obj: Value) -> Result<Vec<(String, TensorRef)>, String> {
    let Value::Dict(items) = obj else {
        return Err(format!("the pickled object is {obj:?}, not a state dict"));
    };
    let mut out = Vec::new();
    for (k, v) in items {
        match (k, v) {
            (Value::Str(name), Value::Tensor(t)) => out.push((name, t)),
            (Value::Str(name), inner @ Value::Dict(_)) if name == "state_dict" => {
                return tensor_entries(inner)
            }
            _ => {}
        }
    }
    Ok(out)
}

fn element_size(storage_type: &str) -> Result<usize, String> {
    Ok(match storage_type {
        "FloatStorage" | "IntStorage" => 4,
        "DoubleStorage" | "LongStorage" => 8,
        "HalfStorage" | "BFloat16Storage" => 2,
        other => return Err(format!("storage type {other} is not supported")),
    })
}

fn decode(storage_type: &str, raw: &[u8], i: usize) -> f32 {
    match storage_type {
        "FloatStorage" => f32::from_le_bytes(raw[4 * i..4 * i + 4].try_into().unwrap()),
        "DoubleStorage" => f64::from_le_bytes(raw[8 * i..8 * i + 8].try_into().unwrap()) as f32,
        "LongStorage" => i64::from_le_bytes(raw[8 * i..8 * i + 8].try_into().unwrap()) as f32,
        "IntStorage" => i32::from_le_bytes(raw[4 * i..4 * i + 4].try_into().unwrap()) as f32,
        "HalfStorage" => half::f16::from_le_bytes([raw[2 * i], raw[2 * i + 1]]).to_f32(),
        _ => half::bf16::from_le_bytes([raw[2 * i], raw[2 * i + 1]]).to_f32(),
    }
}

/// Gather a strided view into contiguous row-major f32.
fn materialize(
    name: &str,
    t: &TensorRef,
    storages: &HashMap<String, &[u8]>,
) -> Result<TorchTensor, String> {
    let raw = storages.get(&t.storage_key).ok_or(format!(
        "tensor {name:?}: storage {} is missing",
        t.storage_key
    ))?;
    let esize = element_size(&t.storage_type)?;
    if t.stride.len() != t.shape.len() {
        return Err(format!("tensor {name:?}: stride and shape ranks differ"));
    }
    // Checked: sizes and strides come straight from the file (a release build would wrap).
    let overflow = || {
        format!(
            "tensor {name:?} {:?} strides {:?}: sizes overflow",
            t.shape, t.stride
        )
    };
    let numel = t
        .shape
        .iter()
        .try_fold(1usize, |n, &s| n.checked_mul(s))
        .ok_or_else(overflow)?;
    let stored = raw.len() / esize;
    if numel == 0 {
        return Ok(TorchTensor {
            shape: t.shape.clone(),
            data: Vec::new(),
        });
    }
    let last = t
        .shape
        .iter()
        .zip(&t.stride)
        .try_fold(t.offset, |acc, (&s, &st)| {
            (s - 1).checked_mul(st).and_then(|d| acc.checked_add(d))
        })
        .ok_or_else(overflow)?;
    if last >= stored {
        return Err(format!(
            "tensor {name:?} {:?} reaches element {last} of a storage holding {stored}",
            t.shape
        ));
    }
    // The values are allocated only when the storage backs them: a view that repeats
    // elements (stride 0, overlapping strides) could ask for far more than the file holds.
    if numel > stored {
        return Err(format!(
            "tensor {name:?} {:?} has {numel} elements but its storage holds {stored}: views \
             that repeat elements (stride 0) are not read; save the tensor with .contiguous()",
            t.shape
        ));
    }
    let mut data = Vec::with_capacity(numel);
    let mut index = vec![0usize; t.shape.len()];
    for _ in 0..numel {
        let at = t.offset
            + index
                .iter()
                .zip(&t.stride)
                .map(|(i, s)| i * s)
                .sum::<usize>();
        data.push(decode(&t.storage_type, raw, at));
        for d in (0..index.len()).rev() {
            index[d] += 1;
            if index[d] < t.shape[d] {
                break;
            }
            index[d] = 0;
        }
    }
    Ok(TorchTensor {
        shape: t.shape.clone(),
        data,
    })
}

const LEGACY_MAGIC: i64 = 0x1950_a86a_20f9_469c_fc6c_u128 as i64;

fn read_legacy_format(bytes: &[u8]) -> Result<BTreeMap<String, TorchTensor>, String> {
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
fn zip_entries(bytes: &[u8]) -> Result<HashMap<String, &[u8]>, String> {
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

fn read_zip_format(bytes: &[u8]) -> Result<BTreeMap<String, TorchTensor>, String> {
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
