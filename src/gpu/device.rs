//! Adapter choice and device creation: the real limits and optional features, negotiated once.
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use super::buffer_pool::{AllocationStats, BufferPool, PooledBuffer};
use super::config::{AdapterChoice, DeviceConfig};
use super::core_keeper::{self, CoreKeeper};
use super::error::{GpuError, GpuResult};
use super::kernel_times::KernelProfile;
use super::pipelines::PipelineCache;
use super::registry::{AdapterProfile, KernelPaths, KernelRegistry};

/// Turns off Mesa's Vulkan device-select layer on a machine without a display, unless the
/// user asked for it (`MESA_VK_DEVICE_SELECT`, `NODEVICE_SELECT`). The layer only reorders
/// adapters by the display's GPU, which `Gpu::new` does not rely on (it ranks by type), and its
/// Wayland probe prints "error: XDG_RUNTIME_DIR is invalid or not set" twice per instance,
/// which reads as a failure on a run that worked.
///
/// Call it first thing in `main`, before any thread starts: it sets an environment variable,
/// which C code (the Vulkan loader) may read concurrently otherwise.
pub fn quiet_headless_vulkan_layers() {
    let set = |name: &str| std::env::var_os(name).is_some_and(|v| !v.is_empty());
    let runtime_dir_ok =
        std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| std::path::Path::new(&d).is_dir());
    let display = set("WAYLAND_DISPLAY") || set("DISPLAY");
    let user_choice = set("MESA_VK_DEVICE_SELECT") || std::env::var_os("NODEVICE_SELECT").is_some();
    let display_reachable = runtime_dir_ok && display;
    if !user_choice && !display_reachable {
        // The layer's manifest names this variable as its off switch.
        std::env::set_var("NODEVICE_SELECT", "1");
    }
}

/// The kernel paths `config` asks for, within what the adapter can do.
fn kernel_paths(
    config: &DeviceConfig,
    profile: AdapterProfile,
    limits: &wgpu::Limits,
    min_subgroup: u32,
) -> KernelPaths {
    let cpu = profile == AdapterProfile::Cpu;
    // The fused QKV projection with texel caches and texel activations binds 6 storage
    // textures, few-rows attention 5; WebGPU's default limit is 4.
    let texel_textures_fit =
        limits.max_storage_textures_per_shader_stage >= TEXEL_ACTIVATION_TEXTURES;
    KernelPaths {
        variant: config.variant,
        subgroup_loads: min_subgroup >= 8 && config.subgroup_loads.resolve(true),
        texture_weights: config.texture_weights.resolve(cpu),
        texel_activations: texel_textures_fit && config.texel_activations.resolve(cpu),
    }
}

/// One row of `navagent-gpu info`.
#[derive(Clone, Debug)]
pub struct AdapterSummary {
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub features: wgpu::Features,
}

fn instance_for(choice: &AdapterChoice) -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = choice.backends();
    wgpu::Instance::new(desc)
}

/// Every adapter wgpu sees for the chosen backends.
pub fn list_adapters(choice: &AdapterChoice) -> Vec<AdapterSummary> {
    let instance = instance_for(choice);
    pollster::block_on(instance.enumerate_adapters(choice.backends()))
        .into_iter()
        .map(|a| AdapterSummary {
            info: a.get_info(),
            limits: a.limits(),
            features: a.features(),
        })
        .collect()
}

fn type_rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

/// Storage textures a stage must allow for texel activations (the most any kernel binds).
const TEXEL_ACTIVATION_TEXTURES: u32 = 6;

/// Optional features we use when present; none is required.
const WANTED_FEATURES: wgpu::Features = wgpu::Features::SHADER_F16
    .union(wgpu::Features::SUBGROUP)
    .union(wgpu::Features::TIMESTAMP_QUERY);

/// The adapter's smallest subgroup size when the device has subgroups enabled, else 0.
fn subgroup_min(features: &wgpu::Features, info: &wgpu::AdapterInfo) -> u32 {
    if features.contains(wgpu::Features::SUBGROUP) {
        info.subgroup_min_size
    } else {
        0
    }
}

