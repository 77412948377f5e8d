//! The Touchdown street graph: panoramas (nodes.txt) and directed, heading-labelled links
//! (links.txt), held as a petgraph `DiGraph` plus flat per-node edge lists in links.txt order,
//! because the reference's tie rules ("the edge that comes first") depend on that order.
use std::cell::RefCell;
use std::collections::{HashMap, VecDeque};
use std::path::Path;

use petgraph::graph::{DiGraph, NodeIndex};

use super::error::{io_err, NavError, NavResult};

/// Index of a panorama in [`StreetGraph`] (its line number in nodes.txt, from 0).
pub type PanoIdx = u32;

#[derive(Clone, Debug)]
pub struct Panorama {
    pub panoid: String,
    /// Camera yaw of the equirectangular image, degrees clockwise from north.
    pub pano_yaw_deg: f64,
    pub lat: f64,
    pub lng: f64,
    /// `seen` or `unseen` (the area split of the reference scenarios).
    pub partition: String,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OutEdge {
    /// Degrees clockwise from north, as written in links.txt (integers in the public files).
    pub heading_deg: f64,
    pub target: PanoIdx,
}

pub struct StreetGraph {
    graph: DiGraph<Panorama, f64>,
    index: HashMap<String, PanoIdx>,
    out: Vec<Vec<OutEdge>>,
    inn: Vec<Vec<PanoIdx>>,
}

thread_local! {
    static SCRATCH: RefCell<BfsScratch> = RefCell::new(BfsScratch::default());
}

/// Visited marks stamped with a generation, so a search never clears 30k entries.
#[derive(Default)]
struct BfsScratch {
    stamp: Vec<u32>,
    dist: Vec<u32>,
    parent: Vec<PanoIdx>,
    generation: u32,
    queue: VecDeque<PanoIdx>,
}

impl BfsScratch {
    fn begin(&mut self, n: usize) {
        if self.stamp.len() != n {
            self.stamp = vec![0; n];
            self.dist = vec![0; n];
            self.parent = vec![0; n];
            self.generation = 0;
        }
        self.generation = self.generation.wrapping_add(1);
        if self.generation == 0 {
            self.stamp.iter_mut().for_each(|s| *s = 0);
            self.generation = 1;
        }
        self.queue.clear();
    }
    fn seen(&self, v: PanoIdx) -> bool {
        self.stamp[v as usize] == self.generation
    }
    fn visit(&mut self, v: PanoIdx, d: u32, parent: PanoIdx) {
        self.stamp[v as usize] = self.generation;
        self.dist[v as usize] = d;
        self.parent[v as usize] = parent;
        self.queue.push_back(v);
    }
}

impl StreetGraph {
    /// Reads `<graph_dir>/nodes.txt` and `<graph_dir>/links.txt`.
    pub fn load(graph_dir: &Path) -> NavResult<Self> {
        let nodes_path = graph_dir.join("nodes.txt");
        let links_path = graph_dir.join("links.txt");
        let nodes = std::fs::read_to_string(&nodes_path).map_err(io_err(&nodes_path))?;
        let links = std::fs::read_to_string(&links_path).map_err(io_err(&links_path))?;
        Self::parse(
            &nodes_path.display().to_string(),
            &nodes,
            &links_path.display().to_string(),
            &links,
        )
    }

