//! Synthetic training episodes on the seen-area graph: routes walked as the environment
//! walks them ([`walk`]), with the length and turn counts of the real Map2seq seen routes,
//! instructions written from the route ([`instruction`]), deterministic from a seed and cached
//! as a JSON Lines file in the Map2seq split layout, so [`crate::nav::Dataset`]'s loader reads
//! it as it reads a real split.
pub mod facts;
pub mod instruction;
pub mod stats;
pub mod walk;

use std::path::{Path, PathBuf};

use serde::Serialize;

use super::dataset::parse_instances;
use super::error::{io_err, NavError, NavResult};
use super::{DatasetName, Instance, StreetGraph};
use crate::rng::SplitMix64;

pub use facts::RouteFacts;
pub use stats::RouteStats;
pub use walk::RouteShape;

/// Walk attempts per episode before giving up (a graph with no room for such routes).
const MAX_ATTEMPTS: usize = 100_000;

/// The id of synthetic episode `index` of `seed` (never a number, so never a Map2seq id).
pub fn synthetic_id(seed: u64, index: usize) -> String {
    format!("synthetic-{seed}-{index}")
}

/// Episode `index`'s own generator: episode i is the same whatever the count.
fn episode_rng(seed: u64, index: usize) -> SplitMix64 {
    let mut rng = SplitMix64::new(
        seed.wrapping_mul(0xD1B5_4A32_D192_ED03)
            ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15),
    );
    rng.next_u64();
    rng
}

/// `count` synthetic Map2seq episodes on `graph`'s seen area, with their route facts.
pub fn generate(
    graph: &StreetGraph,
    seed: u64,
    count: usize,
    shape: &RouteShape,
) -> NavResult<Vec<(Instance, RouteFacts)>> {
    let starts = walk::start_candidates(graph);
    if starts.is_empty() {
        return Err(NavError::Synthetic {
            why: "the graph has no seen-area panorama with two or more out-edges".into(),
            fix: "use the map2seq_seen graph, whose nodes.txt marks the seen area",
        });
    }
    (0..count)
        .map(|index| {
            let mut rng = episode_rng(seed, index);
            let target = shape.sample(&mut rng);
            for _ in 0..MAX_ATTEMPTS {
                if let Some((mut inst, facts)) =
                    walk::try_walk(graph, &starts, target, shape, &mut rng)
                {
                    inst.id = synthetic_id(seed, index);
                    inst.navigation_text = instruction::describe(&facts.legs(), &mut rng);
                    inst.line = index + 1;
                    return Ok((inst, facts));
                }
            }
            Err(NavError::Synthetic {
                why: format!(
                    "no route of {} panoramas with {} turn(s) found in {MAX_ATTEMPTS} walks \
                     (episode {index})",
                    target.panoramas, target.turns
                ),
                fix: "the graph's seen area is too small for routes of this length",
            })
        })
        .collect()
}

/// One line of the file: the Map2seq split fields, in the public files' order.
#[derive(Serialize)]
struct Line<'a> {
    id: &'a str,
    instructions_id: &'a str,
    route_panoids: Vec<&'a str>,
    navigation_text: &'a str,
    start_heading: serde_json::Number,
}

/// The episodes as JSON Lines in the layout of a Map2seq split file.
pub fn to_json_lines(graph: &StreetGraph, instances: &[Instance]) -> String {
    let mut out = String::new();
    for inst in instances {
        let h = inst.start_heading_deg;
        // Integer degrees like the public files (the graph's headings are integers).
        let start_heading = if h.fract() == 0.0 && h.abs() < 1e15 {
            serde_json::Number::from(h as i64)
        } else {
            serde_json::Number::from_f64(h).expect("headings are finite")
        };
        let line = Line {
            id: &inst.id,
            instructions_id: &inst.id,
            route_panoids: inst.route.iter().map(|&p| graph.panoid(p)).collect(),
            navigation_text: &inst.navigation_text,
            start_heading,
        };
        out.push_str(&serde_json::to_string(&line).expect("plain fields serialize"));
        out.push('\n');
    }
    out
}

/// FNV-1a over every panorama (id, area) and link (heading, target): the cache key's graph.
pub fn graph_hash(graph: &StreetGraph) -> u64 {
    let mut h: u64 = 0xCBF2_9CE4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01B3);
        }
    };
    for v in 0..graph.len() as u32 {
        let p = graph.panorama(v);
        eat(p.panoid.as_bytes());
        eat(p.partition.as_bytes());
        for e in graph.out_edges(v) {
            eat(&e.heading_deg.to_le_bytes());
            eat(&e.target.to_le_bytes());
        }
        eat(b"\n");
    }
    h
}

/// The cache file of (seed, count, graph) in `dir`.
pub fn cache_path(dir: &Path, graph: &StreetGraph, seed: u64, count: usize) -> PathBuf {
    dir.join(format!(
        "map2seq_seen_synthetic_seed{seed}_n{count}_graph{:016x}.json",
        graph_hash(graph)
    ))
}

/// Synthetic episodes read from, or first written to, their cache file.
pub struct SyntheticSet {
    pub seed: u64,
    pub instances: Vec<Instance>,
    pub file: PathBuf,
    /// True when the file was already there and was read instead of generated.
    pub reused: bool,
}

impl SyntheticSet {
    /// One line for the training log: how many, which seed, and the file.
    pub fn summary(&self) -> String {
        format!(
            "{} synthetic episodes (seed {}) {} {}",
            self.instances.len(),
            self.seed,
            if self.reused {
                "read from"
            } else {
                "written to"
            },
            self.file.display()
        )
    }
}

/// The `count` episodes of `seed` on `graph`: read from `dir`'s cache file when it is there,
/// else generated and written to it (through a temporary name, so a kill leaves no half file).
pub fn cached(graph: &StreetGraph, dir: &Path, seed: u64, count: usize) -> NavResult<SyntheticSet> {
    let file = cache_path(dir, graph, seed, count);
    if file.is_file() {
        let text = std::fs::read_to_string(&file).map_err(io_err(&file))?;
        let broken = |why: String| NavError::Synthetic {
            why,
            fix: "delete the file; it is made again",
        };
        let name = file.display().to_string();
        let instances = parse_instances(DatasetName::Map2seq, graph, &name, &text)
            .map_err(|e| broken(format!("the cached file cannot be read: {e}")))?;
        let expected = (0..count).map(|i| synthetic_id(seed, i));
        if !instances.iter().map(|i| i.id.clone()).eq(expected) {
            return Err(broken(format!(
                "{name} holds {} episodes, not the {count} of seed {seed} its name says",
                instances.len()
            )));
        }
        return Ok(SyntheticSet {
            seed,
            instances,
            file,
            reused: true,
        });
    }
    let instances: Vec<Instance> = generate(graph, seed, count, &RouteShape::map2seq_seen())?
        .into_iter()
        .map(|(inst, _)| inst)
        .collect();
    write_atomically(&file, &to_json_lines(graph, &instances))?;
    Ok(SyntheticSet {
        seed,
        instances,
        file,
        reused: false,
    })
}

/// Writes `text` to `path` through `path.partial` and a rename.
pub fn write_atomically(path: &Path, text: &str) -> NavResult<()> {
    let fail = |why: String| NavError::Output {
        path: path.to_path_buf(),
        why,
    };
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| fail(format!("cannot create its folder: {e}")))?;
    }
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, text).map_err(|e| fail(e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| fail(e.to_string()))
}
