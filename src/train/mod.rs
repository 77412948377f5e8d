//! Training, beside `agent`: which instances may be trained on (no leakage into the unseen
//! evaluation), the trainable adapters and their PEFT format, checkpoints, and the loop (AdamW on
//! the device). The forward/backward passes are the model layer's (`model::llama::training`);
//! the teacher-forced sequences are the agent's prompt (`agent::teacher_forcing`).
pub mod adapter;
pub mod checkpoint;
pub mod data;
pub mod loss_plot;
pub mod trainer;

pub use adapter::{init_lora, parse_targets, save_peft, AdapterSpec};
pub use data::{leak_free_instances, TrainingSet};
pub use trainer::{Example, StepLog, TrainOptions, Trainer};
