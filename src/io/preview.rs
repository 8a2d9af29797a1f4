//! Quick-look PNGs of finished outputs (`render --preview PNG --preview-size N`): the COG is
//! read back at reduced size (GDAL uses its AVERAGE overviews), its mask becomes the PNG's
//! alpha, and the PNG is written under a temporary name and renamed into place.

use std::path::{Path, PathBuf};

use gdal::raster::{Buffer, ColorInterpretation, ResampleAlg};
use gdal::{Dataset, DriverManager};

use super::{gdal_message, guard};
use crate::error::{Error, Result};

/// The temporary name a preview is written under before it is renamed to `png`.
pub fn temporary_path(png: &Path) -> PathBuf {
    let mut s = png.as_os_str().to_owned();
    s.push(".partial.png");
    PathBuf::from(s)
}

/// The files writing the preview `png` creates, replaces or deletes, with their roles.
pub fn written_files(png: &Path) -> Vec<(PathBuf, &'static str)> {
    let tmp = temporary_path(png);
    vec![
        (png.to_path_buf(), "preview"),
        (tmp.clone(), "preview's temporary file"),
        (guard::aux_path(&tmp), "side file"),
    ]
}

/// Writes a PNG of at most `max_size` cells on its longer side from the 8-bit raster `src`.
/// Refused before anything is written: a name not ending in `.png`, a special file there, or
/// `png` (or its temporary) being `src` or a file GDAL reads for it.
pub fn write_preview(src: &Path, png: &Path, max_size: usize) -> Result<()> {
    let werr = |message: String| Error::Write {
        path: png.to_path_buf(),
        message,
    };
    guard::check_png_name(png)?;
    let mut reads = guard::Reads::default();
    reads.add_raster(src, "output");
    guard::check_writes(&written_files(png), &reads, "preview")?;
    let ds = Dataset::open(src).map_err(|e| werr(gdal_message(e)))?;
    let (w, h) = ds.raster_size();
    let scale = (max_size.max(1) as f64 / w.max(h) as f64).min(1.0);
    let (pw, ph) = (
        ((w as f64 * scale).round() as usize).max(1),
        ((h as f64 * scale).round() as usize).max(1),
    );
    // An RGB output's alpha band (its last) is not a colour: it reaches the PNG as band 1's
    // mask, below.
    let bands = (1..=ds.raster_count())
        .filter(|&b| {
            ds.rasterband(b).map_or(true, |b| {
                b.color_interpretation() != ColorInterpretation::AlphaBand
            })
        })
        .count();
    let mem = DriverManager::get_driver_by_name("MEM").map_err(|e| werr(gdal_message(e)))?;
    let out = mem
        .create_with_band_type::<u8, _>("", pw, ph, bands + 1)
        .map_err(|e| werr(gdal_message(e)))?;
    let r = (|| {
        for b in 1..=bands {
            let band = ds.rasterband(b)?;
            let mut v = vec![0u8; pw * ph];
            band.read_into_slice::<u8>(
                (0, 0),
                (w, h),
                (pw, ph),
                &mut v,
                Some(ResampleAlg::Average),
            )?;
            out.rasterband(b)?
                .write((0, 0), (pw, ph), &mut Buffer::new((pw, ph), v))?;
        }
        let mut m = vec![0u8; pw * ph];
        ds.rasterband(1)?.open_mask_band()?.read_into_slice::<u8>(
            (0, 0),
            (w, h),
            (pw, ph),
            &mut m,
            None,
        )?;
        let mut alpha = out.rasterband(bands + 1)?;
        alpha.write((0, 0), (pw, ph), &mut Buffer::new((pw, ph), m))?;
        alpha.set_color_interpretation(ColorInterpretation::AlphaBand)?;
        Ok::<(), gdal::errors::GdalError>(())
    })();
    r.map_err(|e| werr(gdal_message(e)))?;
    let png_driver = DriverManager::get_driver_by_name("PNG").map_err(|e| werr(gdal_message(e)))?;
    let tmp = temporary_path(png);
    let copy = out
        .create_copy(&png_driver, &tmp, &Default::default())
        .map_err(|e| werr(gdal_message(e)))?;
    drop(copy);
    let _ = std::fs::remove_file(guard::aux_path(&tmp));
    std::fs::rename(&tmp, png).map_err(|e| werr(format!("renaming the preview into place: {e}")))
}