/// The device, its queue, what it can do, and the compiled-pipeline cache.
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub features: wgpu::Features,
    pub registry: KernelRegistry,
    pub(crate) pipelines: PipelineCache,
    /// Per-kernel device time while profiling (see gpu::profiler).
    pub(crate) kernel_profile: KernelProfile,
    poison_new_tensors: AtomicBool,
    /// Allocation counts and the free buffers of dropped tensors (see gpu::buffer_pool).
    pub(crate) pool: Arc<BufferPool>,
    /// CPU adapters: keeps the cores from halting while work is in flight (see core_keeper).
    keeper: Option<&'static CoreKeeper>,
}

impl std::fmt::Debug for Gpu {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Gpu({} on {:?})", self.info.name, self.info.backend)
    }
}

/// Set to 1 to print the device's allocation counts to stderr when it closes (a whole
/// `run`, `generate` or `train`: compare runs of different lengths for per-step figures).
pub const ALLOCATION_STATS_ENV: &str = "NAVAGENT_ALLOCATION_STATS";

impl Drop for Gpu {
    fn drop(&mut self) {
        if std::env::var(ALLOCATION_STATS_ENV).is_ok_and(|v| v == "1") {
            eprintln!("device allocations: {:?}", self.allocation_stats());
        }
    }
}

impl Gpu {
    /// Choose an adapter (flags, then environment, then preference order) and open a device
    /// with the adapter's own limits and the optional features it has. `config`'s fields left
    /// at their defaults take the environment's values (read here, once).
    pub fn new(config: &DeviceConfig) -> GpuResult<Arc<Gpu>> {
        let config = config.clone().or_env()?;
        let choice = &config.adapter;
        let mut adapters = Vec::new();
        for tier in choice.backend_tiers() {
            let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
            desc.backends = tier;
            let instance = wgpu::Instance::new(desc);
            adapters = pollster::block_on(instance.enumerate_adapters(tier));
            if !adapters.is_empty() {
                break;
            }
        }
        if adapters.is_empty() {
            let detail = match &choice.backend {
                Some(b) => format!(" for backend {b:?}"),
                None => String::new(),
            };
            return Err(GpuError::NoAdapter { detail });
        }
        if let Some(wanted) = &choice.adapter_name {
            let needle = wanted.to_lowercase();
            let seen: Vec<String> = adapters.iter().map(|a| a.get_info().name).collect();
            adapters.retain(|a| a.get_info().name.to_lowercase().contains(&needle));
            if adapters.is_empty() {
                return Err(GpuError::NoAdapter {
                    detail: format!(
                        " whose name contains {wanted:?} (seen: {})",
                        seen.join(", ")
                    ),
                });
            }
        }
        // Stable sort: ties keep wgpu's enumeration order.
        adapters.sort_by_key(|a| type_rank(a.get_info().device_type));
        let adapter = adapters.remove(0);
        Self::open(adapter, &config)
    }

    fn open(adapter: wgpu::Adapter, config: &DeviceConfig) -> GpuResult<Arc<Gpu>> {
        let info = adapter.get_info();
        let limits = adapter.limits();
        let features = adapter.features() & WANTED_FEATURES;
        let desc = wgpu::DeviceDescriptor {
            label: Some("navagent-gpu"),
            required_features: features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        };
        let (device, queue) =
            pollster::block_on(adapter.request_device(&desc)).map_err(|source| {
                GpuError::DeviceRequest {
                    adapter: info.name.clone(),
                    source,
                }
            })?;
        let pool_bytes =
            BufferPool::cap_from_env().map_err(|message| GpuError::Config { message })?;
        let profile = AdapterProfile::of(&info);
        let paths = kernel_paths(config, profile, &limits, subgroup_min(&features, &info));
        let gpu = Arc::new(Gpu {
            device,
            queue,
            registry: KernelRegistry::new(profile, paths),
            info,
            limits,
            features,
            pipelines: PipelineCache::default(),
            kernel_profile: KernelProfile::default(),
            poison_new_tensors: AtomicBool::new(false),
            pool: BufferPool::new(pool_bytes),
            keeper: (profile == AdapterProfile::Cpu
                && config
                    .keep_cores_awake
                    .resolve(core_keeper::wanted_by_default()))
            .then(core_keeper::global),
        });
        gpu.set_profiling(config.profiling)?;
        Ok(gpu)
    }

