//! One registry that picks each kernel family's variant for the adapter at hand.
//!
//! A CPU adapter such as lavapipe runs each invocation as 8-wide SIMD and turns every
//! storage or workgroup-memory load into a per-lane loop, so it wants few load instructions,
//! register tiles and no barriers. A GPU wants workgroup-memory tiles shared by many threads.
use std::collections::HashMap;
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
}

impl KernelRegistry {
    pub fn for_profile(profile: AdapterProfile) -> Self {
        let env_override = std::env::var("NAVAGENT_VARIANT")
            .ok()
            .and_then(|s| Variant::parse(&s));
        Self {
            profile,
            overrides: RwLock::new(HashMap::new()),
            env_override,
        }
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
