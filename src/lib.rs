//! navagent-gpu: the NavAgent vision-and-language navigation agent on any GPU through wgpu.
//!
//! Layers, from the bottom: [`gpu`] (device, tensors, pipelines, kernel launchers),
//! [`model`] (loaders and networks built from the kernels), [`nav`] (graph, environment,
//! metrics, topology map, agent trait, scheduler; no GPU code). Arrows only point down;
//! [`rng`] is a leaf every layer may use.
pub mod agent;
pub mod bench;
pub mod gpu;
pub mod model;
pub mod nav;
pub mod rng;
pub mod train;
