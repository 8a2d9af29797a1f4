//! What the block engine can render: each product says how much halo its blocks need and
//! computes the values of a block's core. The engine ([`crate::engine`]) is the same for all
//! of them: plan, read, compute, write, resume, shard.
//!
//! - [`Product::Ao`]: ambient occlusion A in [0, 1] (the AO contract);
//! - [`Product::Hillshade`]: Lambertian shaded relief with gdaldem's conventions; values are
//!   gdaldem's bytes over 255, so the 8-bit output holds exactly gdaldem's grey levels (1..255);
//! - [`Product::Recipe`]: a layer stack from a recipe file, composited per block.
//!
//! Unlike the kernels, products may split rows over the current rayon pool, as the engine's
//! [`Split`] says. Products are pure: everything a block needs, the DEM and any co-registered
//! mask raster, comes in its [`BlockInputs`], read by the engine's reader thread; a product
//! opens no dataset while it computes.

use std::path::{Path, PathBuf};

use gdal::spatial_ref::{AxisMappingStrategy, SpatialRef};

use crate::compose::mask::{self, MaskSource};
use crate::compose::recipe::{LayerKind, MaskSpec, Recipe};
use crate::compose::stack::{self, LayerData};
use crate::engine::{compute_block, Split};
use crate::error::{Error, Result};
use crate::grid::{CellSize, Window};
use crate::kernel::shade::{self, GradientAlg, HillshadeParams, SHADE_HALO};
use crate::kernel::RowLoop;
use crate::kernel::{AoKernel, AoParams, Backend, DemBlock, FastOptions};
use crate::units::Georef;

/// A product and its parameters.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub enum Product {
    /// Ambient occlusion.
    Ao {
        /// The contract's parameters.
        params: AoParams,
        /// Fast paths (default: exact).
        fast: FastOptions,
    },
    /// Shaded relief.
    Hillshade(HillshadeParams),
    /// A layer stack from a recipe.
    Recipe(Box<Recipe>),
}

impl Default for Product {
    fn default() -> Self {
        Product::Ao {
            params: AoParams::default(),
            fast: FastOptions::default(),
        }
    }
}

/// What a product computes a block from: the DEM block and, for every raster of
/// [`BlockKernel::mask_rasters`] in that order, the same block (core and halo, padded by the
/// edge rule) of that raster's values.
#[derive(Debug, Clone, Copy)]
pub struct BlockInputs<'a> {
    /// The elevations.
    pub dem: &'a DemBlock,
    /// The mask rasters' values over the same block.
    pub masks: &'a [DemBlock],
}

/// A product bound to one raster (its reference cell size and orientation).
pub trait BlockKernel: Sync {
    /// Halo (cells) for a block whose core rows have these cell sizes.
    fn halo_for(&self, cells: &mut dyn Iterator<Item = CellSize>) -> usize;
    /// Values of the block's core (row-major), NaN for nodata, its rows spread as `split`
    /// says (the values do not depend on it).
    fn compute_inputs(
        &self,
        inputs: &BlockInputs<'_>,
        cells: &[CellSize],
        out: &mut [f32],
        split: Split,
    ) -> Result<()>;
    /// [`BlockKernel::compute_inputs`] of a block with no mask rasters (a product whose
    /// [`BlockKernel::mask_rasters`] is empty).
    fn compute(
        &self,
        dem: &DemBlock,
        cells: &[CellSize],
        out: &mut [f32],
        split: Split,
    ) -> Result<()> {
        let inputs = BlockInputs { dem, masks: &[] };
        self.compute_inputs(&inputs, cells, out, split)
    }
    /// The rasters whose values every block needs besides the DEM, co-registered with it:
    /// the engine reads them with the DEM into [`BlockInputs::masks`].
    fn mask_rasters(&self) -> Vec<PathBuf> {
        Vec::new()
    }
    /// Work units per cell for the report (ray samples for AO), 0 if not meaningful.
    fn samples_per_cell(&self) -> u64 {
        0
    }
    /// Scratch bytes per buffer cell that `compute` allocates besides the block and its output
    /// (an upper bound, for the memory plan).
    fn scratch_bytes_per_cell(&self) -> usize {
        0
    }
}

