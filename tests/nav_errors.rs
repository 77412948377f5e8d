//! Bad input fails with an error naming the file, the line and the offending value.
use navagent_gpu::nav::predictions::parse_predictions;
use navagent_gpu::nav::sample::map2seq_sample;
use navagent_gpu::nav::{Dataset, DatasetName, NavError, Scenario, StreetGraph};

const NODES: &str = "A,0,40.0,-73.0,unseen\nB,0,40.001,-73.0,unseen\n";
const LINKS: &str = "A,0,B\nB,180,A\n";

fn graph() -> StreetGraph {
    StreetGraph::parse("nodes.txt", NODES, "links.txt", LINKS).unwrap()
}

#[test]
fn malformed_graph_lines_name_file_and_line() {
    let e = StreetGraph::parse(
        "nodes.txt",
        "A,0,40.0,-73.0,unseen\nB,0,north,-73,seen\n",
        "links.txt",
        "",
    )
    .err()
    .unwrap();
    assert!(matches!(e, NavError::Malformed { line: 2, .. }), "{e}");
    assert!(e.to_string().starts_with("nodes.txt:2:"), "{e}");
    let e = StreetGraph::parse("nodes.txt", NODES, "links.txt", "A,0,B\nA;90;B\n")
        .err()
        .unwrap();
    assert!(
        e.to_string()
            .starts_with("links.txt:2: malformed line (1 fields)"),
        "{e}"
    );
    let e = StreetGraph::parse("nodes.txt", NODES, "links.txt", "A,0,B\nB,180,Z\n")
        .err()
        .unwrap();
    match &e {
        NavError::UnknownPanorama {
            file, line, panoid, ..
        } => assert_eq!(
            (file.as_str(), *line, panoid.as_str()),
            ("links.txt", 2, "Z")
        ),
        other => panic!("{other}"),
    }
}

#[test]
fn unknown_route_panorama_names_file_line_and_id() {
    let text = "{\"id\": 1, \"route_panoids\": [\"A\", \"B\"], \"start_heading\": 0}\n\
                {\"id\": 2, \"route_panoids\": [\"A\", \"nope\"], \"start_heading\": 0}\n";
    let e = Dataset::parse(
        DatasetName::Map2seq,
        Scenario::Unseen,
        "dev",
        graph(),
        "dev.json",
        text,
    )
    .err()
    .unwrap();
    let msg = e.to_string();
    assert!(
        msg.starts_with("dev.json:2: unknown panorama id \"nope\""),
        "{msg}"
    );
}

#[test]
fn malformed_instance_lines() {
    let e = Dataset::parse(
        DatasetName::Map2seq,
        Scenario::Unseen,
        "dev",
        graph(),
        "dev.json",
        "{\"id\": 1,\n",
    )
    .err()
    .unwrap();
    assert!(
        e.to_string()
            .starts_with("dev.json:1: malformed line (invalid JSON"),
        "{e}"
    );
    // Touchdown instances are keyed by route_id.
    let e = Dataset::parse(
        DatasetName::Touchdown,
        Scenario::Unseen,
        "dev",
        graph(),
        "dev.json",
        "{\"id\": 1, \"route_panoids\": [\"A\"], \"start_heading\": 0.0}\n",
    )
    .err()
    .unwrap();
    assert!(e.to_string().contains("no \"route_id\" field"), "{e}");
}

#[test]
fn touchdown_start_heading_snaps_to_the_closest_out_edge() {
    let text = "{\"route_id\": 9, \"route_panoids\": [\"B\", \"A\"], \"start_heading\": 0.0}\n";
    let ds = Dataset::parse(
        DatasetName::Touchdown,
        Scenario::Unseen,
        "dev",
        graph(),
        "dev.json",
        text,
    )
    .unwrap();
    assert_eq!(ds.get("9").unwrap().start_heading_deg, 180.0);
    assert_eq!(ds.get("9").unwrap().file_start_heading_deg, 0.0);
}

