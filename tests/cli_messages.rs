//! What every command prints around its real output (issue 18, item 5): no probe noise that
//! reads as a failure on a run that worked, and each error's text once.
use std::process::{Command, Output};

const BIN: &str = env!("CARGO_BIN_EXE_navagent-gpu");

/// The binary on a machine without a display or a runtime directory (a batch node).
fn headless(args: &[&str]) -> Output {
    Command::new(BIN)
        .args(args)
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("WAYLAND_DISPLAY")
        .env_remove("DISPLAY")
        .env_remove("NODEVICE_SELECT")
        .output()
        .expect("the binary runs")
}

#[test]
fn info_on_a_headless_machine_prints_no_xdg_runtime_dir_line() {
    let out = headless(&["info"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "info failed: {stderr}");
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("chosen:"),
        "info chose an adapter"
    );
    assert!(
        !stderr.contains("XDG_RUNTIME_DIR"),
        "a display probe printed to stderr:\n{stderr}"
    );
}

#[test]
fn an_os_error_is_printed_once() {
    let missing = "/nonexistent-navagent-dir/predictions.jsonl";
    let out = headless(&["eval", "--predictions", missing]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a missing file is an error");
    assert!(stderr.contains(missing), "the file is named: {stderr}");
    assert_eq!(
        stderr.matches("os error 2").count(),
        1,
        "the OS error text once:\n{stderr}"
    );
}

/// A generate argument refused before the model is touched (the model path does not exist, so
/// an error about the model means the argument got through).
fn generate_refuses(flag: &str, value: &str) -> String {
    let out = headless(&[
        "generate",
        "--model",
        "/nonexistent-navagent-dir/model.gguf",
        "--prompt",
        "hi",
        &format!("{flag}={value}"),
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "{flag} {value} is refused");
    assert!(
        stderr.contains(flag) && !stderr.contains("model.gguf"),
        "{flag} {value} refused by name, before loading:\n{stderr}"
    );
    stderr
}

#[test]
fn a_negative_or_nan_temperature_is_refused() {
    for value in ["-1", "NaN", "inf", "-0.5"] {
        let stderr = generate_refuses("--temperature", value);
        assert!(stderr.contains("0 = greedy"), "says what fits: {stderr}");
    }
}

#[test]
fn a_top_p_outside_0_to_1_is_refused() {
    for value in ["0", "-0.5", "1.5", "NaN"] {
        generate_refuses("--top-p", value);
    }
}

#[test]
fn eval_of_an_empty_predictions_file_fails() {
    let dir = std::env::temp_dir().join(format!("navagent-cli-empty-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("predictions.jsonl");
    std::fs::write(&path, "").unwrap();
    let out = headless(&["eval", "--predictions", path.to_str().unwrap()]);
    let _ = std::fs::remove_dir_all(&dir);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "exit 0 with TC 0.00 on nothing: {stderr}"
    );
    assert!(stderr.contains("no predictions"), "{stderr}");
}

/// `recognize` checks its image before loading EfficientNet and MiniLM (~20 s): with model
/// paths that exist but hold nothing, a bad image must be what the error names.
#[test]
fn recognize_refuses_a_bad_image_before_loading_the_models() {
    let dir = std::env::temp_dir().join(format!("navagent-cli-recognize-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("minilm")).unwrap();
    std::fs::write(dir.join("empty.pth"), b"").unwrap();
    std::fs::write(
        dir.join("half.jpg"),
        [0xFF, 0xD8, 0xFF, 0xE0, 0, 16, b'J', b'F'],
    )
    .unwrap();
    for panorama in [false, true] {
        let mut args = vec![
            "recognize".to_string(),
            "--image".into(),
            dir.join("half.jpg").display().to_string(),
            "--landmark".into(),
            "a bus".into(),
            "--efficientnet".into(),
            dir.join("empty.pth").display().to_string(),
            "--minilm".into(),
            dir.join("minilm").display().to_string(),
        ];
        if panorama {
            args.push("--panorama".into());
        }
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = headless(&args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{stderr}");
        assert!(
            stderr.contains("half.jpg") && stderr.contains("truncated JPEG"),
            "the image is refused first (--panorama {panorama}):\n{stderr}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
