//! What the block engine can render: each product says how much halo its blocks need and
//! computes the values of a block's core. The engine ([`crate::pipeline`]) is the same for all
//! of them: plan, read, compute, write, resume, shard.
//!
//! - [`Product::Ao`]: ambient occlusion A in [0, 1] (the AO contract);
//! - [`Product::Hillshade`]: Lambertian shaded relief with gdaldem's conventions; values are
//!   gdaldem's bytes over 255, so the 8-bit output holds exactly gdaldem's grey levels (1..255);
//! - [`Product::Recipe`]: a layer stack from a recipe file, composited per block.
//!
//! Unlike the kernels, products may split rows over the current rayon pool.

use rayon::prelude::*;

use crate::error::Result;
use crate::grid::CellSize;
use crate::kernel::shade::{self, HillshadeParams, SHADE_HALO};
use crate::kernel::{AoKernel, AoParams, DemBlock, FastOptions};
use crate::render::compute_block;
use crate::units::Georef;

/// A product and its parameters.
#[derive(Debug, Clone)]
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
}

impl Default for Product {
    fn default() -> Self {
        Product::Ao {
            params: AoParams::default(),
            fast: FastOptions::default(),
        }
    }
}

/// A product bound to one raster (its reference cell size and orientation).
pub trait BlockKernel: Sync {
    /// Halo (cells) for a block whose core rows have these cell sizes.
    fn halo_for(&self, cells: &mut dyn Iterator<Item = CellSize>) -> usize;
    /// Values of the block's core (row-major), NaN for nodata.
    fn compute(&self, dem: &DemBlock, cells: &[CellSize], out: &mut [f32]) -> Result<()>;
    /// Work units per cell for the report (ray samples for AO), 0 if not meaningful.
    fn samples_per_cell(&self) -> u64 {
        0
    }
}

impl Product {
    /// Binds the product to a raster.
    pub fn bind(&self, georef: &Georef) -> Result<Box<dyn BlockKernel>> {
        Ok(match self {
            Product::Ao { params, fast } => Box::new(AoProduct(AoKernel::with_fast(
                params,
                georef.reference_cell_m(),
                georef.orientation(),
                *fast,
            )?)),
            Product::Hillshade(p) => {
                p.validate()?;
                let mut p = *p;
                p.orientation = georef.orientation();
                Box::new(ShadeProduct(p))
            }
        })
    }

    /// A stable description for fingerprints.
    pub fn describe(&self) -> String {
        format!("{self:?}")
    }
}

/// AO as a block product.
struct AoProduct(AoKernel);

impl BlockKernel for AoProduct {
    fn halo_for(&self, cells: &mut dyn Iterator<Item = CellSize>) -> usize {
        self.0.halo_for(cells)
    }
    fn compute(&self, dem: &DemBlock, cells: &[CellSize], out: &mut [f32]) -> Result<()> {
        compute_block(&self.0, dem, cells, out)
    }
    fn samples_per_cell(&self) -> u64 {
        (self.0.plan().rays.len() * self.0.plan().steps.len()) as u64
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
    fn compute(&self, dem: &DemBlock, cells: &[CellSize], out: &mut [f32]) -> Result<()> {
        let width = dem.core().width;
        out.par_chunks_mut(SHADE_ROWS_PER_TASK * width)
            .enumerate()
            .for_each(|(i, chunk)| {
                let r0 = i * SHADE_ROWS_PER_TASK;
                shade::hillshade_rows(dem, cells, r0..r0 + chunk.len() / width, &self.0, chunk);
                // gdaldem's byte over 255: the 8-bit encoding round(255 v) gives the byte back.
                for v in chunk.iter_mut() {
                    if !v.is_nan() {
                        *v = shade::shade_to_byte(*v) as f32 / 255.0;
                    }
                }
            });
        Ok(())
    }
}
