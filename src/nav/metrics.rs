//! Per-instance metrics and their averages, defined like the reference evaluations:
//! TC, SPD and KPA from VELMA `vln/evaluate.py`; nDTW and SED from ORAR
//! (`map2seq_vln` `vln/env.py`), the code behind the other published Touchdown/Map2seq figures.
use serde::Serialize;

use super::error::{NavError, NavResult};
use super::graph::{PanoIdx, StreetGraph};

/// ORAR's `_SUCCESS_THRESHOLD` (hops), the nDTW scale; ORAR divides by threshold·sqrt(|ref|).
pub const NDTW_THRESHOLD_HOPS: f64 = 2.0;

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct InstanceMetrics {
    /// 1 when the final panorama is the target or contiguous to it, else 0.
    pub tc: u8,
    /// Directed shortest-path length in edges from the final panorama to the target.
    pub spd: u32,
    /// Key-point accuracy, a fraction in [0, 1].
    pub kpa: f64,
    /// Normalised dynamic time warping with hop costs, in [0, 1].
    pub ndtw: f64,
    /// Success weighted by (Damerau-Levenshtein) edit distance, in [0, 1].
    pub sed: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum KeyPoint {
    Pano(PanoIdx),
    Step(PanoIdx, PanoIdx),
}

/// The first two panoramas (each a point of its own), then (p_i, p_i+1) for every p_i with
/// more than two out-edges that has a successor. A path of one panorama has none.
pub fn key_points(graph: &StreetGraph, path: &[PanoIdx]) -> Vec<KeyPoint> {
    if path.len() <= 1 {
        return Vec::new();
    }
    let mut points = vec![KeyPoint::Pano(path[0]), KeyPoint::Pano(path[1])];
    for w in path.windows(2) {
        if graph.out_degree(w[0]) > 2 {
            points.push(KeyPoint::Step(w[0], w[1]));
        }
    }
    points
}

pub fn task_completed(graph: &StreetGraph, final_pano: PanoIdx, target: PanoIdx) -> bool {
    graph.is_contiguous(final_pano, target)
}

/// KPA: |set(gold points) ∩ set(agent points)| (+1 when TC) over (number of gold points + 1);
/// the denominator counts repeated gold points, as the reference does.
pub fn kpa(graph: &StreetGraph, gold: &[PanoIdx], agent: &[PanoIdx]) -> f64 {
    let gold_points = key_points(graph, gold);
    let agent_points = key_points(graph, agent);
    let mut unique_gold = gold_points.clone();
    dedup_keep_order(&mut unique_gold);
    let mut correct = unique_gold
        .iter()
        .filter(|p| agent_points.contains(p))
        .count();
    if task_completed(graph, *agent.last().unwrap(), *gold.last().unwrap()) {
        correct += 1;
    }
    correct as f64 / (gold_points.len() + 1) as f64
}

fn dedup_keep_order(v: &mut Vec<KeyPoint>) {
    let mut seen = std::collections::HashSet::new();
    v.retain(|p| seen.insert(*p));
}

/// ORAR's nDTW: exp(-DTW / (threshold · sqrt(|reference|))), cost = directed hop distance
/// from the agent's panorama to the reference panorama.
pub fn ndtw(graph: &StreetGraph, gold: &[PanoIdx], agent: &[PanoIdx]) -> NavResult<f64> {
    let (n, m) = (agent.len(), gold.len());
    // cost[i][j] = hops agent[i] -> gold[j]; one backward search per gold panorama.
    let mut cost = vec![0.0f64; n * m];
    for (j, &g) in gold.iter().enumerate() {
        let d = graph.hop_distances_to(agent, g);
        for (i, di) in d.into_iter().enumerate() {
            cost[i * m + j] = di.ok_or_else(|| unreachable(graph, agent[i], g))? as f64;
        }
    }
    let mut dtw = vec![f64::INFINITY; (n + 1) * (m + 1)];
    dtw[0] = 0.0;
    for i in 1..=n {
        for j in 1..=m {
            let best = dtw[(i - 1) * (m + 1) + j]
                .min(dtw[i * (m + 1) + j - 1])
                .min(dtw[(i - 1) * (m + 1) + j - 1]);
            dtw[i * (m + 1) + j] = cost[(i - 1) * m + (j - 1)] + best;
        }
    }
    let total = dtw[n * (m + 1) + m];
    Ok((-total / (NDTW_THRESHOLD_HOPS * (m as f64).sqrt())).exp())
}

/// Optimal-string-alignment Damerau-Levenshtein distance (adjacent transpositions count 1),
/// the variant of the `pyxDamerauLevenshtein` package ORAR uses.
pub fn edit_distance(a: &[PanoIdx], b: &[PanoIdx]) -> usize {
    let (n, m) = (a.len(), b.len());
    let w = m + 1;
    let mut d = vec![0usize; (n + 1) * w];
    for i in 0..=n {
        d[i * w] = i;
    }
    for (j, first_row) in d.iter_mut().enumerate().take(w) {
        *first_row = j;
    }
    for i in 1..=n {
        for j in 1..=m {
            let sub = usize::from(a[i - 1] != b[j - 1]);
            let mut v = (d[(i - 1) * w + j] + 1)
                .min(d[i * w + j - 1] + 1)
                .min(d[(i - 1) * w + j - 1] + sub);
            if i > 1 && j > 1 && a[i - 1] == b[j - 2] && a[i - 2] == b[j - 1] {
                v = v.min(d[(i - 2) * w + j - 2] + 1);
            }
            d[i * w + j] = v;
        }
    }
    d[n * w + m]
}

fn unreachable(graph: &StreetGraph, from: PanoIdx, to: PanoIdx) -> NavError {
    NavError::Unreachable {
        from: graph.panoid(from).to_string(),
        to: graph.panoid(to).to_string(),
    }
}

/// All metrics of one agent path against its gold route (both start first, non-empty).
pub fn evaluate_path(
    graph: &StreetGraph,
    gold: &[PanoIdx],
    agent: &[PanoIdx],
) -> NavResult<InstanceMetrics> {
    let target = *gold.last().expect("gold route is never empty");
    let last = *agent.last().expect("agent path is never empty");
    let tc = task_completed(graph, last, target);
    let spd = graph
        .hop_distance(last, target)
        .ok_or_else(|| unreachable(graph, last, target))?;
    let ed = edit_distance(agent, gold) as f64 / agent.len().max(gold.len()) as f64;
    Ok(InstanceMetrics {
        tc: u8::from(tc),
        spd,
        kpa: kpa(graph, gold, agent),
        ndtw: ndtw(graph, gold, agent)?,
        sed: if tc { 1.0 - ed } else { 0.0 },
    })
}

/// Averages over instances; TC, KPA, nDTW and SED x100 like the papers' tables.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct AggregateMetrics {
    pub episodes: usize,
    /// Episodes with TC = 1.
    pub correct: usize,
    pub tc: f64,
    pub spd: f64,
    pub kpa: f64,
    pub ndtw: f64,
    pub sed: f64,
}

