//! Launcher for shaders/norm.wgsl (being written).
