//! The `terrain-ao` binary: parse, run, report. Everything else lives in the library and
//! [`cli`].

use std::process::ExitCode;

mod cli;

fn main() -> ExitCode {
    let args = match cli::parse() {
        Ok(args) => args,
        // clap's own messages (usage errors, --help, --version) print whole, in clap's format
        // and with its exit code (2 for usage errors, 0 for help), as every clap tool does.
        Err(e) => {
            let _ = e.print();
            return ExitCode::from(u8::try_from(e.exit_code()).unwrap_or(2));
        }
    };
    match cli::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line: the error and its causes, outermost first.
            eprintln!("terrain-ao: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
