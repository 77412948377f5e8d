//! NavAgent's growing scene topology S_t: visited nodes, the current node and their contiguous
//! (out-edge neighbour) nodes, with per-node features and two adjacencies over the same nodes:
//! A_S, the links the agent has seen (out-edges of nodes it stood on), and A_C, all links of the
//! full street graph among those nodes, for the paper's loss ‖A_S − A_C‖². Both adjacencies are
//! symmetric (a street link joins two nodes whichever way it was observed), without self loops.
use std::collections::{HashMap, HashSet};

use super::graph::{relative_angle, PanoIdx, StreetGraph};
use super::navigator::State;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NodeKind {
    Visited = 0,
    Current = 1,
    Contiguous = 2,
}

/// Feature layout of one node (f32 each):
/// 0..3 one-hot kind (visited, current, contiguous); 3 east and 4 north of the current node in
/// metres; 5 sin and 6 cos of the bearing relative to the current heading (0, 0 for the
/// current node); 7 visit count; 8 steps since the last visit (-1 when never visited).
pub const FEATURE_DIM: usize = 9;

/// Mean Earth radius in metres (IUGG), for the local equirectangular projection.
const EARTH_RADIUS_M: f64 = 6_371_008.8;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Adjacency {
    /// A_S: links observed by the agent.
    Built,
    /// A_C: links of the full graph among the map's nodes.
    Complete,
}

/// Compressed sparse rows: row i's columns are `col[row_ptr[i]..row_ptr[i+1]]`.
#[derive(Clone, Debug, PartialEq)]
pub struct Csr {
    pub row_ptr: Vec<u32>,
    pub col: Vec<u32>,
    pub val: Vec<f32>,
}

#[derive(Clone, Debug, Default)]
pub struct TopologyMap {
    nodes: Vec<PanoIdx>,
    slot: HashMap<PanoIdx, u32>,
    visits: Vec<u32>,
    last_visit: Vec<Option<u32>>,
    built: Vec<Vec<u32>>,
    complete: Vec<Vec<u32>>,
    built_set: HashSet<(u32, u32)>,
    current: Option<(u32, f64)>,
    step: u32,
}

impl TopologyMap {
    pub fn new() -> Self {
        Self::default()
    }

    /// Number of nodes in S_t.
    pub fn len(&self) -> usize {
        self.nodes.len()
    }
    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }
    /// Graph panoramas in map order (the row order of every tensor).
    pub fn nodes(&self) -> &[PanoIdx] {
        &self.nodes
    }
    pub fn current_slot(&self) -> Option<usize> {
        self.current.map(|(s, _)| s as usize)
    }
    pub fn kind(&self, slot: usize) -> NodeKind {
        if self.current.map(|c| c.0 as usize) == Some(slot) {
            NodeKind::Current
        } else if self.visits[slot] > 0 {
            NodeKind::Visited
        } else {
            NodeKind::Contiguous
        }
    }
    pub fn visits(&self, slot: usize) -> u32 {
        self.visits[slot]
    }

    /// Records the agent standing at `state` (call once per step, the start included).
    /// Only the new node's neighbourhood is touched.
    pub fn update(&mut self, graph: &StreetGraph, state: State) {
        let s = self.add_node(graph, state.pano);
        self.step += 1;
        let rotated_only = self.current.map(|c| c.0) == Some(s);
        self.current = Some((s, state.heading_deg));
        if !rotated_only {
            self.visits[s as usize] += 1;
        }
        self.last_visit[s as usize] = Some(self.step);
        for e in graph.out_edges(state.pano) {
            let t = self.add_node(graph, e.target);
            self.add_built(s, t);
        }
    }

    fn add_node(&mut self, graph: &StreetGraph, pano: PanoIdx) -> u32 {
        if let Some(&s) = self.slot.get(&pano) {
            return s;
        }
        let s = self.nodes.len() as u32;
        self.nodes.push(pano);
        self.slot.insert(pano, s);
        self.visits.push(0);
        self.last_visit.push(None);
        self.built.push(Vec::new());
        self.complete.push(Vec::new());
        let others = graph
            .out_edges(pano)
            .iter()
            .map(|e| e.target)
            .chain(graph.predecessors(pano).iter().copied());
        for o in others {
            if let Some(&t) = self.slot.get(&o) {
                if t != s && !self.complete[s as usize].contains(&t) {
                    self.complete[s as usize].push(t);
                    self.complete[t as usize].push(s);
                }
            }
        }
        s
    }

    fn add_built(&mut self, a: u32, b: u32) {
        if a == b || !self.built_set.insert((a.min(b), a.max(b))) {
            return;
        }
        self.built[a as usize].push(b);
        self.built[b as usize].push(a);
    }

    /// Row-major `len() x FEATURE_DIM` node features.
    pub fn features(&self, graph: &StreetGraph) -> Vec<f32> {
        let mut out = vec![0f32; self.len() * FEATURE_DIM];
        let Some((cs, heading)) = self.current else {
            return out;
        };
        let c = graph.panorama(self.nodes[cs as usize]);
        let cos_lat = c.lat.to_radians().cos();
        for (i, &pano) in self.nodes.iter().enumerate() {
            let row = &mut out[i * FEATURE_DIM..(i + 1) * FEATURE_DIM];
            row[self.kind(i) as usize] = 1.0;
            let p = graph.panorama(pano);
            let east = (p.lng - c.lng).to_radians() * cos_lat * EARTH_RADIUS_M;
            let north = (p.lat - c.lat).to_radians() * EARTH_RADIUS_M;
            row[3] = east as f32;
            row[4] = north as f32;
            if i != cs as usize {
                let bearing = east.atan2(north).to_degrees();
                let rel = relative_angle(heading, bearing).to_radians();
                row[5] = rel.sin() as f32;
                row[6] = rel.cos() as f32;
            }
            row[7] = self.visits[i] as f32;
            row[8] = self.last_visit[i].map_or(-1.0, |v| (self.step - v) as f32);
        }
        out
    }

    fn lists(&self, which: Adjacency) -> &[Vec<u32>] {
        match which {
            Adjacency::Built => &self.built,
            Adjacency::Complete => &self.complete,
        }
    }

    /// Row-major `len() x len()` 0/1 adjacency.
    pub fn adjacency_dense(&self, which: Adjacency) -> Vec<f32> {
        let n = self.len();
        let mut a = vec![0f32; n * n];
        for (i, row) in self.lists(which).iter().enumerate() {
            for &j in row {
                a[i * n + j as usize] = 1.0;
            }
        }
        a
    }

    /// The same adjacency in CSR form, columns sorted.
    pub fn adjacency_csr(&self, which: Adjacency) -> Csr {
        let mut row_ptr = vec![0u32];
        let mut col = Vec::new();
        for row in self.lists(which) {
            let mut r = row.clone();
            r.sort_unstable();
            col.extend_from_slice(&r);
            row_ptr.push(col.len() as u32);
        }
        let val = vec![1.0; col.len()];
        Csr { row_ptr, col, val }
    }

    /// ‖A_S − A_C‖², the squared Frobenius norm of the difference.
    pub fn adjacency_loss(&self) -> f32 {
        let s = self.adjacency_dense(Adjacency::Built);
        let c = self.adjacency_dense(Adjacency::Complete);
        s.iter().zip(&c).map(|(a, b)| (a - b) * (a - b)).sum()
    }
}