    /// Parses the two files' text; `nodes_name` and `links_name` label errors.
    pub fn parse(nodes_name: &str, nodes: &str, links_name: &str, links: &str) -> NavResult<Self> {
        let mut graph = DiGraph::new();
        let mut index = HashMap::new();
        for (i, raw) in nodes.lines().enumerate() {
            let line = raw.trim();
            if line.is_empty() {
                continue;
            }
            let bad = |why: String| NavError::Malformed {
                file: nodes_name.to_string(),
                line: i + 1,
                why,
                expected: "panoid,pano_yaw_deg,lat,lng,seen|unseen",
            };
            let f: Vec<&str> = line.split(',').collect();
            if f.len() != 5 {
                return Err(bad(format!("{} fields", f.len())));
            }
            let num = |s: &str, what: &str, limit: f64| {
                let v = s
                    .trim()
                    .parse::<f64>()
                    .map_err(|_| bad(format!("{what} {s:?} is not a number")))?;
                in_range(v, limit)
                    .ok_or_else(|| bad(format!("{what} {s:?} is not between -{limit} and {limit}")))
            };
            let pano = Panorama {
                panoid: f[0].to_string(),
                pano_yaw_deg: num(f[1], "pano_yaw_deg", MAX_ANGLE_DEG)?,
                lat: num(f[2], "lat", 90.0)?,
                lng: num(f[3], "lng", 180.0)?,
                partition: f[4].to_string(),
            };
            if index.contains_key(&pano.panoid) {
                return Err(bad(format!("panorama {} listed twice", pano.panoid)));
            }
            let idx = graph.add_node(pano);
            index.insert(graph[idx].panoid.clone(), idx.index() as PanoIdx);
        }
        let n = graph.node_count();
        let mut out: Vec<Vec<OutEdge>> = vec![Vec::new(); n];
        for (i, raw) in links.lines().enumerate() {
            let line = raw.trim();
            if line.is_empty() {
                continue;
            }
            let bad = |why: String| NavError::Malformed {
                file: links_name.to_string(),
                line: i + 1,
                why,
                expected: "start_panoid,heading_deg,end_panoid",
            };
            let f: Vec<&str> = line.split(',').collect();
            if f.len() != 3 {
                return Err(bad(format!("{} fields", f.len())));
            }
            let heading_deg: f64 = f[1]
                .trim()
                .parse()
                .map_err(|_| bad(format!("heading {:?} is not a number", f[1])))?;
            let heading_deg = in_range(heading_deg, MAX_ANGLE_DEG).ok_or_else(|| {
                bad(format!(
                    "heading {:?} is not an angle between -{MAX_ANGLE_DEG} and {MAX_ANGLE_DEG} degrees",
                    f[1]
                ))
            })?;
            let lookup = |id: &str, context| {
                index
                    .get(id)
                    .copied()
                    .ok_or_else(|| NavError::UnknownPanorama {
                        file: links_name.to_string(),
                        line: i + 1,
                        panoid: id.to_string(),
                        context,
                    })
            };
            let start = lookup(f[0], "link start, not in nodes.txt")?;
            let target = lookup(f[2], "link end, not in nodes.txt")?;
            // The reference keys a node's neighbours by heading: a repeated heading replaces the
            // target but keeps the first position.
            let edges = &mut out[start as usize];
            match edges.iter_mut().find(|e| e.heading_deg == heading_deg) {
                Some(e) => e.target = target,
                None => edges.push(OutEdge {
                    heading_deg,
                    target,
                }),
            }
        }
        let mut inn: Vec<Vec<PanoIdx>> = vec![Vec::new(); n];
        for (s, edges) in out.iter().enumerate() {
            for e in edges {
                graph.add_edge(
                    NodeIndex::new(s),
                    NodeIndex::new(e.target as usize),
                    e.heading_deg,
                );
                if !inn[e.target as usize].contains(&(s as PanoIdx)) {
                    inn[e.target as usize].push(s as PanoIdx);
                }
            }
        }
        Ok(Self {
            graph,
            index,
            out,
            inn,
        })
    }

    pub fn len(&self) -> usize {
        self.out.len()
    }
    pub fn is_empty(&self) -> bool {
        self.out.is_empty()
    }
    pub fn edge_count(&self) -> usize {
        self.graph.edge_count()
    }
    /// The petgraph view (node weights are panoramas, edge weights headings in degrees).
    pub fn petgraph(&self) -> &DiGraph<Panorama, f64> {
        &self.graph
    }
    pub fn index_of(&self, panoid: &str) -> Option<PanoIdx> {
        self.index.get(panoid).copied()
    }
    pub fn panorama(&self, v: PanoIdx) -> &Panorama {
        &self.graph[NodeIndex::new(v as usize)]
    }
    pub fn panoid(&self, v: PanoIdx) -> &str {
        &self.panorama(v).panoid
    }
    /// Out-edges in links.txt order.
    pub fn out_edges(&self, v: PanoIdx) -> &[OutEdge] {
        &self.out[v as usize]
    }
    /// The reference's "number of neighbours": distinct out-edge headings.
    pub fn out_degree(&self, v: PanoIdx) -> usize {
        self.out[v as usize].len()
    }
    pub fn predecessors(&self, v: PanoIdx) -> &[PanoIdx] {
        &self.inn[v as usize]
    }
    /// Heading of the first out-edge from `from` to `to` (links.txt order).
    pub fn heading_to(&self, from: PanoIdx, to: PanoIdx) -> Option<f64> {
        self.out[from as usize]
            .iter()
            .find(|e| e.target == to)
            .map(|e| e.heading_deg)
    }
    pub fn target_at(&self, from: PanoIdx, heading_deg: f64) -> Option<PanoIdx> {
        self.out[from as usize]
            .iter()
            .find(|e| e.heading_deg == heading_deg)
            .map(|e| e.target)
    }
    /// True when `a` is `b` or joined to it by an edge in either direction (the TC rule).
    pub fn is_contiguous(&self, a: PanoIdx, b: PanoIdx) -> bool {
        a == b
            || self.inn[b as usize].contains(&a)
            || self.out[b as usize].iter().any(|e| e.target == a)
    }

