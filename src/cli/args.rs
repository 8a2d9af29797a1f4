//! The clap definitions of the command line: commands, flags, their help and defaults.

use std::path::PathBuf;

use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::{Parser, Subcommand};

use terrain_ao::engine::RenderJob;
use terrain_ao::io::sink::{
    CogOptions, Compression, OutputType, Overviews, Resampling, StagingCodec,
};
use terrain_ao::kernel::shade::{GradientAlg, HillshadeParams};
use terrain_ao::kernel::{AoParams, Falloff, FastOptions, Quality, DEFAULT_DETAILS};

/// The value parser of a library enum: clap lists and checks `names` (the library's list),
/// then the library's `FromStr` maps the name.
fn named<T>(names: &'static [&'static str]) -> impl TypedValueParser<Value = T>
where
    T: std::str::FromStr<Err = terrain_ao::Error> + Clone + Send + Sync + 'static,
{
    PossibleValuesParser::new(names).try_map(|name| name.parse::<T>())
}

/// [`named`] for flags whose values are taken in any case (`--compress ZSTD`): the arg sets
/// `ignore_case`, and the name is lowercased before the library maps it.
fn named_any_case<T>(names: &'static [&'static str]) -> impl TypedValueParser<Value = T>
where
    T: std::str::FromStr<Err = terrain_ao::Error> + Clone + Send + Sync + 'static,
{
    PossibleValuesParser::new(names).try_map(|name| name.to_ascii_lowercase().parse::<T>())
}

/// The library's defaults of the COG's creation options.
fn cog_defaults() -> CogOptions {
    CogOptions::default()
}

/// The library's defaults of the engine flags.
fn job_defaults() -> RenderJob {
    RenderJob::new("", "")
}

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
    pub(crate) command: Command,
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
    pub(crate) config: Vec<String>,
}

#[derive(Debug, Subcommand)]
pub(crate) enum Command {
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
pub(crate) struct AssembleArgs {
    /// The directory the shards wrote into.
    pub(crate) dir: PathBuf,
    /// Output GeoTIFF (COG layout).
    pub(crate) out: PathBuf,
    /// Memory budget in MiB (GDAL's cache gets a quarter of it, the tiles made from the
    /// parts the rest: as many threads make them as their blocks and codec states fit).
    #[arg(
        long,
        default_value_t = job_defaults().memory_mib,
        value_name = "MIB",
        allow_negative_numbers = true
    )]
    pub(crate) memory: usize,
    /// No progress bar or summary.
    #[arg(long, short)]
    pub(crate) quiet: bool,
}

#[derive(Debug, clap::Args)]
pub(crate) struct AoArgs {
    /// Input DEM (any GDAL-readable raster).
    pub(crate) dem: PathBuf,
    /// Output GeoTIFF (COG layout).
    pub(crate) out: PathBuf,
    /// Scan radius in cells (of the cell height at the raster's middle row).
    #[arg(
        long,
        default_value_t = AoParams::default().radius_cells,
        value_name = "CELLS",
        allow_hyphen_values = true
    )]
    pub(crate) radius: f64,
    /// Number of rays.
    #[arg(
        long,
        default_value_t = AoParams::default().rays,
        value_name = "N",
        allow_negative_numbers = true
    )]
    pub(crate) rays: usize,
    /// Aperture of the fan of rays in degrees; 360 = all around.
    #[arg(
        long,
        default_value_t = AoParams::default().aperture_deg,
        value_name = "DEG",
        allow_hyphen_values = true
    )]
    pub(crate) aperture: f64,
    /// Direction the light comes from (0 = north, clockwise); oriented rays point away from it.
    #[arg(
        long,
        default_value_t = AoParams::default().azimuth_deg,
        value_name = "DEG",
        allow_hyphen_values = true
    )]
    pub(crate) azimuth: f64,
    /// Distance between samples along a ray, in cells.
    #[arg(
        long,
        default_value_t = AoParams::default().step_cells,
        value_name = "CELLS",
        allow_hyphen_values = true
    )]
    pub(crate) step: f64,
    /// Flat-area reduction strength a (1 = off; 2-5 brighten valley floors).
    #[arg(
        long,
        default_value_t = AoParams::default().flat,
        value_name = "A",
        allow_hyphen_values = true
    )]
    pub(crate) flat: f64,
    /// Gradient threshold Gmax (rise/run) of the flat-area reduction [default: arctan(2a)].
    #[arg(long, value_name = "G", allow_hyphen_values = true)]
    pub(crate) flat_gradient: Option<f64>,
    /// Distance threshold Dmax of the flat-area reduction, in cells [default: radius/2].
    #[arg(long, value_name = "CELLS", allow_hyphen_values = true)]
    pub(crate) flat_distance: Option<f64>,
    /// Distance falloff of the occlusion.
    #[arg(
        long,
        value_parser = named::<Falloff>(Falloff::NAMES),
        default_value_t = Falloff::default()
    )]
    pub(crate) falloff: Falloff,
    /// Speed against accuracy: `exact` is the contract; the others use the fast paths whose
    /// measured error is published in docs/performance.md.
    #[arg(
        long,
        value_parser = named::<Quality>(Quality::NAMES),
        default_value_t = Quality::default()
    )]
    pub(crate) quality: Quality,
    /// Amount of terrain detail, 1 = all (default); lower values pre-smooth the DEM with a
    /// Gaussian of sigma = (1 - details) x radius / 10 cells, generalising the image.
    #[arg(
        long,
        default_value_t = DEFAULT_DETAILS,
        value_name = "D",
        allow_hyphen_values = true
    )]
    pub(crate) details: f64,
    /// Anti-aliasing: rays start from N x N points inside each cell and A is their mean
    /// (smooths jagged transitions at steep breaks; costs N^2). 1 = off.
    #[arg(
        long,
        default_value_t = FastOptions::default().antialias,
        value_name = "N",
        allow_negative_numbers = true
    )]
    pub(crate) antialias: usize,
    #[command(flatten)]
    pub(crate) engine: EngineArgs,
}

