//! Metrics on hand-worked cases (values computed by hand from the definitions in the issue
//! and the reference evaluation code).
use navagent_gpu::nav::metrics::{edit_distance, key_points, kpa, ndtw, KeyPoint};
use navagent_gpu::nav::{evaluate_path, AggregateMetrics, StreetGraph};

/// A - B - C - D - E west to east, C also joined to F (north) and G (south): C is 4-way.
fn cross() -> StreetGraph {
    let nodes = "A,0,0,0.000,unseen\nB,0,0,0.001,unseen\nC,0,0,0.002,unseen\nD,0,0,0.003,unseen\n\
                 E,0,0,0.004,unseen\nF,0,0.001,0.002,unseen\nG,0,-0.001,0.002,unseen\n";
    let mut links = String::new();
    for (a, h, b) in [
        ("A", 90, "B"),
        ("B", 90, "C"),
        ("C", 90, "D"),
        ("D", 90, "E"),
        ("C", 0, "F"),
        ("C", 180, "G"),
    ] {
        links += &format!("{a},{h},{b}\n{b},{},{a}\n", (h + 180) % 360);
    }
    StreetGraph::parse("nodes.txt", nodes, "links.txt", &links).unwrap()
}

fn p(g: &StreetGraph, s: &str) -> Vec<u32> {
    s.chars()
        .map(|c| g.index_of(&c.to_string()).unwrap())
        .collect()
}

#[test]
fn key_points_are_the_first_two_panoramas_then_steps_out_of_intersections() {
    let g = cross();
    let (b, c, d) = (p(&g, "B")[0], p(&g, "C")[0], p(&g, "D")[0]);
    let a = p(&g, "A")[0];
    assert_eq!(
        key_points(&g, &p(&g, "ABCDE")),
        vec![KeyPoint::Pano(a), KeyPoint::Pano(b), KeyPoint::Step(c, d)]
    );
    // C last: no successor, no pair.
    assert_eq!(
        key_points(&g, &p(&g, "BC")),
        vec![KeyPoint::Pano(b), KeyPoint::Pano(c)]
    );
    assert!(key_points(&g, &p(&g, "A")).is_empty());
}

#[test]
fn tc_spd_kpa_sed_ndtw_hand_worked() {
    let g = cross();
    let gold = p(&g, "ABCDE"); // 3 key points, denominator 4
                               // Wrong turn at C: A, B match; (C,F) does not; F is not contiguous to E.
    let m = evaluate_path(&g, &gold, &p(&g, "ABCF")).unwrap();
    assert_eq!((m.tc, m.spd), (0, 3));
    assert_eq!(m.kpa, 0.5);
    assert_eq!(m.sed, 0.0);
    // One short of the target: all 3 points + TC = 4/4; SED = 1 - 1/5.
    let m = evaluate_path(&g, &gold, &p(&g, "ABCD")).unwrap();
    assert_eq!((m.tc, m.spd), (1, 1));
    assert_eq!(m.kpa, 1.0);
    assert!((m.sed - 0.8).abs() < 1e-12);
    // DTW = 1 (E matched to D at one hop): exp(-1 / (2 sqrt 5)).
    assert!((m.ndtw - (-1.0 / (2.0 * 5f64.sqrt())).exp()).abs() < 1e-12);
    // Never moved: no agent key points, not done: 0 / 4; SPD 4.
    let m = evaluate_path(&g, &gold, &p(&g, "A")).unwrap();
    assert_eq!((m.tc, m.spd, m.kpa), (0, 4, 0.0));
    // Overshoot past the target back on the street is still TC (E's neighbour D).
    let m = evaluate_path(&g, &p(&g, "CDE"), &p(&g, "CDED")).unwrap();
    assert_eq!((m.tc, m.spd), (1, 1));
    // Gold (C, D): points C, D, (C,D) -> agent C, D, (C,D) all match + TC = 4 / 4.
    assert_eq!(kpa(&g, &p(&g, "CD"), &p(&g, "CD")), 1.0);
    // A one-panorama gold path has no key points: KPA is TC / 1.
    assert_eq!(kpa(&g, &p(&g, "A"), &p(&g, "A")), 1.0);
    assert_eq!(kpa(&g, &p(&g, "E"), &p(&g, "A")), 0.0);
    // A perfect path: every metric at its best.
    let m = evaluate_path(&g, &gold, &gold).unwrap();
    assert_eq!((m.tc, m.spd, m.kpa, m.ndtw, m.sed), (1, 0, 1.0, 1.0, 1.0));
}

#[test]
fn kpa_denominator_counts_repeated_gold_points() {
    let g = cross();
    // Gold C, D, C, D: points C, D, (C,D), (C,D) -> 4, denominator 5; agent C, D has the
    // three distinct ones + TC (D is the target) -> 4/5, not 4/4.
    assert!((kpa(&g, &p(&g, "CDCD"), &p(&g, "CD")) - 0.8).abs() < 1e-12);
}

#[test]
fn edit_distance_is_optimal_string_alignment() {
    assert_eq!(edit_distance(&[1, 2, 3], &[2, 1, 3]), 1); // one transposition
    assert_eq!(edit_distance(&[3, 1], &[1, 2, 3]), 3); // OSA 3 (unrestricted DL would be 2)
    assert_eq!(edit_distance(&[], &[1, 2]), 2);
    assert_eq!(edit_distance(&[1, 2, 3, 4], &[1, 3, 4]), 1);
}

#[test]
fn ndtw_penalises_detours() {
    let g = cross();
    let gold = p(&g, "ABC");
    // Detour to F and back: F costs 1 hop (F->C) matched to C; DTW 1 + 0 = 1 over sqrt 3.
    let v = ndtw(&g, &gold, &p(&g, "ABCFC")).unwrap();
    assert!(
        (v - (-1.0 / (2.0 * 3f64.sqrt())).exp()).abs() < 1e-12,
        "{v}"
    );
}

#[test]
fn aggregates_scale_like_the_papers() {
    let g = cross();
    let gold = p(&g, "ABCDE");
    let a = evaluate_path(&g, &gold, &p(&g, "ABCD")).unwrap();
    let b = evaluate_path(&g, &gold, &p(&g, "ABCF")).unwrap();
    let agg = AggregateMetrics::from_instances([&a, &b]);
    assert_eq!((agg.episodes, agg.correct), (2, 1));
    assert_eq!(agg.tc, 50.0);
    assert_eq!(agg.spd, 2.0);
    assert_eq!(agg.kpa, 75.0);
    assert!((agg.sed - 40.0).abs() < 1e-9);
    assert!(agg.table().contains("50.00"));
}
