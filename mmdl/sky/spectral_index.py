"""Spectral indices of CIB and radio sources and the scaling of 148 GHz fluxes to other frequencies.

Each source gets an index vector alpha = (alpha_30, alpha_90, alpha_219, alpha_277, alpha_350); its
flux at nu is S_148 (nu / 148)^alpha_nu. Two ways to draw it (a preset's ``spectral_index_mode``):

- ``full``: from the tabulated multivariate normal, full covariance, independently per source;
- ``reference``: as the reference code: one standard normal z per source, reused at every frequency,
  alpha_nu = mean_nu + sqrt(cov_nu,nu) z (the diagonal only; the frequencies perfectly correlated).

The draws of one realization are keyed by *index block*, a fixed tile of the map grid (a group's
``derivation`` record names its shape; the store chunk for groups written before sub-chunk blocks):
the sources of block ``block`` (its index in the grid of index blocks, (row, column) for CAR,
(pixel block,) for HEALPix) of component ``c`` take their indices, in C order of their pixels inside
the block, from ``SeedSequence([seed, INDEX_SEED_CODES[c], *block])`` (``block_rng``), so any block
of a scaled map is computed alone, by the products stage or by a reader, with the same numbers.

The tables (a preset's ``spectral_index_tables``): "mmdl" = ``mmdl/data/spectral_indices.json``,
"reference" = the reference code's ``cib_spectra_indexv3.npz`` and ``radio_spectra_indexv2.npz``
(``mmdl/data/reference``).
"""

from __future__ import annotations

import functools
import json
from importlib import resources

import numpy as np

from mmdl.products import REFERENCE_FREQUENCY_GHZ, SOURCE_MAPS
from mmdl.sky.spectra import data_file
from mmdl.sky.units import jysr_to_uk, uk_to_jysr

_TABLE = json.loads(resources.files("mmdl.data").joinpath("spectral_indices.json").read_text())
SPECTRAL_INDEX_FREQUENCIES_GHZ: tuple[int, ...] = tuple(_TABLE["frequencies_ghz"])
SPECTRAL_INDEX_MODES = ("full", "reference")
INDEX_SEED_CODES = {"cib": 3, "radio": 4}
"""component -> second entry of the SeedSequence entropy of its per-block index draws."""
# the file each table choice reads per component, by its name under mmdl/data
SPECTRAL_INDEX_FILES = {
    "mmdl": {"cib": "spectral_indices.json", "radio": "spectral_indices.json"},
    "reference": {"cib": "reference/cib_spectra_indexv3.npz", "radio": "reference/radio_spectra_indexv2.npz"},
}


def spectral_index_table(component: str, tables: str = "mmdl") -> tuple[np.ndarray, np.ndarray]:
    """(mean (5,), covariance (5, 5)) of the spectral index of ``component`` ('cib' or 'radio') from
    the ``tables`` ("mmdl" or "reference")."""
    if component not in SOURCE_MAPS:
        raise ValueError(f"no spectral-index table for {component!r}; valid: {', '.join(SOURCE_MAPS)}")
    if tables not in SPECTRAL_INDEX_FILES:
        raise ValueError(f"spectral_index_tables = {tables!r}; valid: {', '.join(SPECTRAL_INDEX_FILES)}")
    if tables == "reference":
        mean, cov = _reference_table(component)
        return mean.copy(), cov.copy()
    t = _TABLE[component]
    return np.array(t["mean"], dtype=float), np.array(t["cov"], dtype=float)


@functools.lru_cache(maxsize=2)
def _reference_table(component: str) -> tuple[np.ndarray, np.ndarray]:
    return read_cosmikyu_spectral_index(data_file(SPECTRAL_INDEX_FILES["reference"][component]))


