//! Kernels: pure functions from a block of elevations to a block of results.
//!
//! A kernel never sees GDAL, files, threads or progress. It receives a [`DemBlock`] (elevations
//! in metres as `f32`, NaN for nodata, a core window plus a halo) and the cell sizes of the core
//! rows, and fills a row-major slice for (a range of) the core rows. The caller decides how to
//! split rows over threads; the result of a cell never depends on that split, nor on the block
//! layout, as long as the halo is at least [`AoKernel::halo_for`].
//!
//! - `ao` holds the fast `f32` AO path (data-parallel over the cells of a row, SIMD), whose
//!   public face is [`AoKernel`];
//! - `prefilter` the fast paths' block preparation: the smoothed base, the coarse levels
//!   that distant samples read, and the tile maxima of the early exit;
//! - `flat` the Gaussian blur and Shary gradient behind the flat-area reduction;
//! - [`reference`](mod@reference) the plain `f64` implementation of the contract, for tests
//!   and benchmarks;
//! - [`shade`] hillshade and slope (gdaldem's conventions);
//! - [`simd`] the vector back-ends (scalar, AVX2+FMA, AVX-512): only the choice, [`Backend`],
//!   is public; the caller makes it once, at run time, and the kernel checks it.
//!
//! `ao`, `prefilter` and `flat` are private to the crate: their tap tables, row loops and
//! levels are implementation details of [`AoKernel`].
//!
//! The rest is defined in private modules and re-exported here: `params` the parameters, the
//! fast-path options and their bounds and checks ([`AoParams`], [`FastOptions`], [`Quality`],
//! `validate_*`); `rays` the ray plan (directions, sample distances, offsets in cells);
//! `block` the blocks of elevations ([`DemBlock`], [`RasterEdges`], [`clipped_window`]).

/// Defines the names of a plain parameter enum in one place: `NAMES` (in order, for the
/// command line's possible values and for messages), `ACCEPTED` (the names, then the aliases a
/// recipe also takes), `name()`, [`FromStr`](std::str::FromStr) (names and aliases) and
/// `Display` (the name). The command line, recipes and messages all read these.
macro_rules! named_enum {
    ($ty:ident, $param:literal, {
        $($variant:ident => $name:literal $(| $alias:literal)*),+ $(,)?
    }) => {
        impl $ty {
            /// The names, in order: the values of the command-line flag and of the recipe key.
            pub const NAMES: &'static [&'static str] = &[$($name),+];
            /// The names, then the aliases a recipe also accepts.
            pub const ACCEPTED: &'static [&'static str] = &[$($name),+ $($(, $alias)*)+];
            /// The value's name (an element of [`Self::NAMES`]).
            pub fn name(self) -> &'static str {
                match self {
                    $($ty::$variant => $name),+
                }
            }
        }

        impl std::str::FromStr for $ty {
            type Err = crate::error::Error;

            /// A name of [`Self::NAMES`] or an alias of [`Self::ACCEPTED`]; anything else is
            /// refused naming the parameter and the names.
            fn from_str(text: &str) -> crate::error::Result<Self> {
                match text {
                    $($name $(| $alias)* => Ok($ty::$variant),)+
                    _ => Err(crate::kernel::unknown_name($param, text, Self::NAMES)),
                }
            }
        }

        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }

        impl crate::kernel::NamedEnum for $ty {
            const NAMES: &'static [&'static str] = $ty::NAMES;
            const ACCEPTED: &'static [&'static str] = $ty::ACCEPTED;
        }
    };
}
pub(crate) use named_enum;

/// The lists of a [`named_enum!`] type, for code generic over them (a recipe's reader).
pub(crate) trait NamedEnum: std::str::FromStr<Err = Error> + Copy {
    /// The names, in order.
    const NAMES: &'static [&'static str];
    /// The names, then the aliases.
    const ACCEPTED: &'static [&'static str];
}

/// The refusal of an unknown name for the parameter `param`, listing the names.
pub(crate) fn unknown_name(param: &'static str, text: &str, names: &[&str]) -> Error {
    invalid(
        param,
        format!("{text:?}; it must be one of {}", names.join(", ")),
    )
}

pub(crate) mod ao;
mod block;
pub(crate) mod flat;
mod params;
pub(crate) mod prefilter;
mod rays;
pub mod reference;
pub mod shade;
pub mod simd;
#[cfg(test)]
mod tests;

use crate::error::Error;

pub use ao::AoKernel;
pub(crate) use block::FLAT_HALO;
pub use block::{clipped_window, DemBlock, RasterEdges};
pub use params::{
    validate_antialias, validate_details, validate_zfactor, AoParams, Falloff, FastOptions,
    Quality, Sampling, DEFAULT_DETAILS, MAX_ANTIALIAS, MAX_FLAT, MAX_RADIUS_CELLS, MAX_RAYS,
    MAX_SAMPLES_PER_RAY, MAX_ZFACTOR,
};
pub(crate) use rays::{split_offset, FlatPlan, RayPlan};
pub use simd::Backend;

/// How a block's preparation runs its independent loops over rows: one after the other
/// ([`Serial`]) or in parallel, as the caller chooses (the renderer passes a rayon-backed
/// one). Keeps threads out of the kernels.
pub trait RowLoop: Sync {
    /// Calls `f(i, chunk)` for the `i`-th piece of `chunk_len` elements of `data`, for every
    /// piece, in any order.
    fn for_chunks<T: Send>(
        &self,
        data: &mut [T],
        chunk_len: usize,
        f: &(dyn Fn(usize, &mut [T]) + Sync),
    );
}

/// [`RowLoop`] on the calling thread.
#[derive(Debug, Clone, Copy, Default)]
pub struct Serial;

impl RowLoop for Serial {
    fn for_chunks<T: Send>(
        &self,
        data: &mut [T],
        chunk_len: usize,
        f: &(dyn Fn(usize, &mut [T]) + Sync),
    ) {
        for (i, c) in data.chunks_mut(chunk_len.max(1)).enumerate() {
            f(i, c);
        }
    }
}

fn invalid(name: &'static str, message: String) -> Error {
    Error::InvalidParameter { name, message }
}
