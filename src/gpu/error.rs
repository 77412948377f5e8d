//! The gpu layer's one error type. Every message names the thing that was wrong and the fix.
use std::panic::Location;

#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    #[error(
        "no GPU adapter found{detail}. Install a GPU driver with Vulkan, Metal or DX12 support, \
         or a software adapter (on Debian/Ubuntu: `apt-get install mesa-vulkan-drivers` for lavapipe); \
         `navagent-gpu info` lists what wgpu sees"
    )]
    NoAdapter { detail: String },

    #[error("device configuration: {message}")]
    Config { message: String },

    #[error("the adapter {adapter:?} refused a device: {source}")]
    DeviceRequest {
        adapter: String,
        #[source]
        source: wgpu::RequestDeviceError,
    },

    #[error(
        "tensor {what} needs {bytes} bytes but the adapter {adapter:?} binds at most {limit} bytes \
         per storage buffer (max_storage_buffer_binding_size); split it into smaller tensors or use \
         an adapter with a larger limit"
    )]
    TensorTooLarge {
        what: String,
        bytes: u64,
        limit: u64,
        adapter: String,
    },

    #[error(
        "the adapter {adapter:?} could not allocate {bytes} bytes for {what}: {message}. Use a \
         smaller batch or context, free other work on the device, or an adapter with more memory"
    )]
    OutOfMemory {
        what: String,
        bytes: u64,
        adapter: String,
        message: String,
    },

    #[error("{kernel}: {message} (called from {location})")]
    Shape {
        kernel: &'static str,
        message: String,
        location: &'static Location<'static>,
    },

    #[error("reading back {what} failed: {message}")]
    Readback { what: String, message: String },

    #[error("the GPU reported an error while running {what}: {message}")]
    Validation { what: String, message: String },
}

pub type GpuResult<T> = Result<T, GpuError>;

/// Build a shape/dtype error that reports the launcher's caller, like ratchet's op guards.
#[track_caller]
pub fn shape_error(kernel: &'static str, message: impl Into<String>) -> GpuError {
    GpuError::Shape {
        kernel,
        message: message.into(),
        location: Location::caller(),
    }
}

/// `ensure!`-style guard for launchers: `guard(cond, "matmul", || format!(..))?`.
#[track_caller]
pub fn guard(ok: bool, kernel: &'static str, message: impl FnOnce() -> String) -> GpuResult<()> {
    if ok {
        Ok(())
    } else {
        Err(shape_error(kernel, message()))
    }
}