    /// Directed hop distance, `None` when `to` cannot be reached.
    pub fn hop_distance(&self, from: PanoIdx, to: PanoIdx) -> Option<u32> {
        self.bfs(from, to).map(|(d, _)| d)
    }

    /// A shortest directed path `from ..= to`. Ties resolve like the reference's unit-weight
    /// Dijkstra: the first discovery in breadth-first order over links.txt-ordered edges.
    pub fn shortest_path(&self, from: PanoIdx, to: PanoIdx) -> Option<Vec<PanoIdx>> {
        self.bfs(from, to).map(|(_, p)| p)
    }

    fn bfs(&self, from: PanoIdx, to: PanoIdx) -> Option<(u32, Vec<PanoIdx>)> {
        SCRATCH.with(|s| {
            let s = &mut *s.borrow_mut();
            s.begin(self.len());
            s.visit(from, 0, from);
            while let Some(v) = s.queue.pop_front() {
                if v == to {
                    let mut path = vec![v];
                    let mut c = v;
                    while c != from {
                        c = s.parent[c as usize];
                        path.push(c);
                    }
                    path.reverse();
                    return Some((s.dist[v as usize], path));
                }
                let d = s.dist[v as usize] + 1;
                for e in &self.out[v as usize] {
                    if !s.seen(e.target) {
                        s.visit(e.target, d, v);
                    }
                }
            }
            None
        })
    }

    /// Hop distances from every node of `sources` to `target`, searching backwards from
    /// `target` and stopping once all sources are found. `None` where unreachable.
    pub fn hop_distances_to(&self, sources: &[PanoIdx], target: PanoIdx) -> Vec<Option<u32>> {
        SCRATCH.with(|s| {
            let s = &mut *s.borrow_mut();
            s.begin(self.len());
            s.visit(target, 0, target);
            let mut missing: Vec<PanoIdx> = sources.to_vec();
            missing.sort_unstable();
            missing.dedup();
            let mut left = missing.len();
            while let Some(v) = s.queue.pop_front() {
                if missing.binary_search(&v).is_ok() {
                    left -= 1;
                    if left == 0 {
                        break;
                    }
                }
                let d = s.dist[v as usize] + 1;
                for &p in &self.inn[v as usize] {
                    if !s.seen(p) {
                        s.visit(p, d, v);
                    }
                }
            }
            sources
                .iter()
                .map(|&v| s.seen(v).then(|| s.dist[v as usize]))
                .collect()
        })
    }
}

/// The largest angle, in degrees, a graph or dataset file may hold (the real files hold 0..359;
/// NaN or 1e308 would load and turn every heading comparison into nonsense).
pub const MAX_ANGLE_DEG: f64 = 360.0;

/// `v` when it is finite and within ±`limit`.
pub fn in_range(v: f64, limit: f64) -> Option<f64> {
    (v.is_finite() && v.abs() <= limit).then_some(v)
}

/// The reference's closest heading: smallest absolute angular difference, first wins ties.
pub fn closest_heading(heading_deg: f64, headings: impl IntoIterator<Item = f64>) -> Option<f64> {
    let mut best: Option<(f64, f64)> = None;
    for h in headings {
        let key = 180.0 - ((heading_deg - h).abs() - 180.0).abs();
        if best.is_none_or(|(k, _)| key < k) {
            best = Some((key, h));
        }
    }
    best.map(|(_, h)| h)
}

/// Signed angle from `from_deg` to `to_deg` in (-180, 180]; left (counter-clockwise) negative.
pub fn relative_angle(from_deg: f64, to_deg: f64) -> f64 {
    let mut a = to_deg - from_deg;
    if a > 180.0 {
        a -= 360.0;
    }
    if a <= -180.0 {
        a += 360.0;
    }
    a
}

/// Python's `%` for floats: the result takes the sign of the divisor.
pub fn py_mod(a: f64, m: f64) -> f64 {
    let r = a % m;
    if r != 0.0 && (r < 0.0) != (m < 0.0) {
        r + m
    } else {
        r
    }
}
