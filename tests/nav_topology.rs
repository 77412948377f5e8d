//! The topology map on a hand-made graph: nodes, kinds, A_S against A_C, features, tensors.
use navagent_gpu::nav::topology_map::{Adjacency, NodeKind, FEATURE_DIM};
use navagent_gpu::nav::{Action, Navigator, StreetGraph, TopologyMap};

/// A street A - B - C (both directions) with B also joined to D, and D joined to C: a triangle
/// B, C, D the agent at A cannot fully see.
fn graph() -> StreetGraph {
    let nodes = "A,0,40.0,-73.0,unseen\nB,0,40.001,-73.0,unseen\nC,0,40.002,-73.0,unseen\nD,0,40.0015,-72.999,unseen\n";
    let links = "A,0,B\nB,180,A\nB,0,C\nC,180,B\nB,45,D\nD,225,B\nD,315,C\nC,135,D\n";
    StreetGraph::parse("nodes.txt", nodes, "links.txt", links).unwrap()
}

#[test]
fn map_grows_with_visits_and_keeps_the_unseen_links_for_a_c() {
    let g = graph();
    let id = |s| g.index_of(s).unwrap();
    let mut nav = Navigator::new(&g, id("A"), 0.0);
    let mut map = TopologyMap::new();
    map.update(&g, nav.state());
    // A (current) and its neighbour B (contiguous).
    assert_eq!(map.nodes(), &[id("A"), id("B")]);
    assert_eq!(
        (map.kind(0), map.kind(1)),
        (NodeKind::Current, NodeKind::Contiguous)
    );
    nav.step(Action::Forward);
    map.update(&g, nav.state());
    // At B: C and D join as contiguous; A is now visited.
    assert_eq!(map.nodes(), &[id("A"), id("B"), id("C"), id("D")]);
    assert_eq!(map.kind(0), NodeKind::Visited);
    assert_eq!(map.current_slot(), Some(1));
    // A_S: A-B, B-C, B-D seen; A_C adds C-D, never stood next to.
    let s = map.adjacency_dense(Adjacency::Built);
    let c = map.adjacency_dense(Adjacency::Complete);
    let n = map.len();
    assert_eq!(s.iter().sum::<f32>(), 6.0);
    assert_eq!(c.iter().sum::<f32>(), 8.0);
    assert_eq!((s[2 * n + 3], c[2 * n + 3], c[3 * n + 2]), (0.0, 1.0, 1.0));
    assert_eq!(map.adjacency_loss(), 2.0);
    let csr = map.adjacency_csr(Adjacency::Built);
    assert_eq!(csr.row_ptr, vec![0, 1, 4, 5, 6]);
    assert_eq!(csr.col, vec![1, 0, 2, 3, 1, 1]);
    // Rotating in place is no new visit.
    nav.step(Action::TurnAround);
    map.update(&g, nav.state());
    assert_eq!(map.visits(1), 1);
    nav.step(Action::Forward); // back to A
    map.update(&g, nav.state());
    assert_eq!(map.visits(0), 2);
}

#[test]
fn features_hold_kind_offsets_bearing_and_visit_history() {
    let g = graph();
    let id = |s| g.index_of(s).unwrap();
    let mut nav = Navigator::new(&g, id("A"), 0.0);
    let mut map = TopologyMap::new();
    map.update(&g, nav.state());
    nav.step(Action::Forward);
    map.update(&g, nav.state()); // at B heading 0
    let f = map.features(&g);
    assert_eq!(f.len(), map.len() * FEATURE_DIM);
    let row = |i: usize| &f[i * FEATURE_DIM..(i + 1) * FEATURE_DIM];
    // A: visited, 0.001 deg of latitude south (111.2 km per degree), straight behind.
    let a = row(0);
    assert_eq!(&a[0..3], &[1.0, 0.0, 0.0]);
    assert!(a[3].abs() < 1e-3 && (a[4] + 111.19).abs() < 0.05, "{a:?}");
    assert!(a[5].abs() < 1e-5 && (a[6] + 1.0).abs() < 1e-5, "{a:?}");
    assert_eq!((a[7], a[8]), (1.0, 1.0));
    // B: current, at the origin, visited now.
    let b = row(1);
    assert_eq!(&b[0..3], &[0.0, 1.0, 0.0]);
    assert_eq!(
        (b[3], b[4], b[5], b[6], b[7], b[8]),
        (0.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    );
    // C: contiguous, 111 m ahead, never visited.
    let c = row(2);
    assert_eq!(&c[0..3], &[0.0, 0.0, 1.0]);
    assert!((c[4] - 111.19).abs() < 0.05 && (c[6] - 1.0).abs() < 1e-5);
    assert_eq!((c[7], c[8]), (0.0, -1.0));
    // D: ahead and to the right (east): positive sine.
    assert!(row(3)[5] > 0.5 && row(3)[3] > 0.0);
}
