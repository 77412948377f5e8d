//! The navigation environment, with no GPU code: the Touchdown street graph, VELMA-layout
//! datasets, the navigator and episode rules of the reference implementation, the gold
//! teacher, metrics (TC, SPD, KPA, nDTW, SED), NavAgent's topology map, the agent trait and
//! the batched episode scheduler, plus writers, a path plot, the HTML run report and
//! synthetic training episodes on the seen-area graph.
pub mod action;
pub mod agent;
pub mod dataset;
pub mod episode;
pub mod error;
pub mod glyphs;
pub mod graph;
pub mod merge;
pub mod metrics;
pub mod navigator;
pub mod output;
pub mod plot;
pub mod predictions;
pub mod progress;
pub mod report;
pub mod sample;
pub mod scheduler;
pub mod shard;
pub mod synthetic;
pub mod teacher;
pub mod topology_map;

pub use action::Action;
pub use agent::{Agent, DecisionRecord, GoldAgent, RandomAgent, StepRequest};
pub use dataset::{Dataset, DatasetName, Instance, Scenario};
pub use episode::{replay, Episode, MAX_STEPS};
pub use error::{NavError, NavResult};
pub use graph::{PanoIdx, StreetGraph};
pub use metrics::{evaluate_path, AggregateMetrics, InstanceMetrics};
pub use navigator::{Navigator, State};
pub use scheduler::{run_episodes, run_selected, EpisodeResult, RunSummary, SchedulerConfig};
pub use teacher::gold_action;
pub use topology_map::TopologyMap;
