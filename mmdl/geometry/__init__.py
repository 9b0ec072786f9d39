"""CAR geometries and the tile engine: cut a CAR map into stretched tiles band by band, stitch tiles back.

A *band* is one row of the tile grid (``tile`` CAR rows starting at ``stride * band``); it is the unit
of work of extraction, inference and stitching, so memory is bounded by a band, not by the sky.
"""

from mmdl.geometry.car import (
    check_map,
    col_ra,
    fullsky_geometry,
    is_fullsky,
    patch_geometry,
    row_dec,
    row_pixel_area,
    row_stretch,
)
from mmdl.geometry.extract import extract_band
from mmdl.geometry.stitch import stitch_band, stitch_bands, stitch_map
from mmdl.geometry.tiles import Tiling, patch_selection, taper_profile, tile_grid, tiling_for

__all__ = [
    "Tiling",
    "check_map",
    "col_ra",
    "extract_band",
    "fullsky_geometry",
    "is_fullsky",
    "patch_geometry",
    "patch_selection",
    "row_dec",
    "row_pixel_area",
    "row_stretch",
    "stitch_band",
    "stitch_bands",
    "stitch_map",
    "taper_profile",
    "tile_grid",
    "tiling_for",
]
