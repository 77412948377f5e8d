//! Weights and networks, built only from `gpu::kernels`.
pub mod bert;
