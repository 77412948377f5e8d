//! The pickle machine: only what a state dict uses (containers, numbers, strings,
//! `collections.OrderedDict`, `torch._utils._rebuild_tensor_v2`, persistent storage ids), with
//! a nesting limit.

use std::collections::HashMap;

#[derive(Clone, Debug)]
pub(super) enum Value {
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
pub(super) struct TensorRef {
    pub(super) storage_key: String,
    pub(super) storage_type: String,
    pub(super) offset: usize,
    pub(super) shape: Vec<usize>,
    pub(super) stride: Vec<usize>,
}

/// Deepest nesting of containers a pickle may build (a state dict nests 3-4 levels): values
/// are dropped, printed and walked recursively, so a crafted file must not choose the depth.
pub(super) const MAX_PICKLE_DEPTH: usize = 64;

/// Containers around `v`'s innermost value (0 for a scalar). Recursion is bounded: every
/// container is checked against [`MAX_PICKLE_DEPTH`] when it is built.
pub(super) fn depth(v: &Value) -> usize {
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
pub(super) fn nodes(v: &Value) -> usize {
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
pub(super) fn check_nesting<'v>(items: impl IntoIterator<Item = &'v Value>) -> Result<(), String> {
    if items.into_iter().any(|v| depth(v) >= MAX_PICKLE_DEPTH) {
        return Err(format!(
            "pickle containers nested deeper than {MAX_PICKLE_DEPTH} levels; the file is \
             corrupt or crafted"
        ));
    }
    Ok(())
}

pub(super) struct Reader<'a> {
    pub(super) bytes: &'a [u8],
    pub(super) pos: usize,
}

impl<'a> Reader<'a> {
    pub(super) fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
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
    pub(super) fn i64(&mut self) -> Result<i64, String> {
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

pub(super) fn as_usize_list(v: &Value, what: &str) -> Result<Vec<usize>, String> {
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

pub(super) fn reduce(callable: Value, args: Value) -> Result<Value, String> {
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
pub(super) fn unpickle(r: &mut Reader) -> Result<Value, String> {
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
pub(super) fn tensor_entries(obj: Value) -> Result<Vec<(String, TensorRef)>, String> {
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
