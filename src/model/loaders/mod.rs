//! Bytes to named tensors, with errors that name the file and the tensor.
pub mod gguf;
pub mod safetensors;
pub mod torch_pth;