impl Product {
    /// Binds the product to a raster (`origin_m`: the elevation origin the source subtracted,
    /// see [`crate::io::source::DemSource::origin_m`]; `size`: the raster's width and height;
    /// `crs_wkt`: its CRS as WKT, empty for none; `backend`: the AO kernels' back-end). A
    /// recipe's mask rasters are checked here: they must exist and lie on the raster's grid.
    pub fn bind(
        &self,
        georef: &Georef,
        origin_m: f64,
        size: (usize, usize),
        crs_wkt: &str,
        backend: Backend,
    ) -> Result<Box<dyn BlockKernel>> {
        Ok(match self {
            Product::Ao { params, fast } => Box::new(AoProduct(
                AoKernel::with_fast(
                    params,
                    georef.reference_cell_m(),
                    georef.orientation(),
                    *fast,
                )?
                .with_backend(backend),
            )),
            Product::Hillshade(p) => {
                p.validate()?;
                let mut p = *p;
                p.orientation = georef.orientation();
                Box::new(ShadeProduct(p))
            }
            Product::Recipe(r) => Box::new(RecipeProduct::new(
                r, georef, origin_m, size, crs_wkt, backend,
            )?),
        })
    }

    /// The files the product reads besides the DEM: a recipe's mask rasters, as the recipe
    /// names them (relative to the recipe's directory once loaded).
    pub fn input_files(&self) -> Vec<std::path::PathBuf> {
        match self {
            Product::Recipe(r) => r
                .layers
                .iter()
                .filter_map(|l| match l.mask.as_ref().map(|m| &m.source) {
                    Some(MaskSource::Raster(p)) => Some(p.clone()),
                    _ => None,
                })
                .collect(),
            Product::Ao { .. } | Product::Hillshade(_) => Vec::new(),
        }
    }

    /// The product's parameters as a resume manifest records them
    /// ([`crate::io::journal::Manifest`]): every value that changes the output and nothing
    /// else, so no diagnostics (where a recipe's mask path stands in the recipe) and a
    /// recipe's mask rasters by their canonical paths (as given if they cannot be
    /// canonicalised; binding the recipe fails then). Fails only for values TOML cannot hold
    /// (a mask path that is not UTF-8).
    pub fn canonical_params(&self) -> std::result::Result<toml::Table, toml::ser::Error> {
        /// The serialised form: the variant names the product.
        #[derive(serde::Serialize)]
        enum Canonical<'a> {
            Ao {
                params: &'a AoParams,
                fast: &'a FastOptions,
            },
            Hillshade(&'a HillshadeParams),
            Recipe(&'a Recipe),
        }
        let recipe;
        let canonical = match self {
            Product::Ao { params, fast } => Canonical::Ao { params, fast },
            Product::Hillshade(p) => Canonical::Hillshade(p),
            Product::Recipe(r) => {
                let mut r = (**r).clone();
                for mask in r.layers.iter_mut().filter_map(|l| l.mask.as_mut()) {
                    mask.path_location = None;
                    if let MaskSource::Raster(p) = &mut mask.source {
                        if let Ok(c) = std::fs::canonicalize(&*p) {
                            *p = c;
                        }
                    }
                }
                recipe = r;
                Canonical::Recipe(&recipe)
            }
        };
        // A struct variant serialises only below a key: the product is the one entry of a
        // wrapper table.
        #[derive(serde::Serialize)]
        struct Wrapper<'a> {
            product: Canonical<'a>,
        }
        let mut wrapper = toml::Table::try_from(Wrapper { product: canonical })?;
        match wrapper.remove("product") {
            Some(toml::Value::Table(t)) => Ok(t),
            _ => Err(serde::ser::Error::custom("the product is not a table")),
        }
    }
}

/// AO as a block product.
struct AoProduct(AoKernel);

impl BlockKernel for AoProduct {
    fn halo_for(&self, cells: &mut dyn Iterator<Item = CellSize>) -> usize {
        self.0.halo_for(cells)
    }
    fn compute_inputs(
        &self,
        inputs: &BlockInputs<'_>,
        cells: &[CellSize],
        out: &mut [f32],
        split: Split,
    ) -> Result<()> {
        let dem = inputs.dem;
        compute_block(&self.0, dem, cells, out, split)
    }
    fn samples_per_cell(&self) -> u64 {
        let f = self.0.fast();
        let rays = self.0.plan().rays.len().div_ceil(f.interleave.max(1));
        (rays * self.0.plan().steps.len() * f.antialias * f.antialias) as u64
    }
    fn scratch_bytes_per_cell(&self) -> usize {
        self.0.scratch_bytes_per_cell()
    }
}