/// Flags of the block engine, shared by every product command.
#[derive(Debug, clap::Args)]
pub(crate) struct EngineArgs {
    /// Vertical exaggeration applied to elevations (after conversion to metres).
    #[arg(
        long,
        default_value_t = job_defaults().zfactor,
        value_name = "Z",
        allow_hyphen_values = true
    )]
    pub(crate) zfactor: f64,
    /// GDAL open option of the input DEM (NAME=VALUE, as `gdalinfo -oo`); may be given
    /// several times.
    #[arg(long = "oo", value_name = "NAME=VALUE", help_heading = "GDAL")]
    pub(crate) open_options: Vec<String>,
    /// Band of the input to use (1-based).
    #[arg(
        long,
        default_value_t = job_defaults().band,
        value_name = "N",
        allow_negative_numbers = true
    )]
    pub(crate) band: usize,
    /// Output sample type.
    #[arg(
        long,
        value_parser = named::<OutputType>(OutputType::NAMES),
        default_value_t = job_defaults().output_type,
        help_heading = "Output"
    )]
    pub(crate) output_type: OutputType,
    /// Compression of the output tiles (any case).
    #[arg(
        long,
        value_parser = named_any_case::<Compression>(Compression::NAMES),
        ignore_case = true,
        default_value_t = cog_defaults().compression,
        help_heading = "Output"
    )]
    pub(crate) compress: Compression,
    /// Compression level: deflate 1-12, zstd 1-22 (1 = fastest) [default: GDAL's, deflate 6,
    /// zstd 9]; lzw and none have none.
    #[arg(
        long,
        value_name = "N",
        allow_negative_numbers = true,
        help_heading = "Output"
    )]
    pub(crate) level: Option<u32>,
    /// Tile side of the COG in cells: 256, 512 or 1024.
    #[arg(
        long,
        default_value_t = cog_defaults().block_size,
        value_name = "CELLS",
        allow_negative_numbers = true,
        help_heading = "Output"
    )]
    pub(crate) blocksize: usize,
    /// Overviews of the COG: `auto` halves until a level fits in one tile, `none` writes the
    /// full resolution only.
    #[arg(
        long,
        value_parser = named_any_case::<Overviews>(Overviews::NAMES),
        ignore_case = true,
        default_value_t = cog_defaults().overviews,
        help_heading = "Output"
    )]
    pub(crate) overviews: Overviews,
    /// Resampling of the overviews (both skip nodata cells).
    #[arg(
        long,
        value_parser = named_any_case::<Resampling>(Resampling::NAMES),
        ignore_case = true,
        default_value_t = cog_defaults().resampling,
        help_heading = "Output"
    )]
    pub(crate) resampling: Resampling,
    /// Worker threads [default: all cores].
    #[arg(
        long,
        value_name = "N",
        allow_negative_numbers = true,
        help_heading = "Engine"
    )]
    pub(crate) threads: Option<usize>,
    /// Block side in cells for the streaming engine.
    #[arg(
        long,
        default_value_t = job_defaults().block_size,
        value_name = "CELLS",
        allow_negative_numbers = true,
        help_heading = "Engine"
    )]
    pub(crate) block: usize,
    /// Memory budget in MiB (blocks in flight, queues and GDAL's cache).
    #[arg(
        long,
        default_value_t = job_defaults().memory_mib,
        value_name = "MIB",
        allow_negative_numbers = true,
        help_heading = "Engine"
    )]
    pub(crate) memory: usize,
    /// Resume an interrupted render; fail if it cannot be resumed (same command without
    /// --resume resumes when it can and starts over otherwise).
    #[arg(long, help_heading = "Engine")]
    pub(crate) resume: bool,
    /// Render only this rectangle, in map units of the DEM's CRS.
    #[arg(
        long,
        num_args = 4,
        value_names = ["XMIN", "YMIN", "XMAX", "YMAX"],
        allow_hyphen_values = true,
        conflicts_with = "window",
        help_heading = "Output"
    )]
    pub(crate) extent: Option<Vec<f64>>,
    /// Render only this window, in cells of the DEM.
    #[arg(
        long,
        num_args = 4,
        value_names = ["COL", "ROW", "WIDTH", "HEIGHT"],
        help_heading = "Output"
    )]
    pub(crate) window: Option<Vec<usize>>,
    /// Render only shard I of N (0-based) of the block plan into OUT, then a directory shared
    /// by all shards; `auto` takes I and N from SLURM_ARRAY_TASK_ID/_COUNT/_MIN, or
    /// JOB_COMPLETION_INDEX or AWS_BATCH_JOB_ARRAY_INDEX with --shard-count.
    #[arg(
        long,
        value_name = "I/N|auto",
        allow_hyphen_values = true,
        help_heading = "Engine"
    )]
    pub(crate) shard: Option<String>,
    /// Number of shards for `--shard auto` with Kubernetes Indexed Jobs or AWS Batch arrays
    /// (Slurm gives its own: a flag that differs from it is refused).
    #[arg(long, value_name = "N", help_heading = "Engine")]
    pub(crate) shard_count: Option<usize>,
    /// Storage of the staging GeoTIFF while rendering: `auto` leaves it uncompressed when
    /// that fits in a quarter of the free disk space (saves the CPU the kernel would lose to
    /// compressing it), `zstd` always compresses it (small disks, slow shared file systems),
    /// `none` never does. A render or shard staged in its tile store alone (blocks of whole
    /// tiles) writes none: its tiles are already compressed with `--compress`.
    #[arg(
        long,
        value_parser = named::<StagingCodec>(StagingCodec::NAMES),
        default_value_t = job_defaults().staging,
        value_name = "CODEC",
        help_heading = "Engine"
    )]
    pub(crate) staging: StagingCodec,
    /// Seconds between durable commits of the partial output (resume granularity).
    #[arg(
        long,
        default_value_t = job_defaults().checkpoint.as_secs_f64(),
        value_name = "SECONDS",
        allow_hyphen_values = true,
        hide = true,
        help_heading = "Engine"
    )]
    pub(crate) checkpoint_secs: f64,
    /// No progress bar or summary.
    #[arg(long, short)]
    pub(crate) quiet: bool,
}