    /// Time every dispatch from now on (see gpu::profiler), or stop. An adapter without
    /// timestamp queries gets an error.
    pub fn set_profiling(&self, on: bool) -> GpuResult<()> {
        if on && !self.features.contains(wgpu::Features::TIMESTAMP_QUERY) {
            return Err(GpuError::Validation {
                what: "kernel profile".into(),
                message: format!(
                    "adapter {} has no timestamp queries (TIMESTAMP_QUERY), so dispatches \
                     cannot be timed; profile on another adapter",
                    self.info.name
                ),
            });
        }
        self.kernel_profile.set(on);
        Ok(())
    }

    pub fn is_profiling(&self) -> bool {
        self.kernel_profile.is_on()
    }

    /// Tests turn this on so every freshly allocated tensor starts as NaN: an element a kernel
    /// forgot to write then fails the comparison instead of passing as zero.
    pub fn set_poison_new_tensors(&self, on: bool) {
        self.poison_new_tensors.store(on, Ordering::Relaxed);
    }

    pub(crate) fn poison_new_tensors(&self) -> bool {
        self.poison_new_tensors.load(Ordering::Relaxed)
    }

    /// Buffers and textures created on this device so far, buffers reused, and what the
    /// pool holds now.
    pub fn allocation_stats(&self) -> AllocationStats {
        self.pool.stats()
    }

    /// Device memory the buffer pool may keep in free buffers (free ones past it are dropped
    /// now; 0 turns pooling off). The default is `NAVAGENT_POOL_BYTES`, else 512 MiB.
    pub fn set_buffer_pool_bytes(&self, bytes: u64) {
        self.pool.set_cap_bytes(bytes);
    }

    pub fn buffer_pool_bytes(&self) -> u64 {
        self.pool.cap_bytes()
    }

    /// A free pooled buffer of exactly `bytes` and `usage`, if one may be handed out now.
    pub(crate) fn reuse_buffer(
        &self,
        bytes: u64,
        usage: wgpu::BufferUsages,
    ) -> Option<PooledBuffer> {
        let buffer = self.pool.take(bytes, usage)?;
        Some(PooledBuffer::new(buffer, usage, Some(&self.pool)))
    }

    /// A new buffer from `create` (`bytes` of `usage` for `what`), counted and returned to the
    /// pool when dropped. When the device is out of memory the pool's free buffers are freed
    /// and `create` runs once more, so pooling never turns a fitting allocation into an error.
    pub(crate) fn new_buffer(
        &self,
        what: &str,
        bytes: u64,
        usage: wgpu::BufferUsages,
        create: impl Fn() -> wgpu::Buffer,
    ) -> GpuResult<PooledBuffer> {
        let buffer = match self.allocate(what, bytes, &create) {
            Err(GpuError::OutOfMemory { .. }) if self.pool.release_all() > 0 => {
                // Let wgpu destroy the freed buffers before the second try.
                let _ = self.device.poll(wgpu::PollType::Poll);
                self.allocate(what, bytes, create)
            }
            other => other,
        }?;
        self.pool.note_buffer_created(bytes);
        Ok(PooledBuffer::new(buffer, usage, Some(&self.pool)))
    }

    /// Submit `commands`, after the clears of reused output buffers (see gpu::buffer_pool):
    /// every submission goes through here.
    pub(crate) fn submit(
        &self,
        commands: impl IntoIterator<Item = wgpu::CommandBuffer>,
    ) -> wgpu::SubmissionIndex {
        let _turn = self.pool.submit_turn();
        let mut clears = None;
        if self.pool.has_clears() {
            let mut encoder = self.device.create_command_encoder(&Default::default());
            if self.pool.record_clears(&mut encoder) {
                clears = Some(encoder.finish());
            }
        }
        let index = self.queue.submit(clears.into_iter().chain(commands));
        self.submitted();
        index
    }

