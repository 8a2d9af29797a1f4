//! Command-line interface: clap definitions, validation into library types before any I/O,
//! and the progress bar (the only place that draws anything).

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use terrain_ao::compose::recipe::{OutputMode, Recipe};
use terrain_ao::engine::{self as pipeline, render_ao, Preview, Region, RenderJob, ResumeMode};
use terrain_ao::engine::{NoProgress, Progress};
use terrain_ao::grid::Window;
use terrain_ao::io::sink::{Compression, OutputType, StagingCodec};
use terrain_ao::kernel::shade::{GradientAlg, HillshadeParams, ShadeMode};
use terrain_ao::kernel::{AoParams, Falloff, Quality};
use terrain_ao::plan::Shard;
use terrain_ao::products::Product;

/// Cartographic ambient occlusion for digital elevation models.
#[derive(Debug, Parser)]
#[command(
    name = "terrain-ao",
    version,
    about,
    propagate_version = true,
    arg_required_else_help = true
)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
    /// Set a GDAL configuration option, as every GDAL tool's `--config` (e.g. `--config
    /// GDAL_NUM_THREADS 2`); may be given several times.
    #[arg(
        long = "config",
        num_args = 2,
        value_names = ["KEY", "VALUE"],
        action = clap::ArgAction::Append,
        global = true,
        help_heading = "GDAL"
    )]
    config: Vec<String>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Render horizon-based ambient occlusion of a DEM into a Cloud-Optimized GeoTIFF.
    Ao(Box<AoArgs>),
    /// Render Lambertian shaded relief (gdaldem's conventions) into a COG.
    Hillshade(Box<HillshadeArgs>),
    /// Render a finished relief image from a recipe (layers, blend modes, curves, masks).
    Render(Box<RenderArgs>),
    /// Assemble the parts of a sharded render (`ao --shard`) into one COG.
    Assemble(AssembleArgs),
    /// Print a shell completion script (e.g. `terrain-ao completions bash >
    /// /etc/bash_completion.d/terrain-ao`).
    Completions {
        /// The shell.
        shell: clap_complete::Shell,
    },
    /// Write the man pages (terrain-ao.1 and one per command) into DIR (scripts/man.sh).
    #[command(hide = true)]
    Man {
        /// Directory to write the pages into (created if missing).
        dir: PathBuf,
    },
}

#[derive(Debug, clap::Args)]
struct AssembleArgs {
    /// The directory the shards wrote into.
    dir: PathBuf,
    /// Output GeoTIFF (COG layout).
    out: PathBuf,
    /// Memory budget in MiB (GDAL's cache gets a quarter of it).
    #[arg(
        long,
        default_value_t = 1024,
        value_name = "MIB",
        allow_negative_numbers = true
    )]
    memory: usize,
    /// No progress bar or summary.
    #[arg(long, short)]
    quiet: bool,
}

#[derive(Debug, clap::Args)]
struct AoArgs {
    /// Input DEM (any GDAL-readable raster).
    dem: PathBuf,
    /// Output GeoTIFF (COG layout).
    out: PathBuf,
    /// Scan radius in cells (of the cell height at the raster's middle row).
    #[arg(
        long,
        default_value_t = 30.0,
        value_name = "CELLS",
        allow_hyphen_values = true
    )]
    radius: f64,
    /// Number of rays.
    #[arg(
        long,
        default_value_t = 20,
        value_name = "N",
        allow_negative_numbers = true
    )]
    rays: usize,
    /// Aperture of the fan of rays in degrees; 360 = all around.
    #[arg(
        long,
        default_value_t = 360.0,
        value_name = "DEG",
        allow_hyphen_values = true
    )]
    aperture: f64,
    /// Direction the light comes from (0 = north, clockwise); oriented rays point away from it.
    #[arg(
        long,
        default_value_t = 315.0,
        value_name = "DEG",
        allow_hyphen_values = true
    )]
    azimuth: f64,
    /// Distance between samples along a ray, in cells.
    #[arg(
        long,
        default_value_t = 1.0,
        value_name = "CELLS",
        allow_hyphen_values = true
    )]
    step: f64,
    /// Flat-area reduction strength a (1 = off; 2-5 brighten valley floors).
    #[arg(
        long,
        default_value_t = 1.0,
        value_name = "A",
        allow_hyphen_values = true
    )]
    flat: f64,
    /// Gradient threshold Gmax (rise/run) of the flat-area reduction [default: arctan(2a)].
    #[arg(long, value_name = "G", allow_hyphen_values = true)]
    flat_gradient: Option<f64>,
    /// Distance threshold Dmax of the flat-area reduction, in cells [default: radius/2].
    #[arg(long, value_name = "CELLS", allow_hyphen_values = true)]
    flat_distance: Option<f64>,
    /// Distance falloff of the occlusion.
    #[arg(long, value_enum, default_value_t = FalloffArg::Quadratic)]
    falloff: FalloffArg,
    /// Speed against accuracy: `exact` is the contract; the others use the fast paths whose
    /// measured error is published in the README.
    #[arg(long, value_enum, default_value_t = QualityArg::Exact)]
    quality: QualityArg,
    /// Amount of terrain detail, 1 = all (default); lower values pre-smooth the DEM with a
    /// Gaussian of sigma = (1 - details) x radius / 10 cells, generalising the image.
    #[arg(
        long,
        default_value_t = 1.0,
        value_name = "D",
        allow_hyphen_values = true
    )]
    details: f64,
    /// Anti-aliasing: rays start from N x N points inside each cell and A is their mean
    /// (smooths jagged transitions at steep breaks; costs N^2). 1 = off.
    #[arg(
        long,
        default_value_t = 1,
        value_name = "N",
        allow_negative_numbers = true
    )]
    antialias: usize,
    #[command(flatten)]
    engine: EngineArgs,
}

