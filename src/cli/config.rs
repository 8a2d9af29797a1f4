//! The second stage of the command line: clap's values become library types, checked before
//! any I/O.

use std::path::PathBuf;

use anyhow::Result;

use terrain_ao::compose::recipe::{OutputMode, Recipe};
use terrain_ao::engine::{self, Preview, Region, RenderJob, ResumeMode};
use terrain_ao::grid::Window;
use terrain_ao::io::sink::{CogOptions, OutputType};
use terrain_ao::kernel::shade::{HillshadeParams, ShadeMode};
use terrain_ao::kernel::{validate_antialias, AoParams, FastOptions};
use terrain_ao::plan::Shard;
use terrain_ao::products::Product;

use super::args::*;

/// The validated configuration of one product run.
pub(crate) struct Config {
    pub(crate) job: RenderJob,
    pub(crate) quiet: bool,
}

impl EngineArgs {
    /// Second stage for the engine flags: library types, checked before any I/O.
    pub(crate) fn into_job(self, dem: PathBuf, out: PathBuf, product: Product) -> Result<Config> {
        let checkpoint = engine::checkpoint_from_secs(self.checkpoint_secs)?;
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
        if self.shard_count.is_some() && self.shard.as_deref() != Some("auto") {
            anyhow::bail!(
                "invalid parameter --shard-count: it goes with --shard auto (--shard I/N names \
                 the count itself)"
            );
        }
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
        let worker_tiles = std::env::var_os("TERRAIN_AO_WORKER_TILES");
        let job = RenderJob {
            input: dem,
            output: out,
            band: self.band,
            open_options: self.open_options,
            zfactor: self.zfactor,
            product,
            output_type: self.output_type,
            cog: CogOptions {
                compression: self.compress,
                level: self.level,
                block_size: self.blocksize,
                overviews: self.overviews,
                resampling: self.resampling,
            },
            staging: self.staging,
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
            recipe: None,
            stream_cog: false,
            // A measurement switch, as TERRAIN_AO_SIMD is: `0` (or `off`, `false`, `no`) has
            // the finish make every tile from the staging file, `staged` keeps the staging
            // GeoTIFF beside the workers' tiles (the same bytes; docs/performance.md), to
            // compare in one binary.
            encode_on_workers: worker_tiles.as_ref().is_none_or(|v| {
                !["0", "off", "false", "no"]
                    .iter()
                    .any(|off| v.eq_ignore_ascii_case(off))
            }),
            stage_in_tile_store: worker_tiles
                .as_ref()
                .is_none_or(|v| !v.eq_ignore_ascii_case("staged")),
            // The one place the environment switches the phase marks on (the worker tiles'
            // switch above aside).
            timings: std::env::var_os("TERRAIN_AO_TIMINGS").is_some(),
        };
        // Every setting checked by the library, before any I/O (the memory budget's lower
        // bound depends on the blocks: the plan names it once the DEM is open).
        job.validate()?;
        Ok(Config {
            job,
            quiet: self.quiet,
        })
    }
}

impl AoArgs {
    /// Second stage: clap's values become library types, checked before any I/O.
    pub(crate) fn into_config(self) -> Result<Config> {
        let params = AoParams {
            radius_cells: self.radius,
            rays: self.rays,
            aperture_deg: self.aperture,
            azimuth_deg: self.azimuth,
            step_cells: self.step,
            flat: self.flat,
            flat_gradient: self.flat_gradient,
            flat_distance_cells: self.flat_distance,
            falloff: self.falloff,
        };
        params.validate()?;
        let mut fast = FastOptions::for_preset(self.quality, self.details, &params)?;
        validate_antialias(self.antialias)?;
        fast.antialias = self.antialias;
        self.engine
            .into_job(self.dem, self.out, Product::Ao { params, fast })
    }
}

impl RenderArgs {
    /// Second stage for `render`: the recipe is read and checked before any raster I/O.
    pub(crate) fn into_config(self) -> Result<Config> {
        let recipe = Recipe::load(&self.recipe).map_err(terrain_ao::Error::from)?;
        let mode = recipe.output.mode;
        let mut cfg =
            self.engine
                .into_job(self.dem, self.out, Product::Recipe(Box::new(recipe)))?;
        cfg.job.recipe = Some(self.recipe);
        if let OutputMode::Rgb { light, shadow } = mode {
            if cfg.job.output_type != OutputType::U8 {
                anyhow::bail!("invalid parameter --output-type: an RGB recipe writes 8-bit colour");
            }
            cfg.job.output_type = OutputType::Rgb { light, shadow };
        }
        if self.preview.is_some() && cfg.job.output_type == OutputType::F32 {
            anyhow::bail!("invalid parameter --preview: previews need an 8-bit output");
        }
        // A shard has no finished output to preview (its assembly has).
        if cfg.job.shard.is_none() {
            // Checked with the render's files before the render starts, written under its
            // lock once the COG is in place.
            cfg.job.preview = self.preview.map(|path| Preview {
                path,
                max_size: self.preview_size,
            });
            cfg.job.validate()?;
        }
        Ok(cfg)
    }
}

impl HillshadeArgs {
    /// Second stage for `hillshade`.
    pub(crate) fn into_config(self) -> Result<Config> {
        let params = HillshadeParams {
            azimuth_deg: self.azimuth,
            altitude_deg: self.altitude,
            alg: self.alg,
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
        let count = match (var("SLURM_ARRAY_TASK_COUNT")?, count_flag) {
            // Two counts that disagree: one of them is a mistake, and a wrong count splits
            // the plan into runs the other shards do not share.
            (Some(c), Some(n)) if c != n => anyhow::bail!(
                "--shard auto: --shard-count {n} is not SLURM_ARRAY_TASK_COUNT {c}; give one \
                 (Slurm's count is used without the flag)"
            ),
            (Some(c), _) => c,
            (None, _) => need_count("SLURM_ARRAY_TASK_ID")?,
        };
        let offset = id.checked_sub(min).ok_or_else(|| {
            anyhow::anyhow!(
                "--shard auto: SLURM_ARRAY_TASK_ID {id} is below SLURM_ARRAY_TASK_MIN {min}"
            )
        })?;
        // A stepped array (`--array=0-8:2`) numbers its tasks min, min + step, ...: the
        // shards are their ranks, or one shard would never run and another be out of range.
        let step = var("SLURM_ARRAY_TASK_STEP")?.unwrap_or(1);
        if step == 0 || offset % step != 0 {
            anyhow::bail!(
                "--shard auto: SLURM_ARRAY_TASK_ID {id} is not SLURM_ARRAY_TASK_MIN {min} plus \
                 a multiple of SLURM_ARRAY_TASK_STEP {step}; give --shard I/N"
            );
        }
        return Ok(Shard::new(offset / step, count)?);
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