def read_cosmikyu_spectral_index(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a reference-code table (``cib_spectra_indexv3.npz``, ``radio_spectra_indexv2.npz``):
    (mean, cov)."""
    with np.load(path, allow_pickle=False) as f:
        mean, cov = np.asarray(f["mean"], float), np.asarray(f["cov"], float)
    if mean.shape != (5,) or cov.shape != (5, 5):
        raise ValueError(f"{path}: expected mean (5,) and cov (5, 5), got {mean.shape} and {cov.shape}")
    return mean, cov


def draw_spectral_indices(n_sources: int, component: str, rng: np.random.Generator,
                          mean=None, cov=None, dtype=np.float64, mode: str = "full") -> np.ndarray:
    """Draw (n_sources, 5) index vectors, columns in ``SPECTRAL_INDEX_FREQUENCIES_GHZ`` order, from
    ``mean`` and ``cov`` (default: the "mmdl" table of ``component``) by ``mode`` (``full``: the
    covariance; ``reference``: one normal per source and the diagonal). ``dtype`` float32 draws twice
    as fast (the pipeline's choice), float64 is the default."""
    if mode not in SPECTRAL_INDEX_MODES:
        raise ValueError(f"spectral_index_mode = {mode!r}; valid: {', '.join(SPECTRAL_INDEX_MODES)}")
    if mean is None or cov is None:
        mean, cov = spectral_index_table(component)
    if mode == "reference":
        sigma = np.sqrt(np.diag(np.asarray(cov, float))).astype(dtype)
        z = rng.standard_normal((int(n_sources), 1), dtype=dtype)
        return np.asarray(mean, dtype) + z * sigma
    chol = np.linalg.cholesky(np.asarray(cov, float)).astype(dtype)
    z = rng.standard_normal((int(n_sources), len(mean)), dtype=dtype)
    return np.asarray(mean, dtype) + z @ chol.T


def block_rng(seed: int, component: str, block) -> np.random.Generator:
    """The generator of the spectral indices of ``component``'s sources in index block ``block``
    (tuple of block-grid indices) of realization ``seed``."""
    if component not in INDEX_SEED_CODES:
        raise ValueError(f"no spectral-index draws for {component!r}; valid: {', '.join(INDEX_SEED_CODES)}")
    if int(seed) < 0:
        raise ValueError(f"seeds are non-negative integers; got {seed}")
    entropy = [int(seed), INDEX_SEED_CODES[component], *(int(c) for c in block)]
    return np.random.default_rng(np.random.SeedSequence(entropy))


def _block_normals(rng: np.random.Generator, n_sources: int, mode: str, columns: int) -> np.ndarray:
    """The standard normals of one index block, float32, one row per index column: ``full`` draws row k
    (the k-th column's own normal of every source, in C order) after rows 0..k-1, so the first k+1
    rows are the same however many are drawn; ``reference`` draws one row, reused by every column."""
    if mode not in SPECTRAL_INDEX_MODES:
        raise ValueError(f"spectral_index_mode = {mode!r}; valid: {', '.join(SPECTRAL_INDEX_MODES)}")
    return rng.standard_normal((1 if mode == "reference" else columns, int(n_sources)), dtype=np.float32)


def _index_column(z: np.ndarray, k: int, mean, cov, mode: str) -> np.ndarray:
    """Column ``k`` (float32) of the index vectors from the block normals ``z``: mean_k + sigma_k z_0
    (``reference``), or mean_k + sum_{j<=k} L_kj z_j, summed in j order (``full``; L the lower
    Cholesky factor of ``cov``, so column k needs rows 0..k only)."""
    if mode == "reference":
        sigma = np.float32(np.sqrt(np.asarray(cov, float)[k, k]))
        return np.float32(mean[k]) + z[0] * sigma
    chol = np.linalg.cholesky(np.asarray(cov, float)).astype(np.float32)
    alpha = np.full(z.shape[1], np.float32(mean[k]), np.float32)
    for j in range(k + 1):
        alpha += z[j] * chol[k, j]
    return alpha


def block_indices(seed: int, component: str, block, n_sources: int, tables: str = "mmdl",
                  mode: str = "full") -> np.ndarray:
    """Index vectors (n_sources, 5) float32 of the sources of one index block (``block_rng``), from
    the ``tables`` ("mmdl" or "reference") by ``mode`` ("full": the covariance; "reference": one
    normal per source and the diagonal); column k equals :func:`block_index_at` of its frequency."""
    mean, cov = spectral_index_table(component, tables)
    z = _block_normals(block_rng(seed, component, block), n_sources, mode, len(mean))
    return np.stack([_index_column(z, k, mean, cov, mode) for k in range(len(mean))], axis=1)


def block_index_at(seed: int, component: str, block, n_sources: int, nu_ghz: int, tables: str = "mmdl",
                   mode: str = "full") -> np.ndarray:
    """The indices (n_sources,) float32 at ``nu_ghz`` of the sources of one index block, bit-equal to
    that column of :func:`block_indices`, drawing only the normals that column needs."""
    mean, cov = spectral_index_table(component, tables)
    k = index_column(nu_ghz)
    z = _block_normals(block_rng(seed, component, block), n_sources, mode, k + 1)
    return _index_column(z, k, mean, cov, mode)


def index_column(nu_ghz: float) -> int:
    """Column of ``nu_ghz`` in an index vector; ``ValueError`` for frequencies without a table entry."""
    try:
        return SPECTRAL_INDEX_FREQUENCIES_GHZ.index(int(nu_ghz))
    except ValueError:
        raise ValueError(
            f"no spectral index for {nu_ghz} GHz; tabulated: {list(SPECTRAL_INDEX_FREQUENCIES_GHZ)}"
        ) from None


def scale_source_flux(flux_148, nu_ghz: float, alphas: np.ndarray):
    """Flux at ``nu_ghz`` of sources with ``flux_148`` (any flux unit) and index vectors ``alphas`` (n, 5)
    (or (n,): their indices at ``nu_ghz``).

    At the reference frequency (148 GHz) the flux is returned unchanged. Computed in the input's
    precision (float32 stays float32).
    """
    flux = np.asarray(flux_148)
    flux = flux.astype(np.result_type(flux.dtype, np.float32), copy=False)
    if int(nu_ghz) == REFERENCE_FREQUENCY_GHZ:
        return flux.copy()
    alphas = np.asarray(alphas)
    alpha = alphas if alphas.ndim == 1 else alphas[..., index_column(nu_ghz)]
    return flux * np.exp(alpha * alpha.dtype.type(np.log(nu_ghz / REFERENCE_FREQUENCY_GHZ)))


def scale_source_temperature(temp_148_uk, nu_ghz: float, alphas: np.ndarray):
    """Source pixel values in uK_CMB at 148 GHz -> uK_CMB at ``nu_ghz`` via Jy/sr and (nu/148)^alpha."""
    t = np.asarray(temp_148_uk)
    t = t.astype(np.result_type(t.dtype, np.float32), copy=False)
    jysr = t * t.dtype.type(uk_to_jysr(REFERENCE_FREQUENCY_GHZ))
    return scale_source_flux(jysr, nu_ghz, alphas) * jysr.dtype.type(jysr_to_uk(nu_ghz))
