//! The report's embedded data: one table of the panoramas around any episode (x, y in metres
//! east and north of the first episode's start, rounded to 0.1 m) and the links between them
//! (each street segment once), then per episode its scores, category, instruction, landmark
//! phrases, paths (indices into the table) and steps.
use std::collections::{HashMap, HashSet};

use serde_json::{json, Value};

use super::super::dataset::Dataset;
use super::super::episode::replay;
use super::super::graph::{PanoIdx, StreetGraph};
use super::super::metrics::AggregateMetrics;
use super::super::output::decision_json;
use super::failure::Outcome;
use super::{ReportEpisode, ReportOptions};

/// Mean Earth radius (m), for the local equirectangular projection.
const EARTH_RADIUS_M: f64 = 6_371_000.0;
/// Around each episode's paths the page shows this much more street on every side: a fraction
/// of the paths' extent, and at least a few blocks' worth (m).
pub const MAP_MARGIN_FRACTION: f64 = 0.2;
pub const MAP_MARGIN_MIN_M: f64 = 60.0;

/// Metres east and north of a reference panorama.
pub struct Projection {
    lat0: f64,
    lng0: f64,
    cos_lat0: f64,
}

impl Projection {
    pub fn around(graph: &StreetGraph, v: PanoIdx) -> Self {
        let p = graph.panorama(v);
        Self {
            lat0: p.lat,
            lng0: p.lng,
            cos_lat0: p.lat.to_radians().cos(),
        }
    }
    pub fn metres(&self, graph: &StreetGraph, v: PanoIdx) -> (f64, f64) {
        let p = graph.panorama(v);
        let k = EARTH_RADIUS_M * std::f64::consts::PI / 180.0;
        (
            (p.lng - self.lng0) * self.cos_lat0 * k,
            (p.lat - self.lat0) * k,
        )
    }
}

/// The square (min x, min y, max x, max y) in metres the page draws around `panos`; the
/// page's script computes the same one.
pub fn view_box(proj: &Projection, graph: &StreetGraph, panos: &[PanoIdx]) -> [f64; 4] {
    let mut b = [f64::MAX, f64::MAX, f64::MIN, f64::MIN];
    for &v in panos {
        let (x, y) = proj.metres(graph, v);
        b = [b[0].min(x), b[1].min(y), b[2].max(x), b[3].max(y)];
    }
    // A square around the paths' centre, as the page draws it.
    let extent = (b[2] - b[0]).max(b[3] - b[1]);
    let half = extent / 2.0 + (extent * MAP_MARGIN_FRACTION).max(MAP_MARGIN_MIN_M);
    let (cx, cy) = ((b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0);
    [cx - half, cy - half, cx + half, cy + half]
}

fn tenth(v: f64) -> f64 {
    (v * 10.0).round() / 10.0
}

pub fn report_data(
    dataset: &Dataset,
    episodes: &[ReportEpisode],
    options: &ReportOptions,
) -> Value {
    let graph = &dataset.graph;
    let origin = episodes
        .first()
        .map_or(0, |e| dataset.instances[e.position].route[0]);
    let proj = Projection::around(graph, origin);
    let all_xy: Vec<(f64, f64)> = (0..graph.len() as PanoIdx)
        .map(|v| proj.metres(graph, v))
        .collect();
    // The table: every panorama inside some episode's box, in graph order.
    let boxes: Vec<[f64; 4]> = episodes
        .iter()
        .map(|e| {
            let gold = &dataset.instances[e.position].route;
            let both: Vec<PanoIdx> = gold.iter().chain(&e.path).copied().collect();
            view_box(&proj, graph, &both)
        })
        .collect();
    let mut table_of: HashMap<PanoIdx, usize> = HashMap::new();
    let mut nodes = Vec::new();
    for (v, &(x, y)) in all_xy.iter().enumerate() {
        if boxes
            .iter()
            .any(|b| x >= b[0] && x <= b[2] && y >= b[1] && y <= b[3])
        {
            table_of.insert(v as PanoIdx, table_of.len());
            nodes.push(tenth(x));
            nodes.push(tenth(y));
        }
    }
    let mut edges = Vec::new();
    let mut seen = HashSet::new();
    let mut table_ids: Vec<(&PanoIdx, &usize)> = table_of.iter().collect();
    table_ids.sort_by_key(|(_, &i)| i);
    for (&v, &i) in table_ids {
        for e in graph.out_edges(v) {
            if let Some(&j) = table_of.get(&e.target) {
                if seen.insert((i.min(j), i.max(j))) {
                    edges.push(i);
                    edges.push(j);
                }
            }
        }
    }
    let index = |p: &PanoIdx| table_of[p];
    let eps: Vec<Value> = episodes
        .iter()
        .map(|e| {
            let inst = &dataset.instances[e.position];
            let m = &e.metrics;
            // The panorama of each agent decision, to point at it when the step is hovered.
            let at = e.actions.as_ref().map(|a| {
                let ep = replay(graph, inst, dataset.name, a);
                let automatic = ep.nav.actions().len() - ep.agent_actions().len();
                ep.nav.states()[automatic..ep.nav.states().len() - 1]
                    .iter()
                    .map(|s| index(&s.pano))
                    .collect::<Vec<_>>()
            });
            json!({
                "id": e.id,
                "cat": e.outcome.key(),
                "tc": m.tc, "spd": m.spd,
                "kpa": (m.kpa * 1e4).round() / 1e4,
                "ndtw": (m.ndtw * 1e4).round() / 1e4,
                "sed": (m.sed * 1e4).round() / 1e4,
                "stopped": e.stopped,
                "steps": e.actions.as_ref().map(Vec::len),
                "text": inst.navigation_text,
                "marks": options.landmarks.get(&inst.id).cloned().unwrap_or_default(),
                "gold": inst.route.iter().map(index).collect::<Vec<_>>(),
                "path": e.path.iter().map(index).collect::<Vec<_>>(),
                "actions": e.actions.as_ref().map(|a| a.iter().map(|x| x.as_str()).collect::<Vec<_>>()),
                "at": at,
                "decisions": e.decisions.as_ref().map(|d| d.iter().map(decision_json).collect::<Vec<_>>()),
            })
        })
        .collect();
    let aggregate = AggregateMetrics::from_instances(episodes.iter().map(|e| &e.metrics));
    let categories: Vec<Value> = Outcome::ALL
        .iter()
        .map(|&o| {
            json!({
                "key": o.key(),
                "label": o.label(),
                "count": episodes.iter().filter(|e| e.outcome == o).count(),
            })
        })
        .collect();
    json!({
        "split": dataset.label(),
        "aggregate": aggregate,
        "categories": categories,
        "nodes": nodes,
        "edges": edges,
        "episodes": eps,
    })
}
