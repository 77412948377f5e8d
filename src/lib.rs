//! navagent-gpu: the NavAgent vision-and-language navigation agent on any GPU through wgpu.
//!
//! Layers, from the bottom (arrows only point down; no circles inside a layer):
//! - [`gpu`]: the only code that talks to wgpu. Inside it, from the bottom: `config` (how a
//!   device is opened, read once), `registry`, `pipelines`, `kernel_times`, `error`,
//!   `core_keeper`, `buffer_pool` (allocation counts, dropped buffers kept for reuse);
//!   `device` (the device, its limits, allocation and readback);
//!   `weight_texture` and `texel_tensor` (device-specific layouts); `tensor`, whose storage
//!   owns those layouts; `recorder` (which keeps them equal to the buffers on every write) and
//!   `profiler`; then `kernels`, one launcher file per WGSL kernel family.
//! - [`model`]: loaders (GGUF, safetensors, .pth) and networks built only from `gpu::kernels`
//!   (LLaMA with LoRA and its training passes, MiniLM, EfficientNet, the recognizer, the
//!   topology-map encoder).
//! - [`nav`]: no GPU code. The street graph, datasets, navigator, gold teacher, metrics,
//!   topology map, the agent trait and the batched scheduler, writers, the HTML report and
//!   synthetic episodes.
//! - [`agent`]: NavAgent, joining `model` and `nav` through the agent trait.
//! - [`train`]: beside `agent`: leak-free data, adapters in PEFT's format, checkpoints and the
//!   training loop (it lays sequences out with the agent's own prompt).
//! - [`bench`](mod@bench): kernel and training microbenchmarks over `gpu` and `model`.
//! - The command line (`src/cli`, in the binary) on top of everything.
//!
//! [`rng`] is a leaf every layer may use.
//!
//! Errors: one type per layer (thiserror), each variant naming the file, tensor, line, id or
//! size that was wrong and the fix; they convert upward through `From` or one wrapping variant:
//! - `gpu` returns [`gpu::GpuError`] (`GpuResult`).
//! - `model` returns [`model::error::ModelError`] (`ModelResult`) from every loader (one
//!   safetensors reader, `model::loaders::safetensors`, for all the networks), config,
//!   tokenizer and network; `From<GpuError>` wraps the gpu layer's errors (`ModelError::Gpu`). Only
//!   functions that record kernels into a caller's `Recorder` (a model's `forward(rec, …)`,
//!   used inside `Gpu::record`) return `GpuResult`, as the recording closure does.
//! - `nav` returns [`nav::NavError`] (`NavResult`), also for merging sharded runs; it holds
//!   no GPU or model errors: an agent's failure reaches it through the agent trait, boxed in
//!   `NavError::Agent`.
//! - `agent` and `train` have no type of their own: they return `ModelError` for their work
//!   (landmark files, prompts, adapters, checkpoints, the training loop), and `NavError`
//!   where they do nav's: the agent trait's methods (the agent's `ModelError` boxed into
//!   `NavError::Agent`) and `train::data`, which picks leak-free instances from nav's datasets.
//! - The CLI turns every one into `anyhow::Error` (`?`, adding which flag or file with
//!   `context`) and prints the chain on one line (`cli::error_text`), exit status 1.
pub mod agent;
pub mod bench;
pub mod gpu;
pub mod model;
pub mod nav;
pub mod rng;
pub mod train;
