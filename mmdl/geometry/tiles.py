"""The tile grid: square tiles of ``tile`` pixels overlapping by ``overlap``, origins every ``stride``."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pixell import enmap

from mmdl.geometry.car import is_fullsky, row_stretch

# How tiles sample CAR rows (a preset's ``tile_extraction``; docs/pipeline.md "Tile extraction"):
# 'exact': x = centre + (k - (tile-1)/2) * stretch, quintic splines both ways (uniform in declination);
# 'reference': the reference code's x-grid (:func:`reference_positions`), cubic spline in, linear out.
TILE_EXTRACTIONS = ("exact", "reference")
SMOOTH_METHODS = {"exact": ("quintic", "quintic"), "reference": ("cubic", "linear")}  # (extract, stitch)


def check_extraction(extraction: str) -> str:
    if extraction not in TILE_EXTRACTIONS:
        raise ValueError(f"unknown tile extraction {extraction!r}; valid: {', '.join(TILE_EXTRACTIONS)}")
    return extraction


def tile_grid(shape, tile: int = 128, overlap: int = 20) -> tuple[int, int]:
    """(rows, cols) of the tile grid covering a CAR map of ``shape``: ceil((n - overlap) / stride).

    0.5 arcmin full sky (21600, 43200) with 128-pixel tiles and 20-pixel overlap: (200, 400).
    """
    ny, nx = (int(n) for n in shape[-2:])
    if not (isinstance(tile, int | np.integer) and isinstance(overlap, int | np.integer)):
        raise ValueError(f"tile and overlap must be integers; got {tile!r}, {overlap!r}")  # noqa: TRY004 -- bad input
    if tile <= 0 or overlap < 0 or 2 * overlap >= tile:
        raise ValueError(f"need 0 <= overlap < tile / 2; got tile={tile}, overlap={overlap}")
    if tile > ny or tile > nx:
        raise ValueError(f"a {tile}-pixel tile does not fit a map of shape ({ny}, {nx})")
    stride = tile - overlap
    return math.ceil((ny - overlap) / stride), math.ceil((nx - overlap) / stride)


def taper_profile(tile: int, width: int) -> np.ndarray:
    """1-D cosine taper (tile,): 0.5 (1 - cos(pi (i + 1/2) / width)) over ``width`` pixels at each edge.

    Sampled at pixel centres, so it has no zeros, and two tiles overlapping by ``width`` sum to 1.
    """
    w = np.ones(tile)
    if width > 0:
        ramp = 0.5 * (1 - np.cos(np.pi * (np.arange(width) + 0.5) / width))
        w[:width] = ramp
        w[tile - width:] = ramp[::-1]
    return w


def row_targets(s: float, tile: int) -> tuple[np.ndarray, np.ndarray]:
    """CAR pixels spanned by a tile row of stretch ``s`` in tile column 0, and their position u
    in tile pixels (0..tile-1). Column c's pixels are shifted by ``stride * c``."""
    p0 = (tile - 1) / 2 * (1 - s)  # x of sample 0 of tile column 0
    m0 = int(np.ceil(p0 - 1e-9))
    m1 = int(np.floor(p0 + (tile - 1) * s + 1e-9))
    targets = np.arange(m0, m1 + 1)
    return targets, np.clip((targets - p0) / s, 0, tile - 1)


@dataclass(frozen=True)
class Tiling:
    """Tile layout on one CAR geometry.

    shape: (ny, nx) of the map; rows, cols: grid size; stride = tile - overlap; periodic: the map wraps
    in RA (full sky); stretch: (ny,) x-step between tile samples on each CAR row [pixels];
    reference_stretch: (ny,) the reference code's x-scale, row height / pixell's pixel width
    (``enmap.pixshapemap``: 1 + 9e-10 times stretch at 0.5'), for its positions (None: ``stretch``).
    Tile (r, c), row j, column k samples CAR row ``stride*r + j`` at
    x = ``centre(c) + (k - (tile-1)/2) * stretch``.
    """

    shape: tuple[int, int]
    tile: int
    overlap: int
    rows: int
    cols: int
    periodic: bool
    stretch: np.ndarray
    reference_stretch: np.ndarray | None = None

    @property
    def stride(self) -> int:
        return self.tile - self.overlap

    @property
    def n_tiles(self) -> int:
        return self.rows * self.cols

    def band_rows(self, band: int) -> np.ndarray:
        """CAR row indices covered by ``band`` (may run past the map edge on the last band)."""
        self.check_band(band)
        return self.stride * band + np.arange(self.tile)

    def band_stretch(self, band: int, reference: bool = False) -> np.ndarray:
        """(tile,) stretch (``reference``: reference_stretch) of each row of ``band``; rows past the
        map edge mirror the edge rows."""
        rows = self.band_rows(band)
        ny = self.shape[0]
        rows = np.where(rows >= ny, 2 * ny - 1 - rows, rows)
        stretch = self.reference_stretch if reference and self.reference_stretch is not None else self.stretch
        return stretch[rows]

    def centres(self) -> np.ndarray:
        """(cols,) x of each tile column's centre [pixels]."""
        return self.stride * np.arange(self.cols) + (self.tile - 1) / 2

    def check_band(self, band: int) -> None:
        if not 0 <= band < self.rows:
            raise ValueError(f"band {band} outside the tile grid (0..{self.rows - 1})")

    def taper(self) -> np.ndarray:
        return taper_profile(self.tile, self.overlap)