/// Flags of the block engine, shared by every product command.
#[derive(Debug, clap::Args)]
struct EngineArgs {
    /// Vertical exaggeration applied to elevations (after conversion to metres).
    #[arg(
        long,
        default_value_t = 1.0,
        value_name = "Z",
        allow_hyphen_values = true
    )]
    zfactor: f64,
    /// GDAL open option of the input DEM (NAME=VALUE, as `gdalinfo -oo`); may be given
    /// several times.
    #[arg(long = "oo", value_name = "NAME=VALUE", help_heading = "GDAL")]
    open_options: Vec<String>,
    /// Band of the input to use (1-based).
    #[arg(
        long,
        default_value_t = 1,
        value_name = "N",
        allow_negative_numbers = true
    )]
    band: usize,
    /// Output sample type.
    #[arg(long, value_enum, default_value_t = OutputTypeArg::U8, help_heading = "Output")]
    output_type: OutputTypeArg,
    /// Compression of the output tiles.
    #[arg(long, value_enum, default_value_t = CompressArg::Deflate, help_heading = "Output")]
    compress: CompressArg,
    /// Worker threads [default: all cores].
    #[arg(
        long,
        value_name = "N",
        allow_negative_numbers = true,
        help_heading = "Engine"
    )]
    threads: Option<usize>,
    /// Block side in cells for the streaming engine.
    #[arg(
        long,
        default_value_t = 1024,
        value_name = "CELLS",
        allow_negative_numbers = true,
        help_heading = "Engine"
    )]
    block: usize,
    /// Memory budget in MiB (blocks in flight, queues and GDAL's cache).
    #[arg(
        long,
        default_value_t = 1024,
        value_name = "MIB",
        allow_negative_numbers = true,
        help_heading = "Engine"
    )]
    memory: usize,
    /// Resume an interrupted render; fail if it cannot be resumed (same command without
    /// --resume resumes when it can and starts over otherwise).
    #[arg(long, help_heading = "Engine")]
    resume: bool,
    /// Render only this rectangle, in map units of the DEM's CRS.
    #[arg(
        long,
        num_args = 4,
        value_names = ["XMIN", "YMIN", "XMAX", "YMAX"],
        allow_hyphen_values = true,
        conflicts_with = "window",
        help_heading = "Output"
    )]
    extent: Option<Vec<f64>>,
    /// Render only this window, in cells of the DEM.
    #[arg(
        long,
        num_args = 4,
        value_names = ["COL", "ROW", "WIDTH", "HEIGHT"],
        help_heading = "Output"
    )]
    window: Option<Vec<usize>>,
    /// Render only shard I of N (0-based) of the block plan into OUT, then a directory shared
    /// by all shards; `auto` takes I and N from SLURM_ARRAY_TASK_ID/_COUNT/_MIN, or
    /// JOB_COMPLETION_INDEX or AWS_BATCH_JOB_ARRAY_INDEX with --shard-count.
    #[arg(
        long,
        value_name = "I/N|auto",
        allow_hyphen_values = true,
        help_heading = "Engine"
    )]
    shard: Option<String>,
    /// Number of shards for `--shard auto` with Kubernetes Indexed Jobs or AWS Batch arrays.
    #[arg(long, value_name = "N", help_heading = "Engine")]
    shard_count: Option<usize>,
    /// Storage of the partial output while rendering: `auto` leaves it uncompressed when that
    /// fits in a quarter of the free disk space (saves the CPU the kernel would lose to
    /// compressing it), `zstd` always compresses it (small disks, slow shared file systems),
    /// `none` never does.
    #[arg(
        long,
        value_enum,
        default_value_t = StagingArg::Auto,
        value_name = "CODEC",
        help_heading = "Engine"
    )]
    staging: StagingArg,
    /// Seconds between durable commits of the partial output (resume granularity).
    #[arg(
        long,
        default_value_t = 5.0,
        value_name = "SECONDS",
        allow_hyphen_values = true,
        hide = true,
        help_heading = "Engine"
    )]
    checkpoint_secs: f64,
    /// No progress bar or summary.
    #[arg(long, short)]
    quiet: bool,
}