/// Rows per unit of parallel work for the cheap 3 x 3 products.
const SHADE_ROWS_PER_TASK: usize = 64;

/// Hillshade as a block product.
struct ShadeProduct(HillshadeParams);

impl BlockKernel for ShadeProduct {
    fn halo_for(&self, _cells: &mut dyn Iterator<Item = CellSize>) -> usize {
        SHADE_HALO
    }
    fn compute_inputs(
        &self,
        inputs: &BlockInputs<'_>,
        cells: &[CellSize],
        out: &mut [f32],
        split: Split,
    ) -> Result<()> {
        // gdaldem's byte over 255: the 8-bit encoding round(255 v) gives the byte back.
        hillshade_split(inputs.dem, cells, &self.0, out, split, &|chunk| {
            for v in chunk.iter_mut() {
                if !v.is_nan() {
                    *v = shade::shade_to_byte(*v) as f32 / 255.0;
                }
            }
        });
        Ok(())
    }
}

/// Hillshade of the block's core into `out`, rows split over the pool in tasks of
/// [`SHADE_ROWS_PER_TASK`] rows; `finish` runs on each task's rows once they are shaded.
fn hillshade_split(
    dem: &DemBlock,
    cells: &[CellSize],
    params: &HillshadeParams,
    out: &mut [f32],
    split: Split,
    finish: &(dyn Fn(&mut [f32]) + Sync),
) {
    let width = dem.core().width;
    split.for_chunks(out, SHADE_ROWS_PER_TASK * width, &|i, chunk| {
        let r0 = i * SHADE_ROWS_PER_TASK;
        shade::hillshade_rows(dem, cells, r0..r0 + chunk.len() / width, params, chunk);
        finish(chunk);
    });
}

/// `value(col, row)` over the cells of `w`, row by row.
fn window_values(w: Window, value: impl Fn(usize, usize) -> f32) -> Vec<f32> {
    let mut v = Vec::with_capacity(w.cells());
    for r in w.row..w.row_end() {
        for c in w.col..w.col_end() {
            v.push(value(c, r));
        }
    }
    v
}

/// A recipe bound to a raster: one kernel per layer, masks, the stack.
struct RecipeProduct {
    recipe: Recipe,
    layers: Vec<BoundLayer>,
    georef: Georef,
    origin_m: f64,
    /// Every layer's place in [`BlockInputs::masks`], for layers masked by a raster.
    mask_slots: Vec<Option<usize>>,
    /// The mask rasters, in slot order.
    mask_paths: Vec<PathBuf>,
}

enum BoundLayer {
    Ao(AoKernel),
    Hillshade(HillshadeParams),
    Slope,
    Elevation,
    Constant,
}

impl RecipeProduct {
    fn new(
        recipe: &Recipe,
        georef: &Georef,
        origin_m: f64,
        size: (usize, usize),
        crs_wkt: &str,
        backend: Backend,
    ) -> Result<Self> {
        let mut layers = Vec::new();
        let (mut mask_slots, mut mask_paths) = (Vec::new(), Vec::new());
        for layer in &recipe.layers {
            layers.push(match &layer.kind {
                LayerKind::Ao {
                    params,
                    quality,
                    details,
                } => {
                    let fast = FastOptions::for_preset(*quality, *details, params)?;
                    BoundLayer::Ao(
                        AoKernel::with_fast(
                            params,
                            georef.reference_cell_m(),
                            georef.orientation(),
                            fast,
                        )?
                        .with_backend(backend),
                    )
                }
                LayerKind::Hillshade(p) => {
                    let mut p = *p;
                    p.orientation = georef.orientation();
                    BoundLayer::Hillshade(p)
                }
                LayerKind::Slope { .. } => BoundLayer::Slope,
                LayerKind::Elevation { .. } => BoundLayer::Elevation,
                LayerKind::Constant(_) => BoundLayer::Constant,
            });
            if let Some(MaskSpec {
                source: MaskSource::Raster(path),
                path_location,
                ..
            }) = &layer.mask
            {
                check_coregistered(path, path_location.as_deref(), georef, crs_wkt, size)?;
                mask_slots.push(Some(mask_paths.len()));
                mask_paths.push(path.clone());
            } else {
                mask_slots.push(None);
            }
        }
        Ok(Self {
            recipe: recipe.clone(),
            layers,
            georef: *georef,
            origin_m,
            mask_slots,
            mask_paths,
        })
    }

