//! Quick-look PNGs of finished outputs (`render --preview PNG --preview-size N`): the COG is
//! read back at reduced size (GDAL uses its AVERAGE overviews), its mask becomes the PNG's
//! alpha, and the PNG is written under a temporary name and renamed into place.

use std::path::{Path, PathBuf};

use gdal::raster::{Buffer, ColorInterpretation, ResampleAlg};
use gdal::{Dataset, DriverManager};

use super::gdal_message;
use crate::error::{Error, Result};

/// Writes a PNG of at most `max_size` cells on its longer side from the 8-bit raster `src`.
pub fn write_preview(src: &Path, png: &Path, max_size: usize) -> Result<()> {
    let werr = |message: String| Error::Write {
        path: png.to_path_buf(),
        message,
    };
    let ds = Dataset::open(src).map_err(|e| werr(gdal_message(e)))?;
    let (w, h) = ds.raster_size();
    let scale = (max_size.max(1) as f64 / w.max(h) as f64).min(1.0);
    let (pw, ph) = (
        ((w as f64 * scale).round() as usize).max(1),
        ((h as f64 * scale).round() as usize).max(1),
    );
    let bands = ds.raster_count();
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
    let tmp = {
        let mut s = png.as_os_str().to_owned();
        s.push(".partial.png");
        PathBuf::from(s)
    };
    let copy = out
        .create_copy(&png_driver, &tmp, &Default::default())
        .map_err(|e| werr(gdal_message(e)))?;
    drop(copy);
    let _ = std::fs::remove_file({
        let mut s = tmp.as_os_str().to_owned();
        s.push(".aux.xml");
        PathBuf::from(s)
    });
    std::fs::rename(&tmp, png).map_err(|e| werr(format!("renaming the preview into place: {e}")))
}
