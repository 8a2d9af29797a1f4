//! # terrain-ao
//!
//! Cartographic ambient occlusion (AO) for digital elevation models: horizon-based AO after
//! Bavoil et al. (2008) as used by the Eduard relief-shading application, with oriented AO
//! (a fan of rays opposite the light) and reduced AO in flat areas (Jenny, "Ambient Occlusion
//! for Terrain Shading"). The exact contract is in `docs/contract.md`.
//!
//! Data flows one way:
//!
//! ```text
//!  DEM file ──► plan::BlockPlan (blocks + halos, row-major)
//!      │
//!      ▼
//!  io::source (reader thread, own GDAL dataset) ──► kernel::DemBlock (core + halo, metres, NaN)
//!      │ bounded channel
//!      ▼
//!  kernel::AoKernel::run_rows (pure; a block whole on one worker, or its rows split over
//!      │                       the rayon pool: engine::Split) ──► io::cog::Tile (encoded)
//!      │ bounded channel (buffers recycled: engine::buffers::RenderBuffers)
//!      ▼
//!  io::cog::Staging (one writer thread; commits, then io::journal) ──► COG, renamed into place
//! ```
//!
//! [`engine`] wires the stages; [`engine::ao_in_memory`] is the one-block, in-memory case that
//! tests and benchmarks use.
//!
//! Conventions: azimuths in degrees, 0 = north, clockwise; the light's azimuth is where the
//! light comes from and oriented rays point away from it. Distances and cell sizes in metres;
//! radius, step and halo in cells (of the reference cell size: `dy` of the raster's middle row).
#![deny(missing_docs)]

pub mod assemble;
pub mod compose;
pub mod engine;
pub mod error;
pub mod grid;
pub mod io;
pub mod kernel;
pub mod plan;
pub mod products;
pub mod synth;
pub mod units;

pub use error::{Error, Result};
pub use grid::{Block, CellSize, GeoTransform, Window};
pub use kernel::{AoKernel, AoParams, DemBlock, Falloff};
