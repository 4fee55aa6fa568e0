"""Terrain elevation for the radar altimeter: flat, or a grid file with bilinear
interpolation. Grid format: ESRI ASCII grid (docs/terrain.md) with x = longitude and
y = latitude in degrees, elevation in metres above the WGS-84 ellipsoid."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import configschema


class FlatTerrain:
    """Flat ground at ``elevation_m`` (ellipsoidal, m)."""

    def __init__(self, elevation_m: float = 0.0):
        self.elevation_m_ = float(elevation_m)

    def elevation_m(self, lat_rad, lon_rad):
        """Ground height (m) at the points."""
        return np.full(np.shape(lat_rad), self.elevation_m_)

    def gradient_ne(self, lat_rad, lon_rad):
        """d(elevation)/d(north, east) (dimensionless slope), shape (..., 2)."""
        return np.zeros(np.shape(lat_rad) + (2,))


class GridTerrain:
    """Elevation grid; rows from north to south as in the ESRI ASCII format."""

    def __init__(self, lat0_deg, lon0_deg, cell_deg, elevation_m):
        self.lat0_rad = np.radians(lat0_deg)        # south-west corner of the lower-left cell
        self.lon0_rad = np.radians(lon0_deg)
        self.cell_rad = np.radians(cell_deg)
        self.z = np.asarray(elevation_m, dtype=float)[::-1]   # row 0 = southernmost

    @classmethod
    def from_esri_ascii(cls, path) -> "GridTerrain":
        """Read an ESRI ASCII grid (ncols, nrows, xllcorner, yllcorner, cellsize,
        optional NODATA_value, then nrows lines of ncols values, north first)."""
        text = Path(path).read_text().split()
        header, i = {}, 0
        while text[i].lower() in ("ncols", "nrows", "xllcorner", "yllcorner", "cellsize",
                                  "nodata_value", "xllcenter", "yllcenter"):
            header[text[i].lower()] = float(text[i + 1])
            i += 2
        for key in ("ncols", "nrows", "cellsize"):
            if key not in header:
                raise configschema.ConfigError(f"{path}: terrain grid header lacks '{key}'")
        nr, nc = int(header["nrows"]), int(header["ncols"])
        values = np.array(text[i:], dtype=float)
        if values.size != nr * nc:
            raise configschema.ConfigError(
                f"{path}: terrain grid has {values.size} values, header says {nr} x {nc}")
        z = values.reshape(nr, nc)
        if "nodata_value" in header and np.any(z == header["nodata_value"]):
            raise configschema.ConfigError(f"{path}: terrain grid has NODATA cells")
        half = 0.5 * header["cellsize"]
        x0 = header.get("xllcorner", header.get("xllcenter", 0.0) - half) + half
        y0 = header.get("yllcorner", header.get("yllcenter", 0.0) - half) + half
        return cls(y0, x0, header["cellsize"], z)          # grid of cell centres

    def _index(self, lat_rad, lon_rad):
        u = (np.asarray(lon_rad) - self.lon0_rad) / self.cell_rad
        v = (np.asarray(lat_rad) - self.lat0_rad) / self.cell_rad
        nr, nc = self.z.shape
        i = np.clip(np.floor(v).astype(int), 0, nr - 2)
        j = np.clip(np.floor(u).astype(int), 0, nc - 2)
        return i, j, np.clip(v - i, 0.0, 1.0), np.clip(u - j, 0.0, 1.0)

    def elevation_m(self, lat_rad, lon_rad):
        """Bilinear elevation (m); clamped to the grid's edge outside it."""
        i, j, fv, fu = self._index(lat_rad, lon_rad)
        z = self.z
        return ((1 - fv) * ((1 - fu) * z[i, j] + fu * z[i, j + 1])
                + fv * ((1 - fu) * z[i + 1, j] + fu * z[i + 1, j + 1]))

    def gradient_ne(self, lat_rad, lon_rad):
        """Slope d(elevation)/d(north, east) of the bilinear surface (dimensionless)."""
        from ..nav import earth
        i, j, fv, fu = self._index(lat_rad, lon_rad)
        z = self.z
        dz_dv = (1 - fu) * (z[i + 1, j] - z[i, j]) + fu * (z[i + 1, j + 1] - z[i, j + 1])
        dz_du = (1 - fv) * (z[i, j + 1] - z[i, j]) + fv * (z[i + 1, j + 1] - z[i + 1, j])
        r_n, r_e = earth.radii_m(lat_rad)
        north_m = self.cell_rad * r_n
        east_m = self.cell_rad * r_e * np.cos(lat_rad)
        return np.stack([dz_dv / north_m, dz_du / east_m], axis=-1)
