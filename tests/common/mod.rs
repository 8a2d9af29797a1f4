//! Helpers shared by the integration tests: real DEM crops, the reference, comparisons.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use terrain_ao::grid::{CellSize, Window};
use terrain_ao::io::source::DemSource;
use terrain_ao::kernel::reference::{self, RasterRef};
use terrain_ao::kernel::{AoKernel, AoParams};
use terrain_ao::render::{ao_in_memory, NoProgress};
use terrain_ao::units::Georef;

/// `../shared/dem` next to the repository (the project's real test DEMs), or the bundled
/// `data/` directory for the files copied there.
pub fn dem_path(name: &str) -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let bundled = root.join("data").join(name);
    if bundled.exists() {
        return bundled;
    }
    root.join("..").join("shared").join("dem").join(name)
}

/// Whether the shared DEM directory is present (it is on project machines and in CI).
pub fn have_shared(name: &str) -> bool {
    dem_path(name).exists()
}

/// A crop of a real DEM in metres, with its per-row cell sizes and georeferencing.
pub struct Crop {
    pub z: Vec<f32>,
    pub width: usize,
    pub height: usize,
    pub cells: Vec<CellSize>,
    pub georef: Georef,
    pub reference_cell_m: f64,
}

impl Crop {
    pub fn load(name: &str, window: Option<Window>) -> Crop {
        let src = DemSource::open(&dem_path(name), 1, 1.0).expect("open DEM");
        let w = window.unwrap_or(Window::new(0, 0, src.width(), src.height()));
        let z = src.read_window(w).expect("read");
        let georef = *src.georef();
        let cells = (w.row..w.row_end()).map(|r| georef.cell_size(r)).collect();
        Crop {
            z,
            width: w.width,
            height: w.height,
            cells,
            reference_cell_m: georef.reference_cell_m(),
            georef,
        }
    }

    pub fn raster_ref(&self) -> RasterRef<'_> {
        RasterRef {
            z: &self.z,
            width: self.width,
            height: self.height,
            cells: &self.cells,
            orientation: self.georef.orientation(),
            reference_cell_m: self.reference_cell_m,
        }
    }

    pub fn fast(&self, params: &AoParams) -> Vec<f32> {
        let k = AoKernel::new(params, self.reference_cell_m, self.georef.orientation()).unwrap();
        ao_in_memory(
            &k,
            &self.z,
            self.width,
            self.height,
            &self.cells,
            &NoProgress,
        )
        .unwrap()
        .0
    }

    pub fn reference(&self, params: &AoParams) -> Vec<f64> {
        reference::ambient_occlusion(&self.raster_ref(), params).unwrap()
    }
}

/// Max and mean absolute difference over cells valid in both; panics if nodata differs.
pub fn compare(fast: &[f32], reference: &[f64]) -> (f64, f64) {
    assert_eq!(fast.len(), reference.len());
    let (mut max, mut sum, mut n) = (0.0f64, 0.0f64, 0usize);
    for (i, (f, r)) in fast.iter().zip(reference).enumerate() {
        assert_eq!(
            f.is_nan(),
            r.is_nan(),
            "nodata differs at cell {i}: {f} vs {r}"
        );
        if r.is_nan() {
            continue;
        }
        let d = (*f as f64 - r).abs();
        max = max.max(d);
        sum += d;
        n += 1;
    }
    (max, sum / n.max(1) as f64)
}
