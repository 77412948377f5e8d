//! Weights and networks, built only from `gpu::kernels`.
pub mod bert;
pub mod efficientnet;
pub mod error;
pub mod image_file;
pub mod llama;
pub mod loaders;
pub mod named_weights;
pub mod panorama;
pub mod recognizer;
pub mod tokenizer;
pub mod topo_encoder;
