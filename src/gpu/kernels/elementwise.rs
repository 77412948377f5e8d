//! Launcher for shaders/elementwise.wgsl (being written).