#[test]
fn missing_split_and_dataset_folder() {
    let dir = std::env::temp_dir().join(format!("navagent_nav_errors_{}", std::process::id()));
    let ds_dir = dir.join("map2seq_unseen");
    std::fs::create_dir_all(ds_dir.join("data")).unwrap();
    std::fs::create_dir_all(ds_dir.join("graph")).unwrap();
    std::fs::write(ds_dir.join("data/dev.json"), "").unwrap();
    let e = Dataset::load(&dir, DatasetName::Map2seq, Scenario::Unseen, "test")
        .err()
        .unwrap();
    match &e {
        NavError::MissingSplit {
            split,
            path,
            present,
        } => {
            assert_eq!(split, "test");
            assert_eq!(path, &ds_dir.join("data/test.json"));
            assert_eq!(present, "dev");
        }
        other => panic!("{other}"),
    }
    let e = Dataset::load(&dir, DatasetName::Touchdown, Scenario::Seen, "dev")
        .err()
        .unwrap();
    assert!(
        matches!(&e, NavError::MissingDataset { path } if path == &dir.join("touchdown_seen")),
        "{e}"
    );
    // The graph files are missing: an I/O error naming nodes.txt.
    let e = Dataset::load(&dir, DatasetName::Map2seq, Scenario::Unseen, "dev")
        .err()
        .unwrap();
    assert!(
        matches!(&e, NavError::Io { path, .. } if path == &ds_dir.join("graph/nodes.txt")),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn predictions_with_unknown_ids_or_panoramas() {
    let ds = map2seq_sample();
    let e = parse_predictions(
        &ds,
        "p.jsonl",
        "{\"id\": 6918, \"actions\": []}\n{\"id\": 123456789, \"actions\": []}\n",
    )
    .err()
    .unwrap();
    assert_eq!(
        e.to_string(),
        "p.jsonl:2: instance id 123456789 is not in the split map2seq_unseen/dev"
    );
    let e = parse_predictions(
        &ds,
        "p.jsonl",
        "{\"id\": \"6918\", \"path\": [\"qcM5oGilI9E3lU_j0nf_3Q\", \"zzz\"]}\n",
    )
    .err()
    .unwrap();
    assert!(
        e.to_string()
            .starts_with("p.jsonl:1: unknown panorama id \"zzz\""),
        "{e}"
    );
    let e = parse_predictions(&ds, "p.jsonl", "{\"id\": 6918}\n")
        .err()
        .unwrap();
    assert!(
        e.to_string().contains("neither \"actions\" nor \"path\""),
        "{e}"
    );
    let e = parse_predictions(
        &ds,
        "p.jsonl",
        "{\"id\": 6918, \"actions\": []}\n{\"id\": 6918, \"actions\": []}\n",
    )
    .err()
    .unwrap();
    assert!(
        matches!(e, NavError::DuplicateInstance { line: 2, .. }),
        "{e}"
    );
}

#[test]
fn an_empty_split_is_refused_naming_the_file() {
    for text in ["", "\n  \n"] {
        let e = Dataset::parse(
            DatasetName::Map2seq,
            Scenario::Unseen,
            "dev",
            graph(),
            "data/dev.json",
            text,
        )
        .err()
        .expect("a split without instances scores nothing");
        assert!(matches!(e, NavError::Empty { .. }), "{e}");
        let msg = e.to_string();
        assert!(
            msg.contains("data/dev.json") && msg.contains("no instances"),
            "{msg}"
        );
    }
}

#[test]
fn an_empty_predictions_file_is_refused_naming_the_file() {
    let ds = map2seq_sample();
    let dir = std::env::temp_dir().join(format!("navagent-empty-preds-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("predictions.jsonl");
    std::fs::write(&path, "\n").unwrap();
    let e = navagent_gpu::nav::predictions::read_predictions(&ds, &path)
        .expect_err("an empty predictions file scores nothing");
    let _ = std::fs::remove_dir_all(&dir);
    assert!(matches!(e, NavError::Empty { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains(&path.display().to_string()) && msg.contains("no predictions"),
        "{msg}"
    );
}

#[test]
fn nan_or_huge_angles_and_coordinates_in_the_graph_are_refused() {
    for (nodes, links, file, line, what) in [
        (
            "A,NaN,40.0,-73.0,unseen\nB,0,40.001,-73.0,unseen\n",
            LINKS,
            "nodes.txt",
            1,
            "pano_yaw_deg",
        ),
        (
            "A,0,40.0,-73.0,unseen\nB,0,1e308,-73.0,unseen\n",
            LINKS,
            "nodes.txt",
            2,
            "lat",
        ),
        (
            "A,0,40.0,inf,unseen\nB,0,40.001,-73.0,unseen\n",
            LINKS,
            "nodes.txt",
            1,
            "lng",
        ),
        (NODES, "A,0,B\nB,NaN,A\n", "links.txt", 2, "heading"),
        (NODES, "A,1e308,B\nB,180,A\n", "links.txt", 1, "heading"),
    ] {
        let e = StreetGraph::parse("nodes.txt", nodes, "links.txt", links)
            .err()
            .unwrap_or_else(|| panic!("{file}:{line} {what} loads"));
        let msg = e.to_string();
        assert!(matches!(e, NavError::Malformed { .. }), "{msg}");
        assert!(msg.starts_with(&format!("{file}:{line}:")), "{msg}");
        assert!(msg.contains(what), "{msg}");
    }
}

#[test]
fn a_nan_or_huge_start_heading_is_refused() {
    for heading in ["\"NaN\"", "1e308", "\"-inf\""] {
        let text = format!(
            "{{\"id\": 1, \"route_panoids\": [\"A\", \"B\"], \"start_heading\": {heading}}}\n"
        );
        let e = Dataset::parse(
            DatasetName::Map2seq,
            Scenario::Unseen,
            "dev",
            graph(),
            "dev.json",
            &text,
        )
        .err()
        .unwrap_or_else(|| panic!("start_heading {heading} loads"));
        let msg = e.to_string();
        assert!(
            msg.starts_with("dev.json:1:") && msg.contains("start_heading"),
            "{msg}"
        );
    }
}

#[test]
fn a_route_of_panoramas_that_are_not_linked_is_refused() {
    // C is in the graph but joined to neither A nor B.
    let nodes = format!("{NODES}C,0,40.002,-73.0,unseen\n");
    let g = StreetGraph::parse("nodes.txt", &nodes, "links.txt", LINKS).unwrap();
    let text = "{\"id\": 1, \"route_panoids\": [\"A\", \"B\"], \"start_heading\": 0}\n\
                {\"id\": 7, \"route_panoids\": [\"A\", \"B\", \"C\"], \"start_heading\": 0}\n";
    let e = Dataset::parse(
        DatasetName::Map2seq,
        Scenario::Unseen,
        "dev",
        g,
        "dev.json",
        text,
    )
    .err()
    .expect("B to C is no step along the graph");
    let msg = e.to_string();
    assert!(matches!(e, NavError::Malformed { line: 2, .. }), "{msg}");
    assert!(
        msg.contains("instance 7") && msg.contains("route_panoids[2]"),
        "{msg}"
    );
    assert!(msg.contains("\"B\"") && msg.contains("\"C\""), "{msg}");
}
