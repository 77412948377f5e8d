//! Synthetic episodes on the real seen-area graph (../shared/data, when present): every route
//! is a walk of links.txt inside the area nodes.txt marks seen (both files read here on their
//! own, not through the graph type); the gold agent through the real episode loop ends exactly
//! at each route's last panorama; each instruction, parsed back by a reader written here,
//! states the turns and counts of the gold episode (recomputed here from the episode's states);
//! the cache file is byte-identical for a seed, differs across seeds and is reused; and the
//! routes' length and turn statistics stay within stated bounds of the real seen routes'.
use std::collections::HashSet;
use std::path::{Path, PathBuf};

use navagent_gpu::nav::sample::map2seq_sample;
use navagent_gpu::nav::synthetic::{cached, generate, RouteFacts, RouteShape, RouteStats};
use navagent_gpu::nav::{
    replay, run_episodes, Action, Dataset, DatasetName, GoldAgent, Instance, NavError, Scenario,
    SchedulerConfig, StreetGraph,
};
use navagent_gpu::train::leak_free_instances;

const REAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data");

fn seen_graph_dir() -> Option<PathBuf> {
    let dir = Path::new(REAL).join("map2seq_seen/graph");
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("{REAL} not present: synthetic episodes on the public graph are not checked");
        None
    }
}

fn tempdir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("navagent-synth-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The cache file of `seed`/`count`, read back with the dataset loader as a split file.
fn written_split(graph_dir: &Path, cache: &Path, seed: u64, count: usize) -> (Dataset, Vec<u8>) {
    let graph = StreetGraph::load(graph_dir).unwrap();
    let set = cached(&graph, cache, seed, count).unwrap();
    let bytes = std::fs::read(&set.file).unwrap();
    let ds = Dataset::parse(
        DatasetName::Map2seq,
        Scenario::Seen,
        "synthetic",
        graph,
        &set.file.display().to_string(),
        std::str::from_utf8(&bytes).unwrap(),
    )
    .unwrap();
    (ds, bytes)
}

#[test]
fn routes_are_seen_area_walks_that_the_gold_agent_walks_exactly() {
    let Some(dir) = seen_graph_dir() else { return };
    let nodes = std::fs::read_to_string(dir.join("nodes.txt")).unwrap();
    let seen: HashSet<&str> = nodes
        .lines()
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|f| f.len() == 5 && f[4].trim() == "seen")
        .map(|f| f[0])
        .collect();
    let links = std::fs::read_to_string(dir.join("links.txt")).unwrap();
    let linked: HashSet<(&str, &str)> = links
        .lines()
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|f| f.len() == 3)
        .map(|f| (f[0], f[2]))
        .collect();
    let cache = tempdir("walks");
    for seed in [0, 1, 2] {
        let (ds, _) = written_split(&dir, &cache, seed, 200);
        assert_eq!(ds.instances.len(), 200);
        let summary = run_episodes(
            &ds,
            &mut GoldAgent,
            &SchedulerConfig {
                batch_size: 16,
                progress: false,
            },
        )
        .unwrap();
        for (inst, result) in ds.instances.iter().zip(&summary.results) {
            let ids: Vec<&str> = inst.route.iter().map(|&p| ds.graph.panoid(p)).collect();
            for w in ids.windows(2) {
                assert!(
                    linked.contains(&(w[0], w[1])),
                    "{}: {w:?} not linked",
                    inst.id
                );
            }
            for p in &ids {
                assert!(seen.contains(p), "{}: {p} outside the seen area", inst.id);
            }
            let distinct: HashSet<&&str> = ids.iter().collect();
            assert_eq!(distinct.len(), ids.len(), "{} revisits a panorama", inst.id);
            assert!(result.stopped, "{} did not stop", inst.id);
            assert_eq!(
                result.path, inst.route,
                "{}: the gold walk differs",
                inst.id
            );
            assert_eq!(result.metrics.tc, 1);
            assert_eq!(result.metrics.spd, 0);
            assert!(!result.actions.contains(&Action::TurnAround), "{}", inst.id);
        }
    }
    std::fs::remove_dir_all(&cache).ok();
}