#[derive(Debug, clap::Args)]
pub(crate) struct HillshadeArgs {
    /// Input DEM (any GDAL-readable raster).
    pub(crate) dem: PathBuf,
    /// Output GeoTIFF (COG layout); u8 holds gdaldem's grey levels 1..255.
    pub(crate) out: PathBuf,
    /// Direction the light comes from (0 = north, clockwise), as gdaldem -az.
    #[arg(
        long,
        default_value_t = HillshadeParams::default().azimuth_deg,
        value_name = "DEG",
        allow_hyphen_values = true
    )]
    pub(crate) azimuth: f64,
    /// Height of the light above the horizon, as gdaldem -alt.
    #[arg(
        long,
        default_value_t = HillshadeParams::default().altitude_deg,
        value_name = "DEG",
        allow_hyphen_values = true
    )]
    pub(crate) altitude: f64,
    /// Gradient algorithm, as gdaldem -alg.
    #[arg(
        long,
        value_parser = named::<GradientAlg>(GradientAlg::NAMES),
        default_value_t = GradientAlg::default()
    )]
    pub(crate) alg: GradientAlg,
    /// GDAL's multidirectional shading (four lights around the azimuth).
    #[arg(long, conflicts_with = "combined")]
    pub(crate) multidirectional: bool,
    /// GDAL's combined shading (slope-weighted).
    #[arg(long)]
    pub(crate) combined: bool,
    #[command(flatten)]
    pub(crate) engine: EngineArgs,
}

#[derive(Debug, clap::Args)]
pub(crate) struct RenderArgs {
    /// The recipe (TOML): layers, blend modes, opacities, curves, masks, output.
    pub(crate) recipe: PathBuf,
    /// Input DEM (any GDAL-readable raster).
    pub(crate) dem: PathBuf,
    /// Output GeoTIFF (COG layout): 8-bit grey or RGB as the recipe says.
    pub(crate) out: PathBuf,
    /// Also write a downsampled PNG for a quick look.
    #[arg(long, value_name = "PNG")]
    pub(crate) preview: Option<PathBuf>,
    /// Longer side of the preview, in pixels.
    #[arg(long, default_value_t = terrain_ao::engine::DEFAULT_PREVIEW_SIZE, value_name = "PIXELS")]
    pub(crate) preview_size: usize,
    #[command(flatten)]
    pub(crate) engine: EngineArgs,
}
