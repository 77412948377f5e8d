//! Launcher for shaders/embedding.wgsl (being written).
