"""The tile grid: square tiles of ``tile`` pixels overlapping by ``overlap``, origins every ``stride``."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pixell import enmap

from mmdl.geometry.car import is_fullsky, row_stretch

# How tiles sample CAR rows (a preset's ``tile_extraction``; docs/pipeline.md "Tile extraction"):
# 'exact': x = centre + (k - (tile-1)/2) * stretch, quintic splines both ways, tile columns every
# ``stride`` CAR pixels (the reference's layout: toward the poles a pixel lies in ever more tiles);
# 'sky': the same positions, tile columns every ``stride`` tile pixels on the sky (the same overlap at
# every declination; :func:`tiling_for` with ``columns='sky'``);
# 'reference': the reference code's x-grid (:func:`reference_positions`), cubic spline in, linear out.
TILE_EXTRACTIONS = ("exact", "sky", "reference")
SMOOTH_METHODS = {"exact": ("quintic", "quintic"), "sky": ("quintic", "quintic"),
                  "reference": ("cubic", "linear")}  # (extract, stitch)
COLUMN_LAYOUTS = ("pixels", "sky")


def check_extraction(extraction: str, tiling: Tiling | None = None) -> str:
    """``extraction`` if it is one of ``TILE_EXTRACTIONS`` (and, given ``tiling``, the mode of its
    column layout: 'sky' on a ``columns='sky'`` tiling, the others on a ``'pixels'`` one)."""
    if extraction not in TILE_EXTRACTIONS:
        raise ValueError(f"unknown tile extraction {extraction!r}; valid: {', '.join(TILE_EXTRACTIONS)}")
    if tiling is not None and tiling.columns_layout != column_layout(extraction):
        raise ValueError(f"tile extraction {extraction!r} needs a tiling with columns="
                         f"{column_layout(extraction)!r}; this one has {tiling.columns_layout!r} "
                         f"(tiling_for(..., columns=column_layout(extraction)))")
    return extraction


def column_layout(extraction: str) -> str:
    """The tile-column layout of a tile extraction mode: 'sky' for 'sky', else 'pixels'."""
    return "sky" if extraction == "sky" else "pixels"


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
    steps, counts: (rows,) per band, the largest CAR-pixel spacing of tile-column centres and the
    number of columns (None: ``stride`` and ``cols`` in every band, the 'pixels' layout; on a full
    sky the 'sky' columns are spread evenly, :meth:`col_offsets`); ``cols`` is then the largest
    count.
    """

    shape: tuple[int, int]
    tile: int
    overlap: int
    rows: int
    cols: int
    periodic: bool
    stretch: np.ndarray
    reference_stretch: np.ndarray | None = None
    steps: np.ndarray | None = None
    counts: np.ndarray | None = None

    @property
    def stride(self) -> int:
        return self.tile - self.overlap

    @property
    def columns_layout(self) -> str:
        return "pixels" if self.steps is None else "sky"

    @property
    def n_tiles(self) -> int:
        return self.rows * self.cols if self.counts is None else int(np.sum(self.counts))

    def columns(self, band: int) -> int:
        """Number of tile columns of ``band``."""
        self.check_band(band)
        return self.cols if self.counts is None else int(self.counts[band])

    def col_offsets(self, band: int) -> np.ndarray:
        """(columns,) int64: x of each tile column of ``band`` relative to column 0 [pixels]; on a
        full sky with 'sky' columns, spread evenly round the ring (floor(c nx / columns)), so the
        last column is no closer to the first than the others are to each other."""
        n = self.columns(band)
        if self.steps is not None and self.periodic:
            return np.arange(n, dtype=np.int64) * self.shape[1] // n
        step = self.stride if self.steps is None else int(self.steps[band])
        return step * np.arange(n, dtype=np.int64)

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

    def centres(self, band: int) -> np.ndarray:
        """(columns,) x of each tile column's centre in ``band`` [pixels]."""
        return self.col_offsets(band) + (self.tile - 1) / 2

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
    check_extraction("reference", tiling)
    half = np.atleast_1d(tiling.band_stretch(band, reference=True)[rows])[:, None] * tiling.tile / 2
    xmid = (tiling.stride * np.arange(tiling.cols) + tiling.tile // 2)[None, :]
    grid = np.linspace(np.trunc(xmid - half), np.trunc(xmid + half), tiling.tile, axis=-1)
    return grid.astype(np.float32).astype(np.float64)


def band_positions(tiling: Tiling, band: int, extraction: str = "exact") -> tuple[np.ndarray, np.ndarray]:
    """(base, shift): tile sample x [pixels] = base + shift for (tile row, tile column, tile pixel).

    'exact' and 'sky': base (tile, 1, tile) = (tile-1)/2 + (k - (tile-1)/2) * stretch, shift
    (1, columns, 1) = the tiling's column offsets (whole pixels, so sub-pixel phases repeat in every
    column); 'reference': base = :func:`reference_positions`, shift 0.
    """
    if check_extraction(extraction, tiling) == "reference":
        return reference_positions(tiling, band), np.zeros((1, tiling.cols, 1), np.int64)
    t = tiling.tile
    k = np.arange(t) - (t - 1) / 2
    base = (t - 1) / 2 + k[None, :] * tiling.band_stretch(band)[:, None]
    return base[:, None, :], tiling.col_offsets(band)[None, :, None]


def tiling_for(shape, wcs, tile: int = 128, overlap: int = 20, columns: str = "pixels") -> Tiling:
    """The :class:`Tiling` of a CAR geometry; full-sky geometries wrap in RA.

    The stretch 1/cos(dec) (and the reference's x-scale) is held at its value ``tile`` pixels from
    the pole, i.e. constant within the first and last bands of a full sky (1.07 degrees at 0.5';
    their input is mirrored from the neighbour bands anyway). Unbounded, a tile row there would
    wrap the ring up to ~100 times and cost ~50 times an equatorial band to stitch.

    ``columns`` (``COLUMN_LAYOUTS``): 'pixels' puts tile columns every ``stride`` CAR pixels in
    every band (the reference's layout), so a tile row spanning ``tile * stretch`` pixels shares each
    pixel with ever more tiles toward the poles (about 3 at 70 deg), and the stitched maps are
    averages of that many network outputs there. 'sky' puts them at most floor(stride * s) pixels
    apart, s the band's smallest stretch, spread evenly round a full ring (on a map that does not
    wrap: every floor(stride * s) pixels up to the last pixel); the polar bands take their
    neighbours' layout, which the pole fix mirrors. Tiles then overlap by at least ``overlap`` tile
    pixels and rarely much more at every declination, and the sky takes about 2/pi of the tiles.
    """
    if columns not in COLUMN_LAYOUTS:
        raise ValueError(f"unknown tile-column layout {columns!r}; valid: {', '.join(COLUMN_LAYOUTS)}")
    rows, cols = tile_grid(shape, tile, overlap)
    ny, nx = (int(n) for n in shape[-2:])
    periodic = is_fullsky(shape, wcs)
    if periodic and nx % 2:
        raise ValueError(f"a full-sky map needs an even number of columns; got {nx}")
    dy, dx = abs(wcs.wcs.cdelt[1]), abs(wcs.wcs.cdelt[0])
    cap = min(nx / tile, dy / (dx * np.sin(np.radians((tile + 0.5) * dy))))
    stretch = row_stretch(shape, wcs, cap=cap)
    reference = np.minimum(np.radians(dy) / enmap.pixshapes_cyl((ny, nx), wcs)[1], cap)
    tiling = Tiling((ny, nx), int(tile), int(overlap), rows, cols, periodic, stretch, reference)
    if columns == "pixels":
        return tiling
    stride = tile - overlap
    smallest = np.array([tiling.band_stretch(b).min() for b in range(rows)])
    if rows >= 3 and periodic:  # the pole fix gives the polar bands their neighbours' tiles
        smallest[0], smallest[-1] = smallest[1], smallest[-2]
    steps = np.maximum(np.floor(stride * smallest + 1e-9), stride).astype(np.int64)
    if periodic:  # evenly spread round the ring (Tiling.col_offsets), at most ``steps`` apart
        counts = np.ceil(nx / steps)
    else:  # the last column reaches the last pixel on the band's least stretched row
        counts = 1 + np.ceil(np.maximum(nx - 1 - (tile - 1) / 2 * (1 + smallest), 0) / steps)
    counts = np.maximum(counts.astype(np.int64), 1)
    return Tiling((ny, nx), int(tile), int(overlap), rows, int(counts.max()), periodic, stretch, reference,
                  steps, counts)


def patch_selection(tiling: Tiling, shape, wcs, patch):
    """The tiles and output pixels of an RA/Dec box ``patch`` = (ra0, ra1, dec0, dec1) [deg] on a
    full-sky CAR map: (bands, cols, (y0, y1, xs, x_start)), with one band/tile of margin; ``cols``
    maps each band to its tile columns (int arrays); ``xs`` are the box's columns in the map's own
    order (wrapping in RA), starting at ``x_start``."""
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
    cols = {}
    for b in bands:
        d = np.abs(np.mod(tiling.centres(b)[:, None] - xs[None, :] + nx / 2, nx) - nx / 2).min(axis=1)
        cols[b] = np.flatnonzero(d <= reach)
    return bands, cols, (y0, y1, xs, x_start)
