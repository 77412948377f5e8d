//! Launcher for shaders/rope.wgsl (being written).
