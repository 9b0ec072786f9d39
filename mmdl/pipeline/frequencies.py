"""Frequency scaling of the 148 GHz maps: tSZ by f(nu)/f(148); cib and radio per source with
correlated spectral indices drawn per source (each non-zero 148 GHz pixel is a source)."""

from __future__ import annotations

import numpy as np

from mmdl.pipeline.seeds import SEED_LAYOUT
from mmdl.sky import apply_flux_cut, draw_spectral_indices, mjy_to_uk, tsz_ratio, uk_to_mjy
from mmdl.sky.spectral_index import scale_source_temperature

REFERENCE_GHZ = 148


def tsz_at(tsz_148: np.ndarray, nu_ghz: int) -> np.ndarray:
    return (tsz_148 * np.float32(tsz_ratio(nu_ghz))).astype(np.float32)


def block_indices(seed: int, component: str, block: int, n_sources: int) -> np.ndarray:
    """Index vectors (n, 5) float32 of the sources of one row block: SeedSequence([seed, code, block])."""
    code = SEED_LAYOUT[f"{component}_index"]
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), code, int(block)]))
    return draw_spectral_indices(n_sources, component, rng, dtype=np.float32)


def sources_at(src_148: np.ndarray, nu_ghz: int, alphas: np.ndarray, pixel_area_sr=None,
               flux_cut_mjy: float | None = None) -> np.ndarray:
    """A 148 GHz source map block [uK_CMB] at ``nu_ghz``; ``alphas`` (n_sources, 5) for its non-zero
    pixels in C order. With ``flux_cut_mjy`` the cut is re-applied at ``nu_ghz``."""
    out = np.zeros_like(src_148, dtype=np.float32)
    mask = src_148 != 0
    out[mask] = scale_source_temperature(src_148[mask], nu_ghz, alphas)
    if flux_cut_mjy is not None and nu_ghz != REFERENCE_GHZ:
        area = np.broadcast_to(pixel_area_sr, out.shape)
        mjy = uk_to_mjy(out, nu_ghz, area)
        out = mjy_to_uk(apply_flux_cut(mjy, flux_cut_mjy), nu_ghz, area).astype(np.float32)
    return out
