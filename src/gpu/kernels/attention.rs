//! Launcher for shaders/attention.wgsl (being written).
