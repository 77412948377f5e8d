//! Training, beside `agent`: which instances may be trained on (no leakage into the unseen
//! evaluation), the trainable adapters and their PEFT format, checkpoints, and the loop (AdamW on
//! the device). The forward/backward passes are the model layer's (`model::llama::training`);
//! the teacher-forced sequences are the agent's prompt (`agent::teacher_forcing`), or for the
//! landmark extractor's adapter, its trained prompt (`landmark_data`).
pub mod adapter;
pub mod checkpoint;
pub mod data;
pub mod landmark_data;
pub mod loss_plot;
pub mod map_training;
pub mod trainer;
pub mod weighting;

pub use adapter::{init_lora, parse_targets, save_peft, AdapterSpec};
pub use data::{leak_free_instances, TrainingSet};
pub use landmark_data::{landmark_training_set, unseen_instructions, LandmarkTrainingSet};
pub use map_training::{gold_step_maps, MapOptions, StepMap};
pub use trainer::{Example, StepLog, TrainOptions, Trainer};
pub use weighting::{action_weights, ActionWeighting};
