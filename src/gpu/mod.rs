//! The only layer that talks to wgpu: device, tensors, pipelines, kernel launchers (the
//! order inside it is in the crate's documentation).
pub mod buffer_pool;
pub mod config;
pub mod core_keeper;
pub mod device;
pub mod dtype;
pub mod error;
pub mod kernel_times;
pub mod kernels;
pub mod pipelines;
pub mod profiler;
pub mod recorder;
pub mod registry;
pub mod tensor;
pub mod texel_tensor;
pub mod weight_texture;

pub use buffer_pool::AllocationStats;
pub use config::{AdapterChoice, DeviceConfig, Switch};
pub use device::{list_adapters, quiet_headless_vulkan_layers, AdapterSummary, Gpu};
pub use dtype::DType;
pub use error::{GpuError, GpuResult};
pub use kernel_times::KernelTime;
pub use pipelines::{Access, Bindings, Defines, EntryPoint, KernelSpec, Slot};
pub use profiler::format_kernel_times;
pub use recorder::{grid_1d, Binding, Recorder};
pub use registry::{AdapterProfile, KernelPaths, KernelRegistry, Variant};
pub use tensor::Tensor;
pub use texel_tensor::TexelTensor;
