//! Launcher for shaders/gcn.wgsl (being written).