    /// Submit the pending clears now (a host write of a reused buffer must land after them).
    pub(crate) fn submit_clears(&self) {
        self.submit(None);
    }

    /// Largest buffer one storage binding may cover on this adapter.
    pub fn max_binding_bytes(&self) -> u64 {
        self.limits
            .max_storage_buffer_binding_size
            .min(self.limits.max_buffer_size)
    }

    /// Runs `create` (a buffer or texture creation of `bytes` bytes for `what`) inside
    /// error scopes, so a failed allocation is an error instead of wgpu's default panic
    /// ("wgpu error: Out of Memory"). Scopes are per thread, so concurrent callers don't mix.
    pub(crate) fn allocate<T>(
        &self,
        what: &str,
        bytes: u64,
        create: impl FnOnce() -> T,
    ) -> GpuResult<T> {
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let value = create();
        // Popped innermost first; on native backends the futures are ready at once.
        let invalid = pollster::block_on(validation.pop());
        let out_of_memory = pollster::block_on(oom.pop());
        if let Some(e) = out_of_memory {
            return Err(GpuError::OutOfMemory {
                what: what.to_string(),
                bytes,
                adapter: self.info.name.clone(),
                message: e.to_string(),
            });
        }
        match invalid {
            Some(e) => Err(GpuError::Validation {
                what: format!("allocating {bytes} bytes for {what}"),
                message: e.to_string(),
            }),
            None => Ok(value),
        }
    }

    /// Pipelines compiled so far (each kernel/variant/template once).
    pub fn pipeline_count(&self) -> usize {
        self.pipelines.len()
    }

    pub fn profile(&self) -> AdapterProfile {
        self.registry.profile
    }

    /// Work was just submitted (a CPU adapter's cores stay awake a while).
    pub(crate) fn submitted(&self) {
        if let Some(k) = self.keeper {
            k.linger();
        }
    }

    /// Whether this device keeps a CPU adapter's cores awake while it works.
    pub fn keeps_cores_awake(&self) -> bool {
        self.keeper.is_some()
    }

    /// Block until all submitted work is done; surfaces device loss as an error.
    pub fn wait_idle(&self) -> GpuResult<()> {
        let _awake = self.keeper.map(|k| k.hold());
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| GpuError::Validation {
                what: "device poll".into(),
                message: e.to_string(),
            })
    }
}

/// The words of `buffer` (COPY_SRC usage), through a staging buffer: submits and waits.
/// `what` names it in a readback error.
pub(crate) fn read_buffer_words(
    gpu: &Gpu,
    buffer: &wgpu::Buffer,
    what: &str,
) -> GpuResult<Vec<u32>> {
    let bytes = buffer.size();
    const USAGE: wgpu::BufferUsages =
        wgpu::BufferUsages::MAP_READ.union(wgpu::BufferUsages::COPY_DST);
    let staging = match gpu.reuse_buffer(bytes, USAGE) {
        Some(b) => b,
        None => gpu.new_buffer(&format!("reading back {what}"), bytes, USAGE, || {
            gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("readback"),
                size: bytes,
                usage: USAGE,
                mapped_at_creation: false,
            })
        })?,
    };
    // Back to the pool only once unmapped: a failed read drops it instead.
    let staging = staging.detach();
    let mut encoder = gpu.device.create_command_encoder(&Default::default());
    encoder.copy_buffer_to_buffer(buffer, 0, &staging, 0, bytes);
    gpu.submit([encoder.finish()]);
    let (tx, rx) = std::sync::mpsc::channel();
    staging.map_async(wgpu::MapMode::Read, .., move |r| {
        let _ = tx.send(r);
    });
    gpu.wait_idle()?;
    let failed = |message: String| GpuError::Readback {
        what: what.to_string(),
        message,
    };
    rx.recv()
        .map_err(|e| failed(e.to_string()))?
        .map_err(|e| failed(e.to_string()))?;
    let view = staging
        .get_mapped_range(..)
        .map_err(|e| failed(e.to_string()))?;
    let words: Vec<u32> = bytemuck::cast_slice(&view).to_vec();
    drop(view);
    staging.unmap();
    gpu.pool.give_back(staging, USAGE, None);
    Ok(words)
}
