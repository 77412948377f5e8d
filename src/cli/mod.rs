//! One file per subcommand: argument parsing and printing only.
pub mod bench;
pub mod classify;
pub mod embed;
pub mod eval;
pub mod generate;
pub mod info;
pub mod landmarks;
pub mod merge;
pub mod navagent;
pub mod recognize;
pub mod run;
pub mod train;
