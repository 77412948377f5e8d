//! One registry that picks each kernel family's variant for the adapter at hand.
//!
//! A CPU adapter such as lavapipe runs each invocation as 8-wide SIMD and turns every
//! storage or workgroup-memory load into a per-lane loop, so it wants few load instructions,
//! register tiles and no barriers. A GPU wants workgroup-memory tiles shared by many threads.
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::RwLock;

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

/// Families with more than one variant. Launchers of single-variant families ignore this.
pub const FAMILIES_WITH_VARIANTS: &[&str] = &["matmul", "gemv", "attention", "softmax", "norm"];

pub struct KernelRegistry {
    pub profile: AdapterProfile,
    overrides: RwLock<HashMap<&'static str, Variant>>,
    /// `NAVAGENT_VARIANT=register|workgroup` forces every family (for benchmarks and bisecting).
    env_override: Option<Variant>,
    /// The adapter has subgroups of at least 8 lanes.
    subgroups_of_8: bool,
    /// Kernels may share loads across subgroup lanes (one lane loads, `subgroupBroadcast`
    /// hands the value to the others): `subgroups_of_8`, and `NAVAGENT_SUBGROUP_LOADS=0` was
    /// not set.
    subgroup_loads: AtomicBool,
    /// Weights marked with `Tensor::into_weight` get an rgba32uint texture copy that qmatmul
    /// reads instead of the buffer: on lavapipe a texel fetch is a vector gather, a storage
    /// load a per-lane loop (1.3x less CPU per decode token, 1.6-2x in the GEMV benches).
    /// On for CPU adapters unless `NAVAGENT_TEXTURE_WEIGHTS=0`.
    texture_weights: AtomicBool,
    /// Kernels that produce activations read by GEMVs (qmatmul, attention's weighting pass)
    /// also write them into a texel tensor (gpu::texel_tensor), and the consumers read that:
    /// lavapipe's storage-buffer load is a loop over the lanes that inserts each element
    /// through the stack, a store-forwarding stall per element (seen in its JIT code), which
    /// was a third of a one-row Q4_1 GEMV's time. On for CPU adapters unless
    /// `NAVAGENT_TEXEL_ACTIVATIONS=0`.
    texel_activations: AtomicBool,
}

impl KernelRegistry {
    /// `min_subgroup`: the adapter's smallest subgroup size, 0 without subgroup support.
    pub fn for_profile(profile: AdapterProfile, min_subgroup: u32) -> Self {
        let env_override = std::env::var("NAVAGENT_VARIANT")
            .ok()
            .and_then(|s| Variant::parse(&s));
        let env_off = |name: &str| std::env::var(name).is_ok_and(|v| v == "0");
        Self {
            profile,
            overrides: RwLock::new(HashMap::new()),
            env_override,
            subgroups_of_8: min_subgroup >= 8,
            subgroup_loads: AtomicBool::new(
                min_subgroup >= 8 && !env_off("NAVAGENT_SUBGROUP_LOADS"),
            ),
            texture_weights: AtomicBool::new(
                profile == AdapterProfile::Cpu && !env_off("NAVAGENT_TEXTURE_WEIGHTS"),
            ),
            texel_activations: AtomicBool::new(
                profile == AdapterProfile::Cpu && !env_off("NAVAGENT_TEXEL_ACTIVATIONS"),
            ),
        }
    }

    /// Whether launchers may record kernels that share loads across 8 subgroup lanes.
    pub fn subgroup_loads(&self) -> bool {
        self.subgroup_loads.load(Ordering::Relaxed)
    }

    /// Allow (where the adapter supports them) or forbid subgroup-shared loads in kernels
    /// recorded from now on (tests check both paths); returns the setting now in force.
    pub fn set_subgroup_loads(&self, on: bool) -> bool {
        let v = on && self.subgroups_of_8;
        self.subgroup_loads.store(v, Ordering::Relaxed);
        v
    }

    /// Whether weights uploaded from now on get a texture copy for qmatmul.
    pub fn texture_weights(&self) -> bool {
        self.texture_weights.load(Ordering::Relaxed)
    }

    /// Turn texture copies of weights uploaded from now on on or off (tests check both
    /// paths; weights already uploaded keep what they have).
    pub fn set_texture_weights(&self, on: bool) {
        self.texture_weights.store(on, Ordering::Relaxed);
    }

    /// Whether kernels recorded from now on write texel copies of their activations.
    pub fn texel_activations(&self) -> bool {
        self.texel_activations.load(Ordering::Relaxed)
    }

    /// Turn texel copies of activations on or off for kernels recorded from now on (tests
    /// check both paths).
    pub fn set_texel_activations(&self, on: bool) {
        self.texel_activations.store(on, Ordering::Relaxed);
    }

    pub fn default_variant(profile: AdapterProfile, _family: &str) -> Variant {
        match profile {
            AdapterProfile::Cpu => Variant::Register,
            AdapterProfile::Gpu => Variant::Workgroup,
        }
    }

    /// The variant a launcher of `family` should record now.
    pub fn variant(&self, family: &'static str) -> Variant {
        if let Some(v) = self.overrides.read().unwrap().get(family) {
            return *v;
        }
        self.env_override
            .unwrap_or_else(|| Self::default_variant(self.profile, family))
    }

    /// Force every family to one variant (Some) or back to the adapter's defaults (None).
    pub fn force_all(&self, variant: Option<Variant>) {
        let mut map = self.overrides.write().unwrap();
        map.clear();
        if let Some(v) = variant {
            for family in FAMILIES_WITH_VARIANTS {
                map.insert(family, v);
            }
        }
    }

    /// Force (Some) or release (None) a family's variant; tests use it to check every variant
    /// on whatever adapter they run on.
    pub fn force(&self, family: &'static str, variant: Option<Variant>) {
        let mut map = self.overrides.write().unwrap();
        match variant {
            Some(v) => {
                map.insert(family, v);
            }
            None => {
                map.remove(family);
            }
        }
    }
}
