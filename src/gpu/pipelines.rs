//! Compiled compute pipelines, cached by (kernel family, entry point, template values).
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// How a tensor binding is bound (its kind and access); binding 0 is always the launcher's
/// uniform parameters and bindings 1.. are the tensors of `KernelSpec::bindings`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Access {
    Read,
    ReadWrite,
    /// A read-only rgba32float storage texture (`texture_storage_2d<rgba32float, read>`):
    /// lavapipe loads these cheaper than buffers, and cheaper than sampled textures.
    Texture,
    /// A read-only rgba32uint storage texture (quantized weights, see gpu::weight_texture).
    TextureU32,
    /// A write-only rgba32float storage texture (packs a tensor into a texture).
    TextureWrite,
}

/// One tensor binding of a kernel: the WGSL variable it fills and how it is bound. The WGSL
/// variable is `name`, or `name4` for a vec4 view of the same buffer, so a family's scalar and
/// vec4 entry points share one list.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Slot {
    pub name: &'static str,
    pub access: Access,
}

impl Slot {
    pub const fn new(name: &'static str, access: Access) -> Self {
        Slot { name, access }
    }
    /// `var<storage, read>`.
    pub const fn read(name: &'static str) -> Self {
        Slot::new(name, Access::Read)
    }
    /// `var<storage, read_write>`.
    pub const fn read_write(name: &'static str) -> Self {
        Slot::new(name, Access::ReadWrite)
    }
    /// `texture_storage_2d<rgba32float, read>`.
    pub const fn texture(name: &'static str) -> Self {
        Slot::new(name, Access::Texture)
    }
    /// `texture_storage_2d<rgba32float, write>`.
    pub const fn texture_write(name: &'static str) -> Self {
        Slot::new(name, Access::TextureWrite)
    }
}

/// A kernel's tensor bindings, 1.. in order: the one declaration that `PipelineCache` turns
/// into the bind group layout and the WGSL variants test checks against the shader. Iterating
/// yields each binding's `Access`, all the recorder's write bookkeeping reads.
#[derive(Clone, Copy, Debug)]
pub struct Bindings<'a>(pub &'a [Slot]);

impl<'a> Bindings<'a> {
    pub fn len(&self) -> usize {
        self.0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    pub fn slots(&self) -> &'a [Slot] {
        self.0
    }
}

fn slot_access(slot: &Slot) -> &Access {
    &slot.access
}

impl<'a> IntoIterator for Bindings<'a> {
    type Item = &'a Access;
    type IntoIter = std::iter::Map<std::slice::Iter<'a, Slot>, fn(&'a Slot) -> &'a Access>;

    fn into_iter(self) -> Self::IntoIter {
        self.0.iter().map(slot_access as fn(&'a Slot) -> &'a Access)
    }
}

/// An entry point of a shader file with the bindings its launcher dispatches it with. A
/// launcher of fixed bindings records only entry points declared this way and lists them in
/// an `ENTRY_POINTS` table, which the WGSL variants test checks against naga's reflection
/// (generated shaders build their bindings from their description instead).
#[derive(Clone, Copy, Debug)]
pub struct EntryPoint {
    pub name: &'static str,
    pub bindings: Bindings<'static>,
}

impl EntryPoint {
    pub const fn new(name: &'static str, bindings: &'static [Slot]) -> Self {
        EntryPoint {
            name,
            bindings: Bindings(bindings),
        }
    }
}

/// Everything needed to build one pipeline. `defines` replace `{{NAME}}` in the source, which
/// is how a family's file is specialised (element type of a weight, tile sizes).
pub struct KernelSpec<'a> {
    pub family: &'static str,
    pub source: &'static str,
    pub entry: &'static str,
    pub defines: Defines<'a>,
    pub bindings: Bindings<'a>,
}

/// A launcher's `{{NAME}}` substitutions.
pub enum Defines<'a> {
    /// Short values given up front; they are the cache key themselves.
    Given(&'a [(&'static str, String)]),
    /// Long generated code (unrolled loops), built only when the pipeline is not compiled yet,
    /// so a dispatch that hits the cache neither generates nor hashes it: on a GPU, host time
    /// per dispatch bounds a small model's decode. `key` must determine all that `build`
    /// returns.
    Generated {
        key: String,
        build: &'a dyn Fn() -> Vec<(&'static str, String)>,
    },
}

