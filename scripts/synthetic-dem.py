#!/usr/bin/env python3
"""synthetic-dem.py N PATH: the benches' synthetic N x N float32 DEM (the formula of
scripts/bench-radius.sh: periodic relief with a fine ripple, 10 m cells, EPSG:32631), written
as a tiled DEFLATE GeoTIFF (BigTIFF when needed) in strips of 1024 rows."""
import sys

import numpy as np
from osgeo import gdal, osr

n, path = int(sys.argv[1]), sys.argv[2]
d = gdal.GetDriverByName('GTiff').Create(path, n, n, 1, gdal.GDT_Float32,
                                         ['TILED=YES', 'COMPRESS=DEFLATE', 'BIGTIFF=IF_SAFER'])
d.SetGeoTransform([500000, 10, 0, 5000000, 0, -10])
s = osr.SpatialReference()
s.ImportFromEPSG(32631)
d.SetProjection(s.ExportToWkt())
band = d.GetRasterBand(1)
step = 1024
for r0 in range(0, n, step):
    h = min(step, n - r0)
    y, x = np.mgrid[r0:r0 + h, 0:n].astype(np.float64)
    z = (800 + 300 * np.sin(x / 97.0) * np.cos(y / 131.0) + 120 * np.sin((x + 2 * y) / 37.0)
         + 40 * np.cos((3 * x - y) / 13.0) + 0.5 * ((x * 7 + y * 13) % 17))
    band.WriteArray(z.astype(np.float32), 0, r0)
d = None
