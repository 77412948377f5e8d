//! One device configuration, read once when the device opens: flags win over the environment,
//! a malformed variable is an error naming it, and two devices configured differently live in
//! one process and record the paths each was asked for, with the same results.
mod common;

use std::collections::HashMap;
use std::process::Command;

use common::{assert_close, random, Setup};
use navagent_gpu::gpu::kernels::matmul::{matmul, MatmulOptions};
use navagent_gpu::gpu::{DeviceConfig, Switch, Tensor, Variant};

fn vars(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
    let map: HashMap<String, String> = pairs
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    move |name| map.get(name).cloned()
}

#[test]
fn the_environment_fills_only_what_the_flags_left_open() {
    let env = vars(&[
        ("NAVAGENT_VARIANT", "workgroup"),
        ("NAVAGENT_TEXEL_ACTIVATIONS", "0"),
        ("NAVAGENT_TEXTURE_WEIGHTS", "on"),
        ("NAVAGENT_PROFILE", "1"),
        ("WGPU_ADAPTER_NAME", "llvmpipe"),
    ]);
    let flags = DeviceConfig {
        variant: Some(Variant::Register),
        texture_weights: Switch::Off,
        ..DeviceConfig::default()
    };
    let got = flags.or_vars(&env).unwrap();
    assert_eq!(got.variant, Some(Variant::Register), "the flag wins");
    assert_eq!(got.texture_weights, Switch::Off, "the flag wins");
    assert_eq!(got.texel_activations, Switch::Off, "from the environment");
    assert_eq!(got.subgroup_loads, Switch::Auto, "neither set it");
    assert!(got.profiling);
    assert_eq!(got.adapter.adapter_name.as_deref(), Some("llvmpipe"));
    // Nothing set anywhere: the adapter's preferences.
    assert_eq!(
        DeviceConfig::default().or_vars(vars(&[])).unwrap(),
        DeviceConfig::default()
    );
}

#[test]
fn a_malformed_variable_is_an_error_naming_it_and_the_accepted_values() {
    for (name, value, accepted) in [
        ("NAVAGENT_VARIANT", "fast", "register or workgroup"),
        (
            "NAVAGENT_TEXEL_ACTIVATIONS",
            "yes please",
            "on, off or auto",
        ),
        ("NAVAGENT_KEEP_CORES_AWAKE", "2", "on, off or auto"),
        ("NAVAGENT_PROFILE", "true", "0 or 1"),
    ] {
        let err = DeviceConfig::default()
            .or_vars(vars(&[(name, value)]))
            .unwrap_err()
            .to_string();
        assert!(err.contains(name) && err.contains(value), "{err}");
        assert!(err.contains(accepted), "{err}");
    }
}

#[test]
fn two_devices_configured_differently_in_one_process_record_what_each_asked_for() {
    let plain = common::open_gpu(&DeviceConfig {
        variant: Some(Variant::Workgroup),
        subgroup_loads: Switch::Off,
        texture_weights: Switch::Off,
        texel_activations: Switch::Off,
        ..DeviceConfig::default()
    })
    .unwrap();
    let cpu_like = common::gpu_with(Setup::Register);
    let paths = plain.registry.paths();
    assert_eq!(paths.variant, Some(Variant::Workgroup));
    assert!(!paths.subgroup_loads && !paths.texture_weights && !paths.texel_activations);
    assert_eq!(plain.registry.variant("matmul"), Variant::Workgroup);
    assert_eq!(cpu_like.registry.variant("matmul"), Variant::Register);
    assert!(cpu_like.registry.texture_weights());
    // Opening the second device changed nothing on the first.
    assert_eq!(plain.registry.paths(), paths);

    // The same product on both, each through its own kernels, against an f64 reference.
    let (m, k, n) = (5, 67, 33);
    let (a, b) = (random(1, m * k), random(2, k * n));
    let mut want = vec![0.0f64; m * n];
    for i in 0..m {
        for j in 0..n {
            want[i * n + j] = (0..k)
                .map(|p| a[i * k + p] as f64 * b[p * n + j] as f64)
                .sum();
        }
    }
    for gpu in [&plain, &cpu_like] {
        let ta = Tensor::from_f32(gpu, &[m, k], &a).unwrap();
        let tb = Tensor::from_f32(gpu, &[k, n], &b).unwrap();
        let c = gpu
            .record(|rec| matmul(rec, &ta, &tb, None, MatmulOptions::default()))
            .unwrap();
        let got = c.read_f32(gpu).unwrap();
        assert_close(
            &format!("matmul on {:?}", gpu.registry.paths()),
            &got,
            &want,
            1e-5,
        );
    }
}

#[test]
fn info_reports_the_flags_and_refuses_a_malformed_variable() {
    let bin = env!("CARGO_BIN_EXE_navagent-gpu");
    let out = Command::new(bin)
        .args([
            "info",
            "--kernel-variant",
            "workgroup",
            "--texel-activations",
            "off",
        ])
        .env_remove("NAVAGENT_VARIANT")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("matmul: workgroup"), "{text}");
    assert!(text.contains("texel copies of activations: off"), "{text}");

    let out = Command::new(bin)
        .arg("info")
        .env("NAVAGENT_VARIANT", "fastest")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a malformed variable is refused");
    assert!(
        stderr.contains("NAVAGENT_VARIANT") && stderr.contains("fastest"),
        "{stderr}"
    );

    let out = Command::new(bin)
        .args(["info", "--kernel-variant", "fastest"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("register or workgroup"), "{stderr}");
}
