//! `navagent-gpu info`: every adapter wgpu sees, the one we would choose, its limits and features.
use navagent_gpu::gpu::{list_adapters, AdapterChoice, DeviceConfig, Gpu, Switch, Variant};

/// How the device is opened; every command that runs kernels takes these. Each flag left
/// out falls back to its environment variable (named in the help), then to what the adapter
/// prefers.
#[derive(clap::Args, Debug, Clone, Default)]
#[command(next_help_heading = "Device")]
pub struct AdapterArgs {
    /// Backends to consider (vulkan, metal, dx12, gl; comma list). Default: WGPU_BACKEND, else all.
    #[arg(long)]
    pub backend: Option<String>,
    /// Pick the adapter whose name contains this (case-insensitive). Default: WGPU_ADAPTER_NAME.
    #[arg(long)]
    pub adapter: Option<String>,
    /// Record every kernel family as this variant: register or workgroup. Default:
    /// NAVAGENT_VARIANT, else the adapter's choice per family (register on CPU adapters).
    #[arg(long, value_parser = parse_variant)]
    pub kernel_variant: Option<Variant>,
    /// Subgroup-shared loads (on, off, auto). Default: NAVAGENT_SUBGROUP_LOADS, else on where
    /// the adapter has subgroups of 8+ lanes.
    #[arg(long, value_parser = parse_switch, default_value = "auto")]
    pub subgroup_loads: Switch,
    /// Texture copies of weights (on, off, auto). Default: NAVAGENT_TEXTURE_WEIGHTS, else on
    /// for CPU adapters.
    #[arg(long, value_parser = parse_switch, default_value = "auto")]
    pub texture_weights: Switch,
    /// Texel copies of activations (on, off, auto). Default: NAVAGENT_TEXEL_ACTIVATIONS, else
    /// on for CPU adapters that bind 6 storage textures per shader.
    #[arg(long, value_parser = parse_switch, default_value = "auto")]
    pub texel_activations: Switch,
    /// Keep a CPU adapter's cores awake while it works (on, off, auto). Default:
    /// NAVAGENT_KEEP_CORES_AWAKE, else on for CPU adapters on Linux without a CPU quota.
    #[arg(long, value_parser = parse_switch, default_value = "auto")]
    pub keep_cores_awake: Switch,
}

fn parse_variant(s: &str) -> Result<Variant, String> {
    Variant::parse(s)
        .ok_or_else(|| format!("{s:?} is no kernel variant: use register or workgroup"))
}

fn parse_switch(s: &str) -> Result<Switch, String> {
    Switch::parse(s).ok_or_else(|| format!("{s:?} is not understood: use on, off or auto"))
}

impl AdapterArgs {
    /// The device configuration the flags ask for (the environment fills the rest when the
    /// device opens).
    pub fn config(&self) -> DeviceConfig {
        DeviceConfig {
            adapter: AdapterChoice {
                backend: self.backend.clone(),
                adapter_name: self.adapter.clone(),
            },
            variant: self.kernel_variant,
            subgroup_loads: self.subgroup_loads,
            texture_weights: self.texture_weights,
            texel_activations: self.texel_activations,
            keep_cores_awake: self.keep_cores_awake,
            profiling: false,
        }
    }
}

#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    #[command(flatten)]
    pub adapter: AdapterArgs,
}

pub fn info(args: &InfoArgs) -> anyhow::Result<()> {
    let config = args.adapter.config().or_env()?;
    let adapters = list_adapters(&config.adapter);
    println!("adapters ({}):", adapters.len());
    for a in &adapters {
        println!(
            "  - {} | backend {:?} | type {:?} | driver {} {}",
            a.info.name, a.info.backend, a.info.device_type, a.info.driver, a.info.driver_info
        );
    }
    let gpu = Gpu::new(&config)?;
    println!(
        "chosen: {} ({:?}, {:?})",
        gpu.info.name, gpu.info.backend, gpu.info.device_type
    );
    println!("kernel profile: {:?}", gpu.profile());
    for family in navagent_gpu::gpu::registry::FAMILIES_WITH_VARIANTS {
        println!("  {family}: {}", gpu.registry.variant(family).name());
    }
    println!(
        "subgroup-shared loads: {} (subgroup size {}..{})",
        if gpu.registry.subgroup_loads() {
            "on"
        } else {
            "off"
        },
        gpu.info.subgroup_min_size,
        gpu.info.subgroup_max_size
    );
    let on_off = |on: bool| if on { "on" } else { "off" };
    println!("cores kept awake: {}", on_off(gpu.keeps_cores_awake()));
    println!(
        "texture copies of weights: {}",
        on_off(gpu.registry.texture_weights())
    );
    println!(
        "texel copies of activations: {}",
        on_off(gpu.registry.texel_activations())
    );
    let l = &gpu.limits;
    println!("limits:");
    println!(
        "  max_storage_buffer_binding_size: {}",
        l.max_storage_buffer_binding_size
    );
    println!(
        "  max_uniform_buffer_binding_size: {}",
        l.max_uniform_buffer_binding_size
    );
    println!("  max_buffer_size: {}", l.max_buffer_size);
    println!("  max_texture_dimension_2d: {}", l.max_texture_dimension_2d);
    println!(
        "  max_storage_buffers_per_shader_stage: {}",
        l.max_storage_buffers_per_shader_stage
    );
    println!(
        "  max_storage_textures_per_shader_stage: {}",
        l.max_storage_textures_per_shader_stage
    );
    println!(
        "  max_compute_workgroup_storage_size: {}",
        l.max_compute_workgroup_storage_size
    );
    println!(
        "  max_compute_invocations_per_workgroup: {}",
        l.max_compute_invocations_per_workgroup
    );
    println!(
        "  max_compute_workgroup_size: {} x {} x {}",
        l.max_compute_workgroup_size_x,
        l.max_compute_workgroup_size_y,
        l.max_compute_workgroup_size_z
    );
    println!(
        "  max_compute_workgroups_per_dimension: {}",
        l.max_compute_workgroups_per_dimension
    );
    println!("features enabled: {:?}", gpu.features);
    Ok(())
}