def reference_positions(tiling: Tiling, band: int, rows=slice(None)) -> np.ndarray:
    """(tile, cols, tile) x [pixels] of the reference code's tile samples (dwhan89/cosmikyu
    ``SehgalNetworkFullSky._generate_xgrid_info``, as written before its commit cbd1eaf): row j of
    tile column c spans ``linspace(int(xmid - w), int(xmid + w), tile)`` with xmid = stride c + tile // 2
    and w = reference_stretch * tile / 2 (``int`` truncates toward zero), held in float32 as its grid
    file is.
    Steps are (2w + 1) / (tile - 1) or 2w / (tile - 1) rounded: 129/127 pixel at the equator.
    ``rows``: the tile rows wanted (an index or slice of the first axis)."""
    half = np.atleast_1d(tiling.band_stretch(band, reference=True)[rows])[:, None] * tiling.tile / 2
    xmid = (tiling.stride * np.arange(tiling.cols) + tiling.tile // 2)[None, :]
    grid = np.linspace(np.trunc(xmid - half), np.trunc(xmid + half), tiling.tile, axis=-1)
    return grid.astype(np.float32).astype(np.float64)


def band_positions(tiling: Tiling, band: int, extraction: str = "exact") -> tuple[np.ndarray, np.ndarray]:
    """(base, shift): tile sample x [pixels] = base + shift for (tile row, tile column, tile pixel).

    'exact': base (tile, 1, tile) = (tile-1)/2 + (k - (tile-1)/2) * stretch, shift (1, cols, 1) =
    stride * c (whole pixels, so sub-pixel phases repeat in every column); 'reference':
    base = :func:`reference_positions`, shift 0.
    """
    if check_extraction(extraction) == "reference":
        return reference_positions(tiling, band), np.zeros((1, tiling.cols, 1), np.int64)
    t = tiling.tile
    k = np.arange(t) - (t - 1) / 2
    base = (t - 1) / 2 + k[None, :] * tiling.band_stretch(band)[:, None]
    return base[:, None, :], (tiling.stride * np.arange(tiling.cols))[None, :, None]


def tiling_for(shape, wcs, tile: int = 128, overlap: int = 20) -> Tiling:
    """The :class:`Tiling` of a CAR geometry; full-sky geometries wrap in RA.

    The stretch 1/cos(dec) (and the reference's x-scale) is held at its value ``tile`` pixels from
    the pole, i.e. constant within the first and last bands of a full sky (1.07 degrees at 0.5';
    their input is mirrored from the neighbour bands anyway). Unbounded, a tile row there would
    wrap the ring up to ~100 times and cost ~50 times an equatorial band to stitch.
    """
    rows, cols = tile_grid(shape, tile, overlap)
    ny, nx = (int(n) for n in shape[-2:])
    periodic = is_fullsky(shape, wcs)
    if periodic and nx % 2:
        raise ValueError(f"a full-sky map needs an even number of columns; got {nx}")
    dy, dx = abs(wcs.wcs.cdelt[1]), abs(wcs.wcs.cdelt[0])
    cap = min(nx / tile, dy / (dx * np.sin(np.radians((tile + 0.5) * dy))))
    stretch = row_stretch(shape, wcs, cap=cap)
    reference = np.minimum(np.radians(dy) / enmap.pixshapes_cyl((ny, nx), wcs)[1], cap)
    return Tiling((ny, nx), int(tile), int(overlap), rows, cols, periodic, stretch, reference)


def patch_selection(tiling: Tiling, shape, wcs, patch):
    """The tiles and output pixels of an RA/Dec box ``patch`` = (ra0, ra1, dec0, dec1) [deg] on a
    full-sky CAR map: (bands, cols, (y0, y1, xs, x_start)), with one band/tile of margin; ``xs``
    are the box's columns in the map's own order (wrapping in RA), starting at ``x_start``."""
    ra0, ra1, dec0, dec1 = patch
    if not (-90 <= dec0 < dec1 <= 90):
        raise ValueError(f"patch declinations must satisfy -90 <= dec0 < dec1 <= 90; got {dec0}, {dec1}")
    ny, nx = shape
    ys = enmap.sky2pix(shape, wcs, np.radians([[dec0, dec1], [ra0, ra0]]))[0]
    y0 = int(np.clip(np.ceil(min(ys) - 0.5), 0, ny - 1))
    y1 = int(np.clip(np.floor(max(ys) + 0.5), 0, ny - 1)) + 1
    xa = enmap.sky2pix(shape, wcs, np.radians([[0.0, 0.0], [ra0, ra1]]))[1]
    width = round(np.mod(ra1 - ra0, 360.0) / abs(wcs.wcs.cdelt[0]))
    x_start = int(np.round(xa[1] if wcs.wcs.cdelt[0] < 0 else xa[0]))  # columns in the map's own order
    xs = np.mod(x_start + np.arange(width + 1), nx)
    s = tiling.stride
    b_lo = max((y0 - tiling.tile) // s, 0)
    b_hi = min(y1 // s + 1, tiling.rows - 1)
    bands = list(range(b_lo, b_hi + 1))
    smax = tiling.stretch[max(y0 - tiling.tile, 0):min(y1 + tiling.tile, ny)].max()
    reach = (tiling.tile - 1) / 2 * smax + tiling.tile * smax
    centres = tiling.centres()
    d = np.abs(np.mod(centres[:, None] - xs[None, :] + nx / 2, nx) - nx / 2).min(axis=1)
    cols = np.flatnonzero(d <= reach)
    return bands, cols, (y0, y1, xs, x_start)
