//! Storages to tensors: element types, strides applied, contiguous row-major f32 out.

use std::collections::HashMap;

use super::pickle::TensorRef;
use super::TorchTensor;

pub(super) fn element_size(storage_type: &str) -> Result<usize, String> {
    Ok(match storage_type {
        "FloatStorage" | "IntStorage" => 4,
        "DoubleStorage" | "LongStorage" => 8,
        "HalfStorage" | "BFloat16Storage" => 2,
        other => return Err(format!("storage type {other} is not supported")),
    })
}

pub(super) fn decode(storage_type: &str, raw: &[u8], i: usize) -> f32 {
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
pub(super) fn materialize(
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