impl<'a> Defines<'a> {
    fn key(&self) -> DefinesKey {
        match self {
            Defines::Given(d) => DefinesKey::Given(d.to_vec()),
            Defines::Generated { key, .. } => DefinesKey::Generated(key.clone()),
        }
    }

    fn values(&self) -> Vec<(&'static str, String)> {
        match self {
            Defines::Given(d) => d.to_vec(),
            Defines::Generated { build, .. } => build(),
        }
    }
}

#[derive(Clone, PartialEq, Eq, Hash)]
enum DefinesKey {
    Given(Vec<(&'static str, String)>),
    Generated(String),
}

#[derive(Clone, PartialEq, Eq, Hash)]
struct PipelineKey {
    family: &'static str,
    entry: &'static str,
    defines: DefinesKey,
    bindings: Vec<Access>,
}

pub(crate) struct CompiledKernel {
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
}

#[derive(Default)]
pub(crate) struct PipelineCache {
    map: Mutex<HashMap<PipelineKey, Arc<CompiledKernel>>>,
}

/// Apply `{{NAME}}` substitutions; a placeholder left over is a bug in the launcher.
pub fn expand_template(source: &str, defines: &[(&'static str, String)]) -> String {
    let mut text = source.to_string();
    for (name, value) in defines {
        text = text.replace(&format!("{{{{{name}}}}}"), value);
    }
    if let Some(pos) = text.find("{{") {
        let end = text[pos..].find("}}").map_or(text.len(), |e| pos + e + 2);
        panic!(
            "kernel template placeholder {} has no value",
            &text[pos..end]
        );
    }
    text
}

impl KernelSpec<'_> {
    /// The WGSL this spec compiles: its source with the launcher's defines substituted. The
    /// WGSL variants test (gpu::kernels::wgsl_variants) validates this text with naga for
    /// every combination a launcher can record, adapter or not.
    pub(crate) fn wgsl(&self) -> String {
        expand_template(self.source, &self.defines.values())
    }
}

impl PipelineCache {
    pub fn get(&self, device: &wgpu::Device, spec: &KernelSpec) -> Arc<CompiledKernel> {
        let key = PipelineKey {
            family: spec.family,
            entry: spec.entry,
            defines: spec.defines.key(),
            bindings: spec.bindings.into_iter().copied().collect(),
        };
        if let Some(hit) = self.map.lock().unwrap().get(&key) {
            return hit.clone();
        }
        let compiled = Arc::new(Self::compile(device, spec));
        self.map.lock().unwrap().insert(key, compiled.clone());
        compiled
    }

    pub fn len(&self) -> usize {
        self.map.lock().unwrap().len()
    }

    fn compile(device: &wgpu::Device, spec: &KernelSpec) -> CompiledKernel {
        let source = spec.wgsl();
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(spec.family),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
        let mut entries = vec![wgpu::BindGroupLayoutEntry {
            binding: 0,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        }];
        for (i, access) in spec.bindings.into_iter().enumerate() {
            let ty = match access {
                Access::Read | Access::ReadWrite => wgpu::BindingType::Buffer {
                    ty: wgpu::BufferBindingType::Storage {
                        read_only: *access == Access::Read,
                    },
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                Access::Texture => wgpu::BindingType::StorageTexture {
                    access: wgpu::StorageTextureAccess::ReadOnly,
                    format: wgpu::TextureFormat::Rgba32Float,
                    view_dimension: wgpu::TextureViewDimension::D2,
                },
                Access::TextureU32 => wgpu::BindingType::StorageTexture {
                    access: wgpu::StorageTextureAccess::ReadOnly,
                    format: wgpu::TextureFormat::Rgba32Uint,
                    view_dimension: wgpu::TextureViewDimension::D2,
                },
                Access::TextureWrite => wgpu::BindingType::StorageTexture {
                    access: wgpu::StorageTextureAccess::WriteOnly,
                    format: wgpu::TextureFormat::Rgba32Float,
                    view_dimension: wgpu::TextureViewDimension::D2,
                },
            };
            entries.push(wgpu::BindGroupLayoutEntry {
                binding: i as u32 + 1,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty,
                count: None,
            });
        }
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(spec.entry),
            entries: &entries,
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(spec.entry),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(spec.entry),
            layout: Some(&pipeline_layout),
            module: &module,
            entry_point: Some(spec.entry),
            compilation_options: Default::default(),
            cache: None,
        });
        CompiledKernel { pipeline, layout }
    }
}
