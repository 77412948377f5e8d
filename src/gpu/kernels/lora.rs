//! Launcher for shaders/lora.wgsl (being written).
