//! `navagent-gpu info`: every adapter wgpu sees, the one we would choose, its limits and features.
use navagent_gpu::gpu::{list_adapters, AdapterChoice, Gpu};

#[derive(clap::Args, Debug, Clone, Default)]
pub struct AdapterArgs {
    /// Backends to consider (vulkan, metal, dx12, gl; comma list). Default: WGPU_BACKEND, else all.
    #[arg(long)]
    pub backend: Option<String>,
    /// Pick the adapter whose name contains this (case-insensitive). Default: WGPU_ADAPTER_NAME.
    #[arg(long)]
    pub adapter: Option<String>,
}

impl AdapterArgs {
    pub fn choice(&self) -> AdapterChoice {
        AdapterChoice {
            backend: self.backend.clone(),
            adapter_name: self.adapter.clone(),
        }
        .or_env()
    }
}

#[derive(clap::Args, Debug)]
pub struct InfoArgs {
    #[command(flatten)]
    pub adapter: AdapterArgs,
}

pub fn info(args: &InfoArgs) -> anyhow::Result<()> {
    let choice = args.adapter.choice();
    let adapters = list_adapters(&choice);
    println!("adapters ({}):", adapters.len());
    for a in &adapters {
        println!(
            "  - {} | backend {:?} | type {:?} | driver {} {}",
            a.info.name, a.info.backend, a.info.device_type, a.info.driver, a.info.driver_info
        );
    }
    let gpu = Gpu::new(&choice)?;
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
