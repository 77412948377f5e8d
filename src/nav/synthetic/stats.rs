//! Route statistics (length, turns, intersections) of a set of gold episodes, to compare the
//! synthetic routes with the real ones they imitate.
use super::facts::RouteFacts;

/// Mean, spread and extremes of one per-route count.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Summary {
    pub mean: f64,
    pub std: f64,
    pub min: usize,
    pub max: usize,
}

impl Summary {
    pub fn of(values: impl IntoIterator<Item = usize>) -> Self {
        let v: Vec<usize> = values.into_iter().collect();
        let n = v.len().max(1) as f64;
        let mean = v.iter().sum::<usize>() as f64 / n;
        let var = v.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
        Self {
            mean,
            std: var.sqrt(),
            min: v.iter().copied().min().unwrap_or(0),
            max: v.iter().copied().max().unwrap_or(0),
        }
    }
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:.2} ± {:.2} ({}..{})",
            self.mean, self.std, self.min, self.max
        )
    }
}

/// The statistics of a set of routes.
#[derive(Clone, Debug, PartialEq)]
pub struct RouteStats {
    pub routes: usize,
    /// Panoramas per route.
    pub panoramas: Summary,
    /// Turn events (rotations in place at one panorama count once) per route.
    pub turns: Summary,
    /// Intersection arrivals per route.
    pub intersections: Summary,
    /// Fraction of routes with `k` turns, `k` = 0, 1, … (the last entry: that many or more).
    pub turn_histogram: Vec<f64>,
    /// Which intersection the first turn is at (routes with a turn).
    pub first_turn_intersection: Summary,
    /// Panoramas moved after the last turn (routes with a turn).
    pub steps_after_last_turn: Summary,
    /// Fraction of routes whose last panorama is an intersection.
    pub ends_at_intersection: f64,
    /// Fraction of turns that take more than one rotation.
    pub multi_rotation_turns: f64,
    /// Fraction of routes the teacher walks with a turn_around.
    pub with_turn_around: f64,
}

/// Turn counts at and beyond this share the histogram's last bin.
pub const TURN_HISTOGRAM_BINS: usize = 5;

impl RouteStats {
    pub fn of(facts: &[RouteFacts]) -> Self {
        let n = facts.len().max(1) as f64;
        let mut turn_histogram = vec![0.0; TURN_HISTOGRAM_BINS];
        for f in facts {
            turn_histogram[f.turns.len().min(TURN_HISTOGRAM_BINS - 1)] += 1.0 / n;
        }
        let all_turns: usize = facts.iter().map(|f| f.turns.len()).sum();
        let multi = facts
            .iter()
            .flat_map(|f| &f.turns)
            .filter(|t| t.rotations > 1)
            .count();
        Self {
            routes: facts.len(),
            panoramas: Summary::of(facts.iter().map(|f| f.panoramas)),
            turns: Summary::of(facts.iter().map(|f| f.turns.len())),
            intersections: Summary::of(facts.iter().map(|f| f.intersection_indexes.len())),
            first_turn_intersection: Summary::of(
                facts
                    .iter()
                    .filter(|f| !f.turns.is_empty())
                    .map(|f| f.legs()[0].intersections),
            ),
            steps_after_last_turn: Summary::of(
                facts
                    .iter()
                    .filter_map(|f| Some(f.panoramas - 1 - f.turns.last()?.route_index)),
            ),
            turn_histogram,
            ends_at_intersection: facts
                .iter()
                .filter(|f| f.intersection_indexes.last() == Some(&(f.panoramas - 1)))
                .count() as f64
                / n,
            multi_rotation_turns: multi as f64 / all_turns.max(1) as f64,
            with_turn_around: facts.iter().filter(|f| f.turns_around()).count() as f64 / n,
        }
    }
}

impl std::fmt::Display for RouteStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let hist: Vec<String> = self
            .turn_histogram
            .iter()
            .map(|p| format!("{:.3}", p))
            .collect();
        write!(
            f,
            "{} routes: panoramas {}, turns {}, intersections {}, turn histogram 0..{}+ [{}], \
             first turn at intersection {}, steps after the last turn {}, \
             ends at an intersection {:.3}, multi-rotation turns {:.3}, with turn_around {:.3}",
            self.routes,
            self.panoramas,
            self.turns,
            self.intersections,
            TURN_HISTOGRAM_BINS - 1,
            hist.join(", "),
            self.first_turn_intersection,
            self.steps_after_last_turn,
            self.ends_at_intersection,
            self.multi_rotation_turns,
            self.with_turn_around
        )
    }
}