    /// Cells of context a layer's mask needs around the core.
    fn mask_margin(spec: &MaskSpec) -> usize {
        Self::blur_margin(spec) + matches!(spec.source, MaskSource::SlopeDeg) as usize
    }

    /// Cells the mask's Gaussian blur reaches (three sigmas), 0 without a blur.
    fn blur_margin(spec: &MaskSpec) -> usize {
        if spec.blur_cells > 0.0 {
            (3.0 * spec.blur_cells).ceil() as usize
        } else {
            0
        }
    }

    /// Elevations in metres (the block's values plus the raster's origin) over `w`.
    fn elevations(&self, dem: &DemBlock, w: Window) -> Vec<f32> {
        window_values(w, |c, r| (dem.at(c, r) as f64 + self.origin_m) as f32)
    }

    /// The mask source values over the core grown by the blur radius, blurred, cropped to
    /// the core.
    fn mask(
        &self,
        spec: &MaskSpec,
        slot: Option<usize>,
        inputs: &BlockInputs<'_>,
    ) -> Result<Vec<f32>> {
        let dem = inputs.dem;
        let blur = Self::blur_margin(spec);
        let grown = dem.with_core_grown(blur);
        let g = grown.core();
        let values: Vec<f32> = match &spec.source {
            MaskSource::Elevation => self.elevations(dem, g),
            MaskSource::SlopeDeg => {
                // Row i of the grown core is raster row `top + i`, which lies before or after
                // the raster where the blur reaches past its edge (`with_core_grown` cannot
                // say so: its raster window saturates at row 0). Such rows repeat the edge
                // row's elevations (the edge rule), so they take the edge row's cell size too,
                // and their slope equals the edge row's: the same whatever block holds them.
                let top = dem.core_in_raster().row as i64 - (dem.core().row - g.row) as i64;
                let last = self.georef.height.saturating_sub(1) as i64;
                let cells: Vec<CellSize> = (0..g.height as i64)
                    .map(|i| self.georef.cell_size((top + i).clamp(0, last) as usize))
                    .collect();
                let mut v = vec![0.0f32; g.cells()];
                shade::slope_rows(&grown, &cells, 0..g.height, GradientAlg::Horn, &mut v);
                v
            }
            MaskSource::Raster(path) => {
                // The raster's block has the DEM block's layout, edge cells repeated beyond
                // the raster as the DEM's are.
                let values =
                    slot.and_then(|s| inputs.masks.get(s))
                        .ok_or_else(|| Error::MaskRaster {
                            path: path.clone(),
                            location: spec.path_location.clone(),
                            message: "its values were not read with the block".into(),
                        })?;
                window_values(g, |c, r| values.at(c, r))
            }
        };
        let blurred = if blur > 0 {
            mask::gaussian_blur(&values, g.width, g.height, spec.blur_cells)
        } else {
            values
        };
        // Crop to the core.
        let core = dem.core();
        let (dc, dr) = (core.col - g.col, core.row - g.row);
        let mut out = Vec::with_capacity(core.cells());
        for r in 0..core.height {
            let s = (dr + r) * g.width + dc;
            out.extend_from_slice(&blurred[s..s + core.width]);
        }
        Ok(out)
    }
}