impl AggregateMetrics {
    pub fn from_instances<'a>(metrics: impl IntoIterator<Item = &'a InstanceMetrics>) -> Self {
        let mut a = AggregateMetrics::default();
        for m in metrics {
            a.episodes += 1;
            a.correct += m.tc as usize;
            a.spd += m.spd as f64;
            a.kpa += m.kpa;
            a.ndtw += m.ndtw;
            a.sed += m.sed;
        }
        if a.episodes > 0 {
            let n = a.episodes as f64;
            a.tc = a.correct as f64 / n * 100.0;
            a.spd /= n;
            a.kpa = a.kpa / n * 100.0;
            a.ndtw = a.ndtw / n * 100.0;
            a.sed = a.sed / n * 100.0;
        }
        a
    }

    /// A two-line plain-text table.
    pub fn table(&self) -> String {
        format!(
            "{:>8} {:>8} {:>7} {:>7} {:>7} {:>7}\n{:>8} {:>8} {:>7.2} {:>7.2} {:>7.2} {:>7.2}",
            "episodes",
            "TC",
            "SPD",
            "KPA",
            "nDTW",
            "SED",
            self.episodes,
            format!("{:.2}", self.tc),
            self.spd,
            self.kpa,
            self.ndtw,
            self.sed
        )
    }
}
