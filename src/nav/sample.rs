//! The embedded sample (data/sample/, see its README): a few real Map2seq and Touchdown
//! unseen-dev instances with the street graph around their routes, compiled into the binary.
use super::dataset::{Dataset, DatasetName, Scenario};
use super::error::{NavError, NavResult};
use super::graph::StreetGraph;

macro_rules! sample_file {
    ($p:literal) => {
        (
            concat!("data/sample/", $p),
            include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/data/sample/", $p)),
        )
    };
}

const MAP2SEQ_NODES: (&str, &str) = sample_file!("map2seq_unseen/graph/nodes.txt");
const MAP2SEQ_LINKS: (&str, &str) = sample_file!("map2seq_unseen/graph/links.txt");
const MAP2SEQ_DEV: (&str, &str) = sample_file!("map2seq_unseen/data/dev.json");
const TOUCHDOWN_NODES: (&str, &str) = sample_file!("touchdown_unseen/graph/nodes.txt");
const TOUCHDOWN_LINKS: (&str, &str) = sample_file!("touchdown_unseen/graph/links.txt");
const TOUCHDOWN_DEV: (&str, &str) = sample_file!("touchdown_unseen/data/dev.json");

/// The sample's split for `name`/`scenario`/`split`; it holds only the unseen dev splits.
pub fn sample_dataset(name: DatasetName, scenario: Scenario, split: &str) -> NavResult<Dataset> {
    let (nodes, links, data) = match (name, scenario, split) {
        (DatasetName::Map2seq, Scenario::Unseen, "dev") => {
            (MAP2SEQ_NODES, MAP2SEQ_LINKS, MAP2SEQ_DEV)
        }
        (DatasetName::Touchdown, Scenario::Unseen, "dev") => {
            (TOUCHDOWN_NODES, TOUCHDOWN_LINKS, TOUCHDOWN_DEV)
        }
        _ => {
            return Err(NavError::MissingSplit {
                split: format!("{name}_{scenario}/{split}"),
                path: "data/sample (embedded)".into(),
                present: "map2seq_unseen/dev, touchdown_unseen/dev; pass --data-dir for others"
                    .into(),
            })
        }
    };
    let graph = StreetGraph::parse(nodes.0, nodes.1, links.0, links.1)?;
    Dataset::parse(name, scenario, split, graph, data.0, data.1)
}

/// The sample's Map2seq unseen dev split.
pub fn map2seq_sample() -> Dataset {
    sample_dataset(DatasetName::Map2seq, Scenario::Unseen, "dev").expect("embedded sample parses")
}

/// The sample's Touchdown unseen dev split.
pub fn touchdown_sample() -> Dataset {
    sample_dataset(DatasetName::Touchdown, Scenario::Unseen, "dev").expect("embedded sample parses")
}
