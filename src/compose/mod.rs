//! Compositing of relief layers: everything between the kernels' rasters (shade, AO, slope,
//! elevation, all scaled to `[0, 1]`) and the final grey or colour image.
//!
//! This module owns three pure building blocks, none of which does I/O or uses threads:
//! - [`blend`](mod@blend): the separable blend modes of W3C *Compositing and Blending
//!   Level 1* (multiply, screen, overlay, soft light, ...) and opacity compositing, on values
//!   in `[0, 1]`;
//! - [`curve`]: tone curves (monotone cubic through control points, Fritsch-Carlson) and input
//!   levels (black point, white point, gamma), mapping `[0, 1]` to `[0, 1]`;
//! - [`mask`]: masks in `[0, 1]` that confine a layer to part of the terrain (a NaN-aware
//!   Gaussian blur in cells, inversion, linear ramps) and [`mask::MaskSource`], which says what
//!   a mask is made from.
//!
//! Units: every value is dimensionless in `[0, 1]` (0 = black / transparent / masked out), NaN
//! is nodata and propagates; blur widths are in cells.

pub mod blend;
pub mod curve;
pub mod mask;
pub mod recipe;
pub mod stack;

pub use blend::{blend, composite, BlendMode};
pub use curve::{Curve, CurveError, Levels, Tone};
pub use mask::MaskSource;