impl BlockKernel for RecipeProduct {
    fn scratch_bytes_per_cell(&self) -> usize {
        // Every layer's values and mask are kept until the blend (8 bytes per cell each), and
        // one AO layer prepares at a time.
        let ao = self
            .layers
            .iter()
            .map(|l| match l {
                BoundLayer::Ao(k) => k.scratch_bytes_per_cell(),
                _ => 0,
            })
            .max()
            .unwrap_or(0);
        ao + 8 * self.layers.len()
    }
    fn mask_rasters(&self) -> Vec<PathBuf> {
        self.mask_paths.clone()
    }
    fn halo_for(&self, cells: &mut dyn Iterator<Item = CellSize>) -> usize {
        let cells: Vec<CellSize> = cells.collect();
        let mut halo = 0;
        for (layer, bound) in self.recipe.layers.iter().zip(&self.layers) {
            let h = match bound {
                BoundLayer::Ao(k) => k.halo_for(cells.iter().copied()),
                BoundLayer::Hillshade(_) | BoundLayer::Slope => SHADE_HALO,
                BoundLayer::Elevation | BoundLayer::Constant => 0,
            };
            let m = layer.mask.as_ref().map_or(0, Self::mask_margin);
            halo = halo.max(h).max(m);
        }
        halo
    }

    fn compute_inputs(
        &self,
        inputs: &BlockInputs<'_>,
        cells: &[CellSize],
        out: &mut [f32],
        split: Split,
    ) -> Result<()> {
        let dem = inputs.dem;
        let core = dem.core();
        let n = core.cells();
        let width = core.width;
        let mut values: Vec<Vec<f32>> = Vec::with_capacity(self.layers.len());
        let mut masks: Vec<Option<Vec<f32>>> = Vec::with_capacity(self.layers.len());
        for ((layer, bound), &slot) in self
            .recipe
            .layers
            .iter()
            .zip(&self.layers)
            .zip(&self.mask_slots)
        {
            let v = match bound {
                BoundLayer::Ao(k) => {
                    let mut v = vec![0.0f32; n];
                    compute_block(k, dem, cells, &mut v, split)?;
                    v
                }
                BoundLayer::Hillshade(p) => {
                    let mut v = vec![0.0f32; n];
                    hillshade_split(dem, cells, p, &mut v, split, &|_| {});
                    v
                }
                BoundLayer::Slope => {
                    let mut v = vec![0.0f32; n];
                    shade::slope_rows(dem, cells, 0..core.height, GradientAlg::Horn, &mut v);
                    v
                }
                BoundLayer::Elevation => self.elevations(dem, core),
                BoundLayer::Constant => Vec::new(),
            };
            values.push(v);
            masks.push(match &layer.mask {
                Some(spec) => Some(self.mask(spec, slot, inputs)?),
                None => None,
            });
        }
        let data: Vec<LayerData<'_>> = values
            .iter()
            .zip(&masks)
            .map(|(v, m)| LayerData {
                values: v,
                mask: m.as_deref(),
            })
            .collect();
        stack::composite_cells(&self.recipe, &data, out);
        // Cells that are nodata in the DEM stay nodata even under constant-only stacks.
        for (r, row) in out.chunks_mut(width).enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                if dem.at(core.col + c, core.row + r).is_nan() {
                    *v = f32::NAN;
                }
            }
        }
        Ok(())
    }
}