/// What an instruction should say: per turn (direction, which intersection of its leg), then
/// the stop (intersections in the last leg, steps after the last of them).
#[derive(Debug, PartialEq)]
struct Said {
    turns: Vec<(&'static str, usize)>,
    stop: (usize, usize),
}

/// Recomputed from the gold episode's states: an intersection is an arrival at a panorama with
/// more than two out-edges (the agent's observation line); a turn is a left/right action.
fn expected(graph: &StreetGraph, inst: &Instance) -> Said {
    let actions: Vec<Action> = run_gold(graph, inst);
    let ep = replay(graph, inst, DatasetName::Map2seq, &actions);
    let states = ep.nav.states();
    let all = ep.nav.actions();
    let (mut turns, mut since, mut moved_since) = (Vec::new(), 0, 0);
    for (i, a) in all.iter().enumerate() {
        if states[i + 1].pano != states[i].pano {
            moved_since += 1;
            if graph.out_degree(states[i + 1].pano) > 2 {
                since += 1;
                moved_since = 0;
            }
        }
        if matches!(a, Action::Left | Action::Right) {
            turns.push((if *a == Action::Left { "left" } else { "right" }, since));
            since = 0;
            moved_since = 0;
        }
    }
    Said {
        turns,
        stop: (since, moved_since),
    }
}

fn run_gold(graph: &StreetGraph, inst: &Instance) -> Vec<Action> {
    let mut ep = navagent_gpu::nav::Episode::start(graph, inst, DatasetName::Map2seq);
    while ep.wants_action() {
        let a = navagent_gpu::nav::gold_action(&ep.nav, &inst.route);
        if ep.apply(a) == Action::Stop {
            break;
        }
    }
    ep.agent_actions().to_vec()
}

/// A number written as a word, a digit string or an ordinal ("next"/"following" count 1).
fn number(word: &str) -> Option<usize> {
    const WORDS: [&str; 10] = [
        "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten",
    ];
    const ORD: [&str; 10] = [
        "first", "second", "third", "fourth", "fifth", "sixth", "seventh", "eighth", "ninth",
        "tenth",
    ];
    let w = word.trim_matches(|c: char| !c.is_alphanumeric());
    if let Some(i) = WORDS.iter().position(|&x| x == w) {
        return Some(i + 1);
    }
    if let Some(i) = ORD.iter().position(|&x| x == w) {
        return Some(i + 1);
    }
    if w == "next" || w == "following" {
        return Some(1);
    }
    w.trim_end_matches("th").parse().ok()
}

/// The number just before `noun` ("3 intersections", "the second intersection"), if any.
fn number_before(words: &[&str], noun: &str) -> Option<usize> {
    let at = words.iter().position(|w| w.starts_with(noun))?;
    words[..at].last().and_then(|w| number(w))
}

/// Reads an instruction back into turns and the stop.
fn parse(text: &str) -> Said {
    let lower = text.to_lowercase();
    let sentences: Vec<&str> = lower.split(". ").collect();
    let mut turns = Vec::new();
    let mut stop = None;
    for s in sentences {
        let words: Vec<&str> = s.split_whitespace().collect();
        let dir = words
            .iter()
            .map(|w| w.trim_matches(|c: char| !c.is_alphabetic()))
            .find(|w| *w == "left" || *w == "right");
        if let Some(d) = dir {
            let d = if d == "left" { "left" } else { "right" };
            // "... at the third one" / "at the second intersection" / "the intersection".
            let nth = words
                .iter()
                .rev()
                .find_map(|w| {
                    let w = w.trim_matches(|c: char| !c.is_alphanumeric());
                    (!w.chars().all(|c| c.is_ascii_digit()) && w != "one")
                        .then(|| number(w))
                        .flatten()
                })
                .unwrap_or(1);
            turns.push((d, nth));
        } else if s.contains("stop") {
            let m = if s.contains("intersection") {
                number_before(&words, "intersection").unwrap_or(1)
            } else {
                0
            };
            let steps = number_before(&words, "step").unwrap_or(0);
            stop = Some((m, steps));
        }
        // Sentences with neither ("Pass two intersections.") lead into the next one, which
        // names the intersection itself.
    }
    Said {
        turns,
        stop: stop.expect("every instruction says where to stop"),
    }
}

#[test]
fn instructions_state_the_routes_turns_and_counts() {
    let Some(dir) = seen_graph_dir() else { return };
    let graph = StreetGraph::load(&dir).unwrap();
    for seed in [3, 4, 5, 6] {
        let episodes = generate(&graph, seed, 150, &RouteShape::map2seq_seen()).unwrap();
        for (k, (inst, _)) in episodes.iter().enumerate() {
            let want = expected(&graph, inst);
            let got = parse(&inst.navigation_text);
            if k < 3 {
                eprintln!("seed {seed}: {:?}\n    {want:?}", inst.navigation_text);
            }
            assert_eq!(got, want, "{}: {:?}", inst.id, inst.navigation_text);
            assert!(
                !inst.navigation_text.contains("  ") && inst.navigation_text.ends_with('.'),
                "{:?}",
                inst.navigation_text
            );
        }
    }
    // Hand-checked against the route: seed 3's first episode.
    let first = &generate(&graph, 3, 1, &RouteShape::map2seq_seen()).unwrap()[0].0;
    eprintln!("seed 3 episode 0: {}", first.navigation_text);
}

#[test]
fn a_seed_gives_the_same_file_and_the_file_is_reused() {
    let Some(dir) = seen_graph_dir() else { return };
    let (a, b) = (tempdir("same-a"), tempdir("same-b"));
    let (ds_a, bytes_a) = written_split(&dir, &a, 11, 50);
    let (_, bytes_b) = written_split(&dir, &b, 11, 50);
    assert_eq!(bytes_a, bytes_b, "seed 11 made two different files");
    let (ds_c, bytes_c) = written_split(&dir, &a, 12, 50);
    assert_ne!(bytes_a, bytes_c, "seeds 11 and 12 made the same file");
    let routes_a: HashSet<&Vec<u32>> = ds_a.instances.iter().map(|i| &i.route).collect();
    let shared = ds_c
        .instances
        .iter()
        .filter(|i| routes_a.contains(&i.route))
        .count();
    assert!(shared < 5, "{shared} of 50 routes repeat across seeds");

    // A second call reads the file instead of writing it; a broken file is named.
    let graph = StreetGraph::load(&dir).unwrap();
    let again = cached(&graph, &a, 11, 50).unwrap();
    assert!(again.reused);
    assert_eq!(std::fs::read(&again.file).unwrap(), bytes_a);
    let first_id = &ds_a.instances[0].id;
    assert_eq!(again.instances[0].id, *first_id);
    std::fs::write(&again.file, &bytes_a[..bytes_a.len() / 2]).unwrap();
    let err = cached(&graph, &a, 11, 50).err().unwrap().to_string();
    assert!(err.contains(&again.file.display().to_string()), "{err}");
    assert!(err.contains("delete the file"), "{err}");
    for d in [a, b] {
        std::fs::remove_dir_all(d).ok();
    }
}

/// Bounds: mean length within 1 panorama and its sd within 1, mean turns within 0.15, the turn
/// histogram within 0.08 in total variation, mean intersections within 0.6 (the synthetic
/// routes pass fewer: measured 3.41 against 3.73, BENCHMARKS.md).
#[test]
fn route_statistics_are_close_to_the_real_seen_routes() {
    if seen_graph_dir().is_none() {
        return;
    }
    let splits = ["dev".to_string(), "test".to_string()];
    let set = leak_free_instances(
        Path::new(REAL),
        DatasetName::Map2seq,
        Scenario::Seen,
        &splits,
    )
    .unwrap();
    let real: Vec<RouteFacts> = set
        .kept
        .iter()
        .map(|i| RouteFacts::of(&set.graph, i, DatasetName::Map2seq))
        .collect();
    let synthetic: Vec<RouteFacts> = generate(&set.graph, 0, 1000, &RouteShape::map2seq_seen())
        .unwrap()
        .into_iter()
        .map(|(_, f)| f)
        .collect();
    let (r, s) = (RouteStats::of(&real), RouteStats::of(&synthetic));
    eprintln!("real      {r}\nsynthetic {s}");
    assert_eq!(r.routes, 1172);
    assert!((r.panoramas.mean - s.panoramas.mean).abs() < 1.0);
    assert!((r.panoramas.std - s.panoramas.std).abs() < 1.0);
    assert_eq!((s.panoramas.min, s.panoramas.max), (35, 45));
    assert!((r.turns.mean - s.turns.mean).abs() < 0.15);
    let tv: f64 = r
        .turn_histogram
        .iter()
        .zip(&s.turn_histogram)
        .map(|(a, b)| (a - b).abs())
        .sum::<f64>()
        / 2.0;
    assert!(tv < 0.08, "turn histograms differ by {tv}");
    assert!((r.intersections.mean - s.intersections.mean).abs() < 0.6);
    assert_eq!(s.with_turn_around, 0.0);
}

#[test]
fn a_graph_without_room_for_routes_is_refused_by_name() {
    // No seen area at all: a crossing of four streets, every panorama unseen.
    let nodes = "c,0,40.7,-74.0,unseen\nn,0,40.8,-74.0,unseen\ns,0,40.6,-74.0,unseen\n";
    let links = "c,0,n\nc,180,s\nn,180,c\ns,0,c\n";
    let graph = StreetGraph::parse("nodes.txt", nodes, "links.txt", links).unwrap();
    let err = generate(&graph, 0, 3, &RouteShape::map2seq_seen())
        .err()
        .unwrap();
    assert!(matches!(err, NavError::Synthetic { .. }), "{err}");
    assert!(err.to_string().contains("no seen-area panorama"), "{err}");
    // The embedded sample is cut from the unseen area and holds 3 seen panoramas: too few for
    // a 35-panorama route, which it says instead of looping.
    let sample = map2seq_sample();
    let err = generate(&sample.graph, 0, 1, &RouteShape::map2seq_seen())
        .err()
        .unwrap();
    assert!(err.to_string().contains("seen area is too small"), "{err}");
}
