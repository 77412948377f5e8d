//! How a device is opened and which kernel paths it records: one value, built once from the
//! command line and the environment when the device opens, then carried by the device.
//!
//! Nothing in the gpu layer reads the environment after this: two devices in one process can
//! be configured differently (the tests open one per configuration a real adapter can get).
use super::error::{GpuError, GpuResult};
use super::registry::Variant;

/// How the caller wants the adapter chosen. Empty fields fall back to `WGPU_BACKEND` /
/// `WGPU_ADAPTER_NAME`, then to "prefer a discrete GPU, accept anything, software included".
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct AdapterChoice {
    /// Comma list understood by wgpu: vulkan, metal, dx12, gl.
    pub backend: Option<String>,
    /// Case-insensitive substring of the adapter name, e.g. "llvmpipe" or "H100".
    pub adapter_name: Option<String>,
}

impl AdapterChoice {
    pub fn from_env() -> Self {
        let var = |name: &str| std::env::var(name).ok().filter(|s| !s.is_empty());
        Self {
            backend: var("WGPU_BACKEND"),
            adapter_name: var("WGPU_ADAPTER_NAME"),
        }
    }

    /// Flags win over the environment.
    pub fn or_env(self) -> Self {
        let env = Self::from_env();
        Self {
            backend: self.backend.or(env.backend),
            adapter_name: self.adapter_name.or(env.adapter_name),
        }
    }

    /// Backends to try, in order: what was asked for, else the primary ones (Vulkan, Metal,
    /// DX12) and only then GL, whose EGL probing is slow and noisy on headless machines.
    pub(crate) fn backend_tiers(&self) -> Vec<wgpu::Backends> {
        match &self.backend {
            Some(list) => vec![wgpu::Backends::from_comma_list(list)],
            None => vec![wgpu::Backends::PRIMARY, wgpu::Backends::GL],
        }
    }

    pub(crate) fn backends(&self) -> wgpu::Backends {
        self.backend_tiers()
            .into_iter()
            .fold(wgpu::Backends::empty(), |a, b| a | b)
    }
}

/// An optional kernel path: the adapter's default, or forced on or off.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Switch {
    #[default]
    Auto,
    On,
    Off,
}

impl Switch {
    /// `auto`, `on`/`1`, `off`/`0` (case-insensitive).
    pub fn parse(s: &str) -> Option<Switch> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Some(Switch::Auto),
            "on" | "1" => Some(Switch::On),
            "off" | "0" => Some(Switch::Off),
            _ => None,
        }
    }

    /// The setting, or `default` when left to the adapter.
    pub fn resolve(self, default: bool) -> bool {
        match self {
            Switch::Auto => default,
            Switch::On => true,
            Switch::Off => false,
        }
    }

    fn or(self, other: Switch) -> Switch {
        match self {
            Switch::Auto => other,
            set => set,
        }
    }
}

/// Everything that decides how a device is opened and which kernel paths it records.
/// `Default` is "the adapter's own preferences"; `or_env` fills what is left at the default
/// from the environment (flags win), which `Gpu::new` does once.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct DeviceConfig {
    pub adapter: AdapterChoice,
    /// Every kernel family records this variant (None: each family's default for the
    /// adapter). `NAVAGENT_VARIANT=register|workgroup`.
    pub variant: Option<Variant>,
    /// Subgroup-shared loads where the adapter has subgroups of at least 8 lanes (default on
    /// there). `NAVAGENT_SUBGROUP_LOADS`.
    pub subgroup_loads: Switch,
    /// Texture copies of weights for qmatmul (default on for CPU adapters).
    /// `NAVAGENT_TEXTURE_WEIGHTS`.
    pub texture_weights: Switch,
    /// Texel copies of activations read by GEMVs (default on for CPU adapters whose shaders may
    /// bind 6 storage textures). `NAVAGENT_TEXEL_ACTIVATIONS`.
    pub texel_activations: Switch,
    /// Idle-priority threads keeping a CPU adapter's cores awake (gpu::core_keeper; default on
    /// for CPU adapters on Linux without a CPU quota). `NAVAGENT_KEEP_CORES_AWAKE`.
    pub keep_cores_awake: Switch,
    /// Time every dispatch from the start (gpu::profiler). `NAVAGENT_PROFILE=1`.
    pub profiling: bool,
}

/// The environment variables `DeviceConfig::or_env` reads, for messages and the README.
pub const ENV_VARIABLES: &[&str] = &[
    "WGPU_BACKEND",
    "WGPU_ADAPTER_NAME",
    "NAVAGENT_VARIANT",
    "NAVAGENT_SUBGROUP_LOADS",
    "NAVAGENT_TEXTURE_WEIGHTS",
    "NAVAGENT_TEXEL_ACTIVATIONS",
    "NAVAGENT_KEEP_CORES_AWAKE",
    "NAVAGENT_PROFILE",
];

impl DeviceConfig {
    /// The adapter's preferences with only the adapter choice set.
    pub fn for_adapter(adapter: AdapterChoice) -> Self {
        Self {
            adapter,
            ..Self::default()
        }
    }

    /// Fields left at their default take the environment's value; a malformed value is an
    /// error naming the variable and what it accepts, not silently ignored.
    pub fn or_env(self) -> GpuResult<Self> {
        self.or_vars(|name| std::env::var(name).ok().filter(|v| !v.is_empty()))
    }

    /// `or_env` over any source of variables (the tests use a map, not the process's
    /// environment).
    pub fn or_vars(self, var: impl Fn(&str) -> Option<String>) -> GpuResult<Self> {
        let switch = |name: &str| -> GpuResult<Switch> {
            match var(name) {
                None => Ok(Switch::Auto),
                Some(v) => {
                    Switch::parse(&v).ok_or_else(|| bad_value(name, &v, "0, 1, on, off or auto"))
                }
            }
        };
        let variant = match var("NAVAGENT_VARIANT") {
            None => None,
            Some(v) => Some(
                Variant::parse(&v)
                    .ok_or_else(|| bad_value("NAVAGENT_VARIANT", &v, "register or workgroup"))?,
            ),
        };
        let profiling = match var("NAVAGENT_PROFILE").as_deref() {
            None | Some("0") => false,
            Some("1") => true,
            Some(v) => return Err(bad_value("NAVAGENT_PROFILE", v, "0 or 1")),
        };
        Ok(Self {
            adapter: AdapterChoice {
                backend: self.adapter.backend.or_else(|| var("WGPU_BACKEND")),
                adapter_name: self
                    .adapter
                    .adapter_name
                    .or_else(|| var("WGPU_ADAPTER_NAME")),
            },
            variant: self.variant.or(variant),
            subgroup_loads: self.subgroup_loads.or(switch("NAVAGENT_SUBGROUP_LOADS")?),
            texture_weights: self.texture_weights.or(switch("NAVAGENT_TEXTURE_WEIGHTS")?),
            texel_activations: self
                .texel_activations
                .or(switch("NAVAGENT_TEXEL_ACTIVATIONS")?),
            keep_cores_awake: self
                .keep_cores_awake
                .or(switch("NAVAGENT_KEEP_CORES_AWAKE")?),
            profiling: self.profiling || profiling,
        })
    }
}

fn bad_value(name: &str, value: &str, accepted: &str) -> GpuError {
    GpuError::Config {
        message: format!(
            "environment variable {name}={value:?} is not understood: use {accepted}, or unset it"
        ),
    }
}
