//! `gpu::quiet_headless_vulkan_layers()` before `main`, as the binary calls it first in its
//! own `main`: a test binary's harness starts its threads before any test runs, and the call
//! sets an environment variable that the Vulkan loader reads from C. Without it every test
//! that opens a device on a machine without a display prints "error: XDG_RUNTIME_DIR is
//! invalid or not set" twice (Mesa's device-select layer probing Wayland).

// An ELF constructor: runs in the process's single thread, before std's `main` wrapper.
#[cfg(target_os = "linux")]
#[used]
#[link_section = ".init_array"]
static QUIET_HEADLESS_VULKAN_LAYERS: extern "C" fn() = {
    extern "C" fn quiet() {
        navagent_gpu::gpu::quiet_headless_vulkan_layers();
    }
    quiet
};