#[derive(Debug, clap::Args)]
struct HillshadeArgs {
    /// Input DEM (any GDAL-readable raster).
    dem: PathBuf,
    /// Output GeoTIFF (COG layout); u8 holds gdaldem's grey levels 1..255.
    out: PathBuf,
    /// Direction the light comes from (0 = north, clockwise), as gdaldem -az.
    #[arg(
        long,
        default_value_t = 315.0,
        value_name = "DEG",
        allow_hyphen_values = true
    )]
    azimuth: f64,
    /// Height of the light above the horizon, as gdaldem -alt.
    #[arg(
        long,
        default_value_t = 45.0,
        value_name = "DEG",
        allow_hyphen_values = true
    )]
    altitude: f64,
    /// Gradient algorithm, as gdaldem -alg.
    #[arg(long, value_enum, default_value_t = AlgArg::Horn)]
    alg: AlgArg,
    /// GDAL's multidirectional shading (four lights around the azimuth).
    #[arg(long, conflicts_with = "combined")]
    multidirectional: bool,
    /// GDAL's combined shading (slope-weighted).
    #[arg(long)]
    combined: bool,
    #[command(flatten)]
    engine: EngineArgs,
}

#[derive(Debug, clap::Args)]
struct RenderArgs {
    /// The recipe (TOML): layers, blend modes, opacities, curves, masks, output.
    recipe: PathBuf,
    /// Input DEM (any GDAL-readable raster).
    dem: PathBuf,
    /// Output GeoTIFF (COG layout): 8-bit grey or RGB as the recipe says.
    out: PathBuf,
    /// Also write a downsampled PNG for a quick look.
    #[arg(long, value_name = "PNG")]
    preview: Option<PathBuf>,
    /// Longer side of the preview, in pixels.
    #[arg(long, default_value_t = 1600, value_name = "PIXELS")]
    preview_size: usize,
    #[command(flatten)]
    engine: EngineArgs,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum AlgArg {
    Horn,
    Zevenbergen,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum OutputTypeArg {
    U8,
    U16,
    F32,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum FalloffArg {
    Quadratic,
    None,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum QualityArg {
    Exact,
    High,
    Balanced,
    Fast,
    Draft,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum CompressArg {
    Deflate,
    Zstd,
    None,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum StagingArg {
    Auto,
    Zstd,
    None,
}

/// The validated configuration of one product run.
struct Config {
    job: RenderJob,
    quiet: bool,
}

impl EngineArgs {
    /// Second stage for the engine flags: library types, checked before any I/O.
    fn into_job(self, dem: PathBuf, out: PathBuf, product: Product) -> Result<Config> {
        terrain_ao::kernel::validate_zfactor(self.zfactor)?;
        terrain_ao::io::source::validate_open_options(&self.open_options)?;
        if self.band < 1 {
            anyhow::bail!("invalid parameter --band: bands are numbered from 1");
        }
        pipeline::check_threads(self.threads)?;
        if self.block < 16 || self.block > 65536 {
            anyhow::bail!(
                "invalid parameter --block: {}; it must be between 16 and 65536 cells",
                self.block
            );
        }
        // The lower bound depends on the blocks: the plan names it once the DEM is open.
        pipeline::memory_budget_bytes(self.memory)?;
        let checkpoint = pipeline::checkpoint_from_secs(self.checkpoint_secs)?;
        let region = match (&self.extent, &self.window) {
            (Some(e), _) => Region::Extent {
                xmin: e[0],
                ymin: e[1],
                xmax: e[2],
                ymax: e[3],
            },
            (None, Some(w)) => Region::Window(Window::new(w[0], w[1], w[2], w[3])),
            (None, None) => Region::Whole,
        };
        region.validate()?;
        let shard = match self.shard.as_deref() {
            None => None,
            Some("auto") => Some(shard_from_env(self.shard_count)?),
            Some(text) => {
                let (i, n) = text
                    .split_once('/')
                    .and_then(|(i, n)| Some((i.trim().parse().ok()?, n.trim().parse().ok()?)))
                    .ok_or_else(|| {
                        anyhow::anyhow!(
                            "invalid parameter --shard: {text:?}; expected I/N (e.g. 0/4) or auto"
                        )
                    })?;
                Some(Shard::new(i, n)?)
            }
        };
        Ok(Config {
            job: RenderJob {
                input: dem,
                output: out,
                band: self.band,
                open_options: self.open_options,
                zfactor: self.zfactor,
                product,
                output_type: match self.output_type {
                    OutputTypeArg::U8 => OutputType::U8,
                    OutputTypeArg::U16 => OutputType::U16,
                    OutputTypeArg::F32 => OutputType::F32,
                },
                compression: match self.compress {
                    CompressArg::Deflate => Compression::Deflate,
                    CompressArg::Zstd => Compression::Zstd,
                    CompressArg::None => Compression::None,
                },
                staging: match self.staging {
                    StagingArg::Auto => StagingCodec::Auto,
                    StagingArg::Zstd => StagingCodec::Zstd,
                    StagingArg::None => StagingCodec::None,
                },
                threads: self.threads,
                block_size: self.block,
                memory_mib: self.memory,
                region,
                resume: if self.resume {
                    ResumeMode::Required
                } else {
                    ResumeMode::Auto
                },
                checkpoint,
                shard,
                preview: None,
            },
            quiet: self.quiet,
        })
    }
}

impl AoArgs {
    /// Second stage: clap's values become library types, checked before any I/O.
    fn into_config(self) -> Result<Config> {
        let params = AoParams {
            radius_cells: self.radius,
            rays: self.rays,
            aperture_deg: self.aperture,
            azimuth_deg: self.azimuth,
            step_cells: self.step,
            flat: self.flat,
            flat_gradient: self.flat_gradient,
            flat_distance_cells: self.flat_distance,
            falloff: match self.falloff {
                FalloffArg::Quadratic => Falloff::Quadratic,
                FalloffArg::None => Falloff::None,
            },
        };
        params.validate()?;
        if !(self.details.is_finite() && (0.0..=1.0).contains(&self.details)) {
            anyhow::bail!(
                "invalid parameter --details: {}; it must be in [0, 1] (1 = all detail)",
                self.details
            );
        }
        let mut fast = match self.quality {
            QualityArg::Exact => Quality::Exact,
            QualityArg::High => Quality::High,
            QualityArg::Balanced => Quality::Balanced,
            QualityArg::Fast => Quality::Fast,
            QualityArg::Draft => Quality::Draft,
        }
        .options();
        fast.smoothing_cells = (1.0 - self.details) * self.radius / 10.0;
        fast.interleave = fast.interleave.min(self.rays);
        if !(1..=8).contains(&self.antialias) {
            anyhow::bail!(
                "invalid parameter --antialias: {}; it must be between 1 and 8",
                self.antialias
            );
        }
        fast.antialias = self.antialias;
        self.engine
            .into_job(self.dem, self.out, Product::Ao { params, fast })
    }
}

impl RenderArgs {
    /// Second stage for `render`: the recipe is read and checked before any raster I/O.
    fn into_config(self) -> Result<(Config, Option<(PathBuf, usize)>)> {
        let recipe = Recipe::load(&self.recipe).map_err(terrain_ao::Error::from)?;
        if self.preview_size < 16 || self.preview_size > 65536 {
            anyhow::bail!(
                "invalid parameter --preview-size: {}; it must be between 16 and 65536",
                self.preview_size
            );
        }
        let mode = recipe.output.mode;
        let mut cfg =
            self.engine
                .into_job(self.dem, self.out, Product::Recipe(Box::new(recipe)))?;
        if let OutputMode::Rgb { light, shadow } = mode {
            if cfg.job.output_type != OutputType::U8 {
                anyhow::bail!("invalid parameter --output-type: an RGB recipe writes 8-bit colour");
            }
            cfg.job.output_type = OutputType::Rgb { light, shadow };
        }
        if self.preview.is_some() && cfg.job.output_type == OutputType::F32 {
            anyhow::bail!("invalid parameter --preview: previews need an 8-bit output");
        }
        let preview = self.preview.map(|p| (p, self.preview_size));
        Ok((cfg, preview))
    }
}

impl HillshadeArgs {
    /// Second stage for `hillshade`.
    fn into_config(self) -> Result<Config> {
        let params = HillshadeParams {
            azimuth_deg: self.azimuth,
            altitude_deg: self.altitude,
            alg: match self.alg {
                AlgArg::Horn => GradientAlg::Horn,
                AlgArg::Zevenbergen => GradientAlg::ZevenbergenThorne,
            },
            mode: if self.multidirectional {
                ShadeMode::Multidirectional
            } else if self.combined {
                ShadeMode::Combined
            } else {
                ShadeMode::Single
            },
            ..HillshadeParams::default()
        };
        params.validate()?;
        self.engine
            .into_job(self.dem, self.out, Product::Hillshade(params))
    }
}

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
        Command::Render(args) => {
            let (mut cfg, preview) = args.into_config()?;
            if cfg.job.shard.is_none() {
                // Checked with the render's files before the render starts, written under
                // its lock once the COG is in place.
                cfg.job.preview = preview.map(|(path, max_size)| Preview { path, max_size });
            }
            run_product(cfg)
        }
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

/// Shard index and count from the environment of a cluster array job.
fn shard_from_env(count_flag: Option<usize>) -> Result<Shard> {
    let var = |k: &str| -> Result<Option<usize>> {
        match std::env::var(k) {
            Ok(v) => v
                .trim()
                .parse()
                .map(Some)
                .map_err(|_| anyhow::anyhow!("--shard auto: {k}={v:?} is not a number")),
            Err(_) => Ok(None),
        }
    };
    let need_count = |source: &str| {
        count_flag
            .ok_or_else(|| anyhow::anyhow!("--shard auto with {source} needs --shard-count N"))
    };
    if let Some(id) = var("SLURM_ARRAY_TASK_ID")? {
        let min = var("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
        let count = match var("SLURM_ARRAY_TASK_COUNT")? {
            Some(c) => c,
            None => need_count("SLURM_ARRAY_TASK_ID")?,
        };
        let index = id.checked_sub(min).ok_or_else(|| {
            anyhow::anyhow!(
                "--shard auto: SLURM_ARRAY_TASK_ID {id} is below SLURM_ARRAY_TASK_MIN {min}"
            )
        })?;
        return Ok(Shard::new(index, count)?);
    }
    if let Some(i) = var("JOB_COMPLETION_INDEX")? {
        return Ok(Shard::new(i, need_count("JOB_COMPLETION_INDEX")?)?);
    }
    if let Some(i) = var("AWS_BATCH_JOB_ARRAY_INDEX")? {
        return Ok(Shard::new(i, need_count("AWS_BATCH_JOB_ARRAY_INDEX")?)?);
    }
    anyhow::bail!(
        "--shard auto: none of SLURM_ARRAY_TASK_ID, JOB_COMPLETION_INDEX, AWS_BATCH_JOB_ARRAY_INDEX is set"
    )
}

fn run_assemble(args: AssembleArgs) -> Result<()> {
    if args.memory < 64 {
        anyhow::bail!(
            "invalid parameter --memory: {} MiB; it must be at least 64",
            args.memory
        );
    }
    let budget = pipeline::memory_budget_bytes(args.memory)?;
    terrain_ao::io::set_gdal_cache_bytes(pipeline::gdal_cache_bytes(budget));
    let bar;
    let log;
    let progress: &dyn Progress = if args.quiet {
        &NoProgress
    } else if std::io::stderr().is_terminal() {
        bar = BarProgress::new();
        &bar
    } else {
        log = LogProgress::default();
        &log
    };
    let t = std::time::Instant::now();
    let report =
        terrain_ao::assemble::assemble(&args.dir, &args.out, progress).with_context(|| {
            format!(
                "assembling {} -> {}",
                args.dir.display(),
                args.out.display()
            )
        })?;
    if !args.quiet {
        eprintln!(
            "wrote {} ({} x {} cells) from {} shards, {} blocks, in {:.2} s",
            args.out.display(),
            report.width,
            report.height,
            report.shards,
            report.blocks,
            t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

fn run_product(cfg: Config) -> Result<()> {
    let job = &cfg.job;
    let bar;
    let log;
    let progress: &dyn Progress = if cfg.quiet {
        &NoProgress
    } else if std::io::stderr().is_terminal() {
        bar = BarProgress::new();
        &bar
    } else {
        log = LogProgress::default();
        &log
    };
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
        eprintln!(
            "wrote {} ({} x {} cells, {} blocks: {} computed, {} all-nodata, {} resumed) in {:.2} s; kernel {:.2} s busy{kernel_cpu}{rate}{threads}",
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

/// Shared bookkeeping of the two progress displays.
#[derive(Default)]
struct Counters {
    phase: &'static str,
    unit: &'static str,
    total: u64,
    done: u64,
    cells: u64,
    started: Option<std::time::Instant>,
}

impl Counters {
    fn line(&self) -> String {
        let secs = self.started.map_or(0.0, |t| t.elapsed().as_secs_f64());
        let rate = if secs > 0.0 {
            self.cells as f64 / secs / 1e6
        } else {
            0.0
        };
        let eta = if self.done > 0 && self.total > self.done {
            format!(
                ", eta {:.0} s",
                secs * (self.total - self.done) as f64 / self.done as f64
            )
        } else {
            String::new()
        };
        if self.cells > 0 {
            format!(
                "{}: {}/{} {} ({:.1} Mcells/s{eta})",
                self.phase, self.done, self.total, self.unit, rate
            )
        } else {
            format!(
                "{}: {}/{} {}{eta}",
                self.phase, self.done, self.total, self.unit
            )
        }
    }
}

/// An indicatif bar on stderr (when it is a terminal), one phase at a time.
struct BarProgress {
    bar: ProgressBar,
    counters: std::sync::Mutex<Counters>,
}

impl BarProgress {
    fn new() -> Self {
        let bar = ProgressBar::with_draw_target(None, ProgressDrawTarget::stderr());
        bar.enable_steady_tick(Duration::from_millis(250));
        Self {
            bar,
            counters: Default::default(),
        }
    }
}

impl Progress for BarProgress {
    fn start(&self, phase: &'static str, total: u64, unit: &'static str) {
        self.bar.reset();
        self.bar.set_length(total);
        self.bar.set_position(0);
        let style =
            ProgressStyle::with_template("{prefix:>18} [{bar:36}] {pos}/{len} {msg} (eta {eta})")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> ");
        self.bar.set_style(style);
        self.bar.set_prefix(phase);
        self.bar.set_message(unit);
        if let Ok(mut c) = self.counters.lock() {
            *c = Counters {
                phase,
                unit,
                total,
                started: Some(std::time::Instant::now()),
                ..Default::default()
            };
        }
    }
    fn advance(&self, n: u64, cells: u64) {
        self.bar.inc(n);
        if let Ok(mut c) = self.counters.lock() {
            c.done += n;
            c.cells += cells;
            if c.cells > 0 {
                let secs = c
                    .started
                    .map_or(1.0, |t| t.elapsed().as_secs_f64().max(1e-3));
                self.bar.set_message(format!(
                    "{}, {:.1} Mcells/s",
                    c.unit,
                    c.cells as f64 / secs / 1e6
                ));
            }
        }
    }
    fn finish(&self) {
        self.bar.finish_and_clear();
    }
    fn note(&self, message: &str) {
        self.bar.println(message);
    }
}

/// When stderr is not a terminal: one short line every 10 seconds, and the notes.
#[derive(Default)]
struct LogProgress {
    counters: std::sync::Mutex<Counters>,
    last: std::sync::Mutex<Option<std::time::Instant>>,
}

impl Progress for LogProgress {
    fn start(&self, phase: &'static str, total: u64, unit: &'static str) {
        if let Ok(mut c) = self.counters.lock() {
            *c = Counters {
                phase,
                unit,
                total,
                started: Some(std::time::Instant::now()),
                ..Default::default()
            };
        }
        if let Ok(mut l) = self.last.lock() {
            *l = Some(std::time::Instant::now());
        }
    }
    fn advance(&self, n: u64, cells: u64) {
        let Ok(mut c) = self.counters.lock() else {
            return;
        };
        c.done += n;
        c.cells += cells;
        let Ok(mut last) = self.last.lock() else {
            return;
        };
        if last.is_some_and(|t| t.elapsed() >= Duration::from_secs(10)) {
            eprintln!("{}", c.line());
            *last = Some(std::time::Instant::now());
        }
    }
    fn note(&self, message: &str) {
        eprintln!("{message}");
    }
}
