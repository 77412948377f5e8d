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
pub mod report;
pub mod run;
pub mod synth;
pub mod train;
pub mod train_examples;

/// The error and its causes on one line, `a: b: c`, like anyhow's `{:#}`, but a cause whose
/// text its parent already ends with (an error that prints its source, such as an OS error
/// inside "cannot read FILE: ...") is not repeated.
pub fn error_text(err: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in err.chain() {
        let text = cause.to_string();
        if !out.is_empty() && out.ends_with(&text) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&text);
    }
    out
}
