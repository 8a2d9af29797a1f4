//! Command-line interface: parse ([`args`]), check into library types before any I/O
//! ([`config`]), run, and show progress ([`progress`]).

mod args;
mod config;
mod progress;

use anyhow::{Context, Result};
use clap::Parser;

use terrain_ao::engine::{self, render_ao};

pub use args::Cli;
use args::{AssembleArgs, Command};
use config::Config;

/// Parses the command line (clap's errors are returned whole, for the caller to print).
pub fn parse() -> std::result::Result<Cli, clap::Error> {
    Cli::try_parse()
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    // GDAL's failures are carried in our errors; its warnings and debug messages go to stderr.
    terrain_ao::io::capture_gdal_errors();
    for pair in cli.config.chunks(2) {
        if let [key, value] = pair {
            terrain_ao::io::set_gdal_config(key, value)?;
        }
    }
    match cli.command {
        Command::Ao(args) => run_product(args.into_config()?),
        Command::Hillshade(args) => run_product(args.into_config()?),
        Command::Render(args) => run_product(args.into_config()?),
        Command::Assemble(args) => run_assemble(args),
        Command::Completions { shell } => {
            let mut cmd = <Cli as clap::CommandFactory>::command();
            clap_complete::generate(shell, &mut cmd, "terrain-ao", &mut std::io::stdout());
            Ok(())
        }
        Command::Man { dir } => {
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            let cmd = <Cli as clap::CommandFactory>::command();
            clap_mangen::generate_to(cmd, &dir)
                .with_context(|| format!("writing the man pages into {}", dir.display()))?;
            Ok(())
        }
    }
}

fn run_assemble(args: AssembleArgs) -> Result<()> {
    if args.memory < 64 {
        anyhow::bail!(
            "invalid parameter --memory: {} MiB; it must be at least 64",
            args.memory
        );
    }
    let budget = engine::memory_budget_bytes(args.memory)?;
    terrain_ao::io::set_gdal_cache_bytes(engine::gdal_cache_bytes(budget));
    let progress = progress::on_stderr(args.quiet);
    let progress = &*progress;
    let t = std::time::Instant::now();
    let report = terrain_ao::assemble::assemble(&args.dir, &args.out, args.memory, progress)
        .with_context(|| {
            format!(
                "assembling {} -> {}",
                args.dir.display(),
                args.out.display()
            )
        })?;
    if !args.quiet {
        eprintln!(
            "wrote {} ({} x {} cells) from {} shards, {} blocks, in {:.2} s: {} of {} tiles \
             copied from {} shard tile packs, {} made",
            args.out.display(),
            report.width,
            report.height,
            report.shards,
            report.blocks,
            t.elapsed().as_secs_f64(),
            report.tiles.copied,
            report.tiles.total,
            report.tiles.packs,
            report.tiles.total - report.tiles.copied,
        );
    }
    Ok(())
}

fn run_product(cfg: Config) -> Result<()> {
    let job = &cfg.job;
    let progress = progress::on_stderr(cfg.quiet);
    let progress = &*progress;
    let report = render_ao(job, progress).with_context(|| {
        format!(
            "rendering {} -> {}",
            job.input.display(),
            job.output.display()
        )
    })?;
    if !cfg.quiet {
        let secs = report.kernel_time.as_secs_f64().max(1e-9);
        let what = match job.shard {
            Some(sh) => format!(
                "shard {}/{} into {}",
                sh.index,
                sh.count,
                job.output.display()
            ),
            None => job.output.display().to_string(),
        };
        let rate = if report.samples > 0 {
            format!(" ({:.2} G samples/s)", report.samples as f64 / secs / 1e9)
        } else {
            String::new()
        };
        let kernel_cpu = match report.kernel_cpu {
            Some(c) => format!(
                ", {:.2} CPU-s on {} threads",
                c.as_secs_f64(),
                report.threads
            ),
            None => String::new(),
        };
        let threads = match (report.reader_cpu, report.writer_cpu, report.encode_cpu) {
            (Some(r), Some(w), Some(e)) => format!(
                "; reader {:.2} CPU-s, encoding {:.2} CPU-s, writer {:.2} CPU-s",
                r.as_secs_f64(),
                e.as_secs_f64(),
                w.as_secs_f64()
            ),
            _ => String::new(),
        };
        let cog = match report.cog_writer {
            Some(terrain_ao::io::cog::FinishedBy::Gdal) => {
                "; COG by GDAL's driver (its rows or codec states would not fit in --memory)"
            }
            _ => "",
        };
        eprintln!(
            "wrote {} ({} x {} cells, {} blocks: {} computed, {} all-nodata, {} resumed) in {:.2} s; kernel {:.2} s busy{kernel_cpu}{rate}{threads}{cog}",
            what,
            report.width,
            report.height,
            report.blocks,
            report.computed,
            report.empty,
            report.resumed,
            report.total_time.as_secs_f64(),
            secs,
        );
    }
    Ok(())
}
