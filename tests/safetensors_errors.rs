//! The shared safetensors reader (model::loaders::safetensors) on hand-made files: each broken
//! file gives the error that names it, the tensor and the byte counts, with the values the
//! bytes imply (every model, BERT included, reads through this reader).
use std::path::{Path, PathBuf};

use navagent_gpu::model::error::ModelError;
use navagent_gpu::model::loaders::safetensors::SafetensorsFiles;

/// A safetensors file: the u64 little-endian header length, the JSON header, the data.
fn st(header: &str, data: &[u8]) -> Vec<u8> {
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// A fresh folder under the system temp dir for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("navagent-st-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn open_bytes(dir: &Path, bytes: &[u8]) -> Result<SafetensorsFiles, ModelError> {
    let file = dir.join("model.safetensors");
    std::fs::write(&file, bytes).unwrap();
    SafetensorsFiles::open(&file)
}

const TWO_TENSORS: &str = r#"{"a":{"dtype":"F32","shape":[2,3],"data_offsets":[0,24]},"b":{"dtype":"F16","shape":[2],"data_offsets":[24,28]}}"#;

fn two_tensor_data() -> Vec<u8> {
    let mut data = f32_bytes(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    data.extend(half::f16::from_f32(0.5).to_le_bytes());
    data.extend(half::f16::from_f32(-2.0).to_le_bytes());
    data
}

#[test]
fn a_hand_made_file_reads_with_its_values() {
    let dir = scratch("sane");
    let files = open_bytes(&dir, &st(TWO_TENSORS, &two_tensor_data())).unwrap();
    let a = files.get_shaped("a", &[2, 3]).unwrap();
    assert_eq!(a.data, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    assert_eq!(files.get("b").unwrap().data, vec![0.5, -2.0]);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_cut_file_says_how_many_bytes_it_needs() {
    let dir = scratch("cut");
    let whole = st(TWO_TENSORS, &two_tensor_data());
    let header_end = 8 + TWO_TENSORS.len() as u64;
    // (cut at, bytes needed, what the message names)
    let cases = [
        (5, 8, "8-byte header length"),
        (40, header_end, "JSON header"),
        (whole.len() - 3, whole.len() as u64, "tensor data"),
    ];
    for (cut, want_needed, what_named) in cases {
        let err = open_bytes(&dir, &whole[..cut])
            .err()
            .expect("a cut file fails");
        let msg = err.to_string();
        assert!(
            matches!(&err, ModelError::Truncated { needed, len, what, .. }
                if *needed == want_needed && *len == cut as u64 && what.contains(what_named)),
            "cut at {cut}: {msg}"
        );
        assert!(
            msg.contains("model.safetensors")
                && msg.contains(&format!("needs bytes up to {want_needed}"))
                && msg.contains("download it again"),
            "{msg}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_header_length_over_the_limit_is_refused_without_reading_it() {
    let dir = scratch("huge");
    let mut bytes = (200_000_000u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(b"{}");
    let err = open_bytes(&dir, &bytes).err().expect("refused");
    let msg = err.to_string();
    assert!(matches!(err, ModelError::Format { .. }), "{msg}");
    assert!(
        msg.contains("200000000") && msg.contains("100000000") && msg.contains("model.safetensors"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_shape_that_disagrees_with_its_offsets_names_the_tensor() {
    let dir = scratch("span");
    // "a" says [2, 3] F32 (24 bytes) but its offsets hold 20.
    let header = r#"{"a":{"dtype":"F32","shape":[2,3],"data_offsets":[0,20]}}"#;
    let err = open_bytes(&dir, &st(header, &[0u8; 20]))
        .err()
        .expect("refused");
    let msg = err.to_string();
    assert!(matches!(err, ModelError::Format { .. }), "{msg}");
    assert!(
        msg.contains("\"a\"")
            && msg.contains("[2, 3]")
            && msg.contains("24 bytes")
            && msg.contains("20 bytes")
            && msg.contains("model.safetensors"),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn bytes_after_the_last_tensor_and_unread_dtypes_are_named() {
    let dir = scratch("extra");
    let mut data = two_tensor_data();
    data.extend([0u8; 4]);
    let msg = open_bytes(&dir, &st(TWO_TENSORS, &data))
        .err()
        .expect("trailing bytes are refused")
        .to_string();
    assert!(
        msg.contains("after the last tensor") && msg.contains("model.safetensors"),
        "{msg}"
    );

    // An I64 buffer beside the weights (BERT's position_ids) does not stop the file from
    // loading; asking for it is refused, naming the file, the tensor and its dtype.
    let header = r#"{"ids":{"dtype":"I64","shape":[2],"data_offsets":[0,16]},"w":{"dtype":"F32","shape":[1],"data_offsets":[16,20]}}"#;
    let mut data = vec![0u8; 16];
    data.extend(f32_bytes(&[7.5]));
    let files = open_bytes(&dir, &st(header, &data)).unwrap();
    assert_eq!(files.get("w").unwrap().data, vec![7.5]);
    assert_eq!(files.names().collect::<Vec<_>>(), vec!["ids", "w"]);
    let err = files.get("ids").expect_err("I64 refused");
    assert!(
        matches!(&err, ModelError::UnknownDType { tensor, dtype, path, .. }
            if tensor == "ids" && dtype == "I64" && path.ends_with("model.safetensors")),
        "{err}"
    );
    assert!(err.to_string().contains("F32, F16, BF16"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn spellings_are_tried_in_order_and_errors_name_the_right_one() {
    let dir = scratch("spellings");
    let files = open_bytes(&dir, &st(TWO_TENSORS, &two_tensor_data())).unwrap();
    let found = files
        .find_shaped(&["bert.a", "a"], &[2, 3], "fix text")
        .unwrap();
    assert_eq!(found.data[5], 6.0);

    let err = files
        .find_shaped(&["c", "bert.c"], &[2], "is it a BertModel checkpoint?")
        .err()
        .unwrap();
    assert!(
        matches!(&err, ModelError::MissingTensor { tensor, .. } if tensor == "c"),
        "{err}"
    );
    assert!(
        err.to_string().contains("is it a BertModel checkpoint?"),
        "{err}"
    );

    let err = files
        .find_shaped(&["bert.a", "a"], &[3, 2], "fix text")
        .err()
        .unwrap();
    assert!(
        matches!(&err, ModelError::ShapeMismatch { tensor, got, want, .. }
            if tensor == "a" && got == &[2, 3] && want == &[3, 2]),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_folder_without_weights_says_what_it_looked_for() {
    let dir = scratch("empty_folder");
    let err = SafetensorsFiles::open(&dir).err().expect("refused");
    let msg = err.to_string();
    assert!(
        msg.contains("model.safetensors.index.json") && msg.contains(&dir.display().to_string()),
        "{msg}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
