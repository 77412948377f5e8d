//! Named f32 weight sets (the topology-map encoder, the recognizer's fusion module): a host map
//! checked against the model's table of tensor names and shapes, uploaded to the device, read
//! from and written to safetensors with the config as metadata.
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use crate::gpu::{Gpu, Tensor};
use crate::model::error::{ModelError, ModelResult};
use crate::model::loaders::safetensors::SafetensorsFiles;

/// What a weight set missing one of its model's tensors most likely is.
const MISSING_FIX: &str =
    "were these weights made with other options? (the file's metadata records its config)";

/// Host copies of the weights, row-major f32, by tensor name.
pub type HostWeights = BTreeMap<String, Vec<f32>>;

/// Upload `host`, which must hold every tensor of `shapes` with its element count; `source`
/// names where the values came from in errors.
pub fn upload<N: AsRef<str>>(
    gpu: &Gpu,
    shapes: &[(N, Vec<usize>)],
    host: &HostWeights,
    source: &Path,
) -> ModelResult<BTreeMap<String, Tensor>> {
    let mut weights = BTreeMap::new();
    for (name, shape) in shapes {
        let name = name.as_ref();
        let values = host.get(name).ok_or_else(|| ModelError::MissingTensor {
            path: source.to_path_buf(),
            tensor: name.into(),
            fix: MISSING_FIX,
        })?;
        if values.len() != shape.iter().product::<usize>() {
            return Err(ModelError::ShapeMismatch {
                path: source.to_path_buf(),
                tensor: name.into(),
                got: vec![values.len()],
                want: shape.clone(),
            });
        }
        weights.insert(name.to_string(), Tensor::from_f32(gpu, shape, values)?);
    }
    Ok(weights)
}

/// Read the tensors of `shapes` from a safetensors file, each with exactly its shape.
pub fn read<N: AsRef<str>>(path: &Path, shapes: &[(N, Vec<usize>)]) -> ModelResult<HostWeights> {
    let files = SafetensorsFiles::open(path)?;
    let mut host = HostWeights::new();
    for (name, shape) in shapes {
        let name = name.as_ref();
        let t = files.find_shaped(&[name], shape, MISSING_FIX)?;
        host.insert(name.to_string(), t.data.clone());
    }
    Ok(host)
}

/// Write device weights (read back) as f32 safetensors with `metadata`.
pub fn save(
    gpu: &Gpu,
    weights: &BTreeMap<String, Tensor>,
    metadata: HashMap<String, String>,
    path: &Path,
) -> ModelResult<()> {
    let mut blobs = Vec::new();
    for (name, t) in weights {
        let bytes: Vec<u8> = bytemuck::cast_slice(&t.read_f32(gpu)?).to_vec();
        blobs.push((name.clone(), t.shape().to_vec(), bytes));
    }
    let views: Vec<(String, safetensors::tensor::TensorView)> = blobs
        .iter()
        .map(|(name, shape, bytes)| {
            let view =
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)
                    .expect("shape and byte count agree by construction");
            (name.clone(), view)
        })
        .collect();
    safetensors::tensor::serialize_to_file(views, Some(metadata), path).map_err(|e| {
        ModelError::Format {
            path: path.to_path_buf(),
            format: "safetensors",
            message: e.to_string(),
        }
    })
}
