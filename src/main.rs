//! The `terrain-ao` binary: parse, run, report. Everything else lives in the library and
//! [`cli`].

use std::process::ExitCode;

mod cli;

fn main() -> ExitCode {
    match cli::run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line: the error and its causes, outermost first.
            eprintln!("terrain-ao: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
