//! One registry that picks each kernel family's variant for the adapter at hand.
//!
//! A CPU adapter such as lavapipe runs each invocation as 8-wide SIMD and turns every
//! storage or workgroup-memory load into a per-lane loop, so it wants few load instructions,
//! register tiles and no barriers. A GPU wants workgroup-memory tiles shared by many threads.

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum AdapterProfile {
    /// Software rasterizers (lavapipe/llvmpipe, WARP, SwiftShader).
    Cpu,
    /// Discrete, integrated or virtual GPUs.
    Gpu,
}

impl AdapterProfile {
    pub fn of(info: &wgpu::AdapterInfo) -> Self {
        let name = info.name.to_lowercase();
        let software = info.device_type == wgpu::DeviceType::Cpu
            || ["llvmpipe", "lavapipe", "swiftshader", "warp"]
                .iter()
                .any(|s| name.contains(s));
        if software {
            AdapterProfile::Cpu
        } else {
            AdapterProfile::Gpu
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Variant {
    /// Each invocation owns a register tile; no workgroup memory, no barriers.
    Register,
    /// Workgroup-memory tiles shared by the threads of a workgroup.
    Workgroup,
}

impl Variant {
    pub fn parse(s: &str) -> Option<Variant> {
        match s.to_ascii_lowercase().as_str() {
            "register" | "cpu" => Some(Variant::Register),
            "workgroup" | "gpu" => Some(Variant::Workgroup),
            _ => None,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Variant::Register => "register",
            Variant::Workgroup => "workgroup",
        }
    }
}

/// What a device records, decided once when it opens from its `DeviceConfig` and what the
/// adapter can do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct KernelPaths {
    /// Forced variant for every family (None: per-family adapter defaults).
    pub variant: Option<Variant>,
    pub subgroup_loads: bool,
    pub texture_weights: bool,
    pub texel_activations: bool,
}

/// Families with more than one variant. Launchers of single-variant families ignore this.
pub const FAMILIES_WITH_VARIANTS: &[&str] = &["matmul", "gemv", "attention", "softmax", "norm"];

pub struct KernelRegistry {
    pub profile: AdapterProfile,
    /// Decided once when the device opened (gpu::config).
    paths: KernelPaths,
}

impl KernelRegistry {
    pub fn new(profile: AdapterProfile, paths: KernelPaths) -> Self {
        Self { profile, paths }
    }

    /// The paths this device records (for `info` and test messages).
    pub fn paths(&self) -> KernelPaths {
        self.paths
    }

    /// Whether launchers may share loads across 8 subgroup lanes (one lane loads,
    /// `subgroupBroadcast` hands the value to the others).
    pub fn subgroup_loads(&self) -> bool {
        self.paths.subgroup_loads
    }

    /// Whether weights get an rgba32uint texture copy that qmatmul reads instead of the
    /// buffer: on lavapipe a texel fetch is a vector gather, a storage load a per-lane loop
    /// (1.3x less CPU per decode token, 1.6-2x in the GEMV benches).
    pub fn texture_weights(&self) -> bool {
        self.paths.texture_weights
    }

    /// Whether kernels that produce activations read by GEMVs (qmatmul, attention's weighting
    /// pass) also write them into a texel tensor (gpu::texel_tensor) that the consumers read:
    /// lavapipe's storage-buffer load is a loop over the lanes that inserts each element
    /// through the stack, a store-forwarding stall per element (seen in its JIT code), which
    /// was a third of a one-row Q4_1 GEMV's time.
    pub fn texel_activations(&self) -> bool {
        self.paths.texel_activations
    }

    pub fn default_variant(profile: AdapterProfile, _family: &str) -> Variant {
        match profile {
            AdapterProfile::Cpu => Variant::Register,
            AdapterProfile::Gpu => Variant::Workgroup,
        }
    }

    /// The variant a launcher of `family` records.
    pub fn variant(&self, family: &'static str) -> Variant {
        self.paths
            .variant
            .unwrap_or_else(|| Self::default_variant(self.profile, family))
    }
}