/// A mask raster must be on the DEM's grid: the same size, geotransform and CRS (OGR's
/// `IsSame`, so the same CRS written another way passes). A mask without a CRS on a DEM with
/// one, or the reverse, is refused too: nothing says its cells lie where the DEM's do, and
/// `gdal_edit.py -a_srs` states the CRS when they do. `location` says where the recipe gives
/// the path.
fn check_coregistered(
    path: &Path,
    location: Option<&str>,
    georef: &Georef,
    crs_wkt: &str,
    size: (usize, usize),
) -> Result<()> {
    let bad = |message: String| Error::MaskRaster {
        path: path.to_path_buf(),
        location: location.map(str::to_string),
        message,
    };
    let ds = open_mask(path).map_err(bad)?;
    let (w, h) = ds.raster_size();
    if (w, h) != size {
        return Err(bad(format!(
            "size {w} x {h} cells differs from the DEM's {} x {}; it must be on the DEM's grid",
            size.0, size.1
        )));
    }
    if ds.raster_count() == 0 {
        return Err(bad("has no raster band; the mask is band 1".to_string()));
    }
    // No geotransform means pixel coordinates, as for the DEM (`io::source`).
    let gt = ds
        .geo_transform()
        .unwrap_or([0.0, 1.0, 0.0, 0.0, 0.0, -1.0]);
    let mine = georef.geotransform.0;
    let close = gt
        .iter()
        .zip(mine)
        .all(|(a, b)| (a - b).abs() <= 1e-9 * (1.0 + b.abs()));
    if !close {
        return Err(bad(format!(
            "geotransform {} differs from the DEM's {}; it must be on the DEM's grid",
            short_geotransform(&gt),
            short_geotransform(&mine)
        )));
    }
    let theirs = ds.spatial_ref().ok().map(traditional);
    let ours = if crs_wkt.trim().is_empty() {
        None
    } else {
        // GDAL wrote this WKT for the DEM; should it not parse back, only the same text is
        // the same CRS.
        match SpatialRef::from_wkt(crs_wkt) {
            Ok(s) => Some(traditional(s)),
            Err(_) => {
                let same = theirs
                    .as_ref()
                    .and_then(|t| t.to_wkt().ok())
                    .is_some_and(|t| t == crs_wkt);
                return if same {
                    Ok(())
                } else {
                    Err(bad(format!(
                        "CRS {} differs from the DEM's unreadable CRS; it must be on the DEM's grid",
                        crs_label(theirs.as_ref())
                    )))
                };
            }
        }
    };
    let same = match (&theirs, &ours) {
        (None, None) => true,
        (Some(a), Some(b)) => a == b,
        _ => false,
    };
    if !same {
        return Err(bad(format!(
            "CRS {} differs from the DEM's {}; it must be on the DEM's grid (gdalwarp it there, \
             or gdal_edit.py -a_srs if only its CRS label is wrong)",
            crs_label(theirs.as_ref()),
            crs_label(ours.as_ref())
        )));
    }
    Ok(())
}

/// Opens a mask raster read-only, or says why not in a few words: "no such file", "is a
/// directory", the system's or GDAL's reason.
fn open_mask(path: &Path) -> std::result::Result<gdal::Dataset, String> {
    let options = gdal::DatasetOptions {
        open_flags: gdal::GdalOpenFlags::GDAL_OF_RASTER
            | gdal::GdalOpenFlags::GDAL_OF_READONLY
            | gdal::GdalOpenFlags::GDAL_OF_VERBOSE_ERROR,
        ..Default::default()
    };
    let failed = match gdal::Dataset::open_ex(path, options) {
        Ok(ds) => return Ok(ds),
        Err(e) => crate::io::gdal_message(e),
    };
    // GDAL also opens things that are not files (/vsi paths, connection strings): only a
    // plain path is asked of the file system.
    let text = path.to_string_lossy();
    if !(text.starts_with("/vsi") || text.contains(':')) {
        match std::fs::metadata(path) {
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err("no such file".to_string())
            }
            Err(e) => return Err(e.to_string()),
            Ok(m) if m.is_dir() => return Err("is a directory, not a raster".to_string()),
            Ok(_) => {}
        }
    }
    if failed.contains("NULL pointer") {
        Err("GDAL cannot read it as a raster".to_string())
    } else {
        Err(failed)
    }
}

/// `s` with GDAL's traditional axis order (longitude, latitude), as datasets have it, so that
/// a CRS parsed from WKT compares equal to the same CRS of a dataset.
fn traditional(mut s: SpatialRef) -> SpatialRef {
    s.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
    s
}

/// A CRS in a few words: its authority code (`EPSG:4326`), else its name, else "none".
fn crs_label(s: Option<&SpatialRef>) -> String {
    let Some(s) = s else {
        return "none".to_string();
    };
    match (s.auth_name(), s.auth_code()) {
        (Some(auth), Ok(code)) => format!("{auth}:{code}"),
        _ => match s.name() {
            Some(name) if !name.trim().is_empty() => format!("\"{name}\""),
            _ => "(unnamed)".to_string(),
        },
    }
}

/// A geotransform as `[x0, dx, rx, y0, ry, dy]` with the shortest exact decimals.
fn short_geotransform(g: &[f64; 6]) -> String {
    let terms: Vec<String> = g.iter().map(|v| v.to_string()).collect();
    format!("[{}]", terms.join(", "))
}
