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
//!  io::source (reader thread, own GDAL datasets) ──► products::BlockInputs: the
//!      │  kernel::DemBlock (core + halo, metres, NaN) and any mask raster bands
//!      │ bounded channel
//!      ▼
//!  products::BlockKernel::compute_inputs (the product bound to the raster: AO through
//!      │  engine::compute_block and kernel::AoKernel, hillshade through kernel::shade, a
//!      │  recipe's layers through compose; a block whole on one worker, or its rows split
//!      │  over the rayon pool: engine::Split) ──► io::cog::Tile (encoded)
//!      │ bounded channel (buffers recycled: engine::buffers::RenderBuffers)
//!      ▼
//!  io::cog::Staging (one writer thread; commits, then io::journal) ──► COG, renamed into place
//! ```
//!
//! [`engine`] wires the stages; [`ao_in_memory`] is the one-block, in-memory case that tests
//! and benchmarks use. The kernels are pure (no GDAL, files or threads); the vector back-end
//! they run on is the caller's choice ([`Backend`]; the CLI takes [`Backend::detect`]).
//!
//! AO of a small synthetic DEM, in memory:
//!
//! ```
//! use terrain_ao::grid::Orientation;
//! use terrain_ao::{ao_in_memory, AoKernel, AoParams, Backend, CellSize, NoProgress};
//!
//! let (w, h) = (64, 48);
//! let z = terrain_ao::synth::mountains(w, h, 7);
//! let cells = vec![CellSize { dx: 10.0, dy: 10.0 }; h];
//! let params = AoParams { radius_cells: 8.0, ..AoParams::default() };
//! let kernel = AoKernel::new(&params, 10.0, Orientation::default())?
//!     .with_backend(Backend::Scalar);
//! let (a, _halo) = ao_in_memory(&kernel, &z, w, h, &cells, &NoProgress)?;
//! assert_eq!(a.len(), w * h);
//! assert!(a.iter().all(|v| (0.0..=1.0).contains(v)));
//! # Ok::<(), terrain_ao::Error>(())
//! ```
//!
//! Parameters are checked by the library, with the flag's name in the message:
//!
//! ```
//! use terrain_ao::AoParams;
//!
//! assert!(AoParams::default().validate().is_ok());
//! let e = AoParams { rays: 0, ..AoParams::default() }.validate().unwrap_err();
//! assert!(e.to_string().starts_with("invalid parameter --rays"), "{e}");
//! ```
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

pub use engine::{ao_in_memory, NoProgress, Progress};
pub use error::{Error, Result};
pub use grid::{Block, CellSize, GeoTransform, Window};
pub use kernel::{AoKernel, AoParams, Backend, DemBlock, Falloff, FastOptions, Quality};
