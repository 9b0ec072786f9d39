"""A model's calibrated corrections as one typed record, read, written and validated here only.

``calibration.npz`` in a model directory holds flat arrays named by this grammar (``comp`` a
network channel of ``mmdl.products``):

==========================  ===============================================  ===================
key                         meaning                                          components
==========================  ===============================================  ===================
``tf2d_<comp>_py``/``_px``  separable 2-D Fourier filter outer(py, px),      smooth fields
                            numpy FFT order, (ny,) and (nx,)
``tf1d_<comp>``             harmonic filter on C_ell, ell = 0..lmax          smooth fields
``pix_<comp>_in``/``_out``  monotone map of the corrected pixel values       ksz, tsz
                            (applied last), increasing ``_in``
``src_<comp>_in``/``_out``  quantile table of 148 GHz pixel fluxes [mJy]     source maps
``src_<comp>_peaks``        0/1: the table applies to collapsed peaks        source maps
``mix_<comp>_alpha``/       kappa mixing X' = X + synth((beta - 1) X_lm +    ksz, tsz
``_beta``                   alpha kappa_lm), ell = 0..lmax; replaces tf1d
``mod_<comp>_alpha``/       source modulation S' = S exp(synth((beta - 1)     source maps, tsz
``_beta``/``_in``/``_out``  delta_lm + alpha kappa_lm)), delta the contrast
                            of S, then the quantile table ``_in`` ->
                            ``_out`` [mJy] and the flux cut; one row per
                            pass: alpha, beta (passes, lmax + 1), in, out
                            (passes, table points); for tsz S = -tSZ,
                            after its pixel table, with no cut
``split_<comp>_levels``/    the reference's pixel fluxes [mJy] in cells of   source maps
``_flux``                   k pixels, to share a gathered cell's flux
                            among its pixels last
                            (``mmdl.sky.sources.split_cells``): quantile
                            levels (points,) in [0, 1] and the quantiles
                            (k_max - 1, points), row k - 2 (NaN: no cells
                            of k pixels); needs source_cells; the flux
                            cut then applies per pixel, after it
``version``                 the grammar's version (absent: 1)
``tile_extraction``         the preset ``tile_extraction`` the corrections
                            were fitted with, 'exact', 'sky' or 'reference'
                            (absent: 'exact', see below)
``source_cells``            0/1: the source maps' fluxes are gathered into   source maps
                            one pixel per tile pixel before their tables
                            (``mmdl.sky.sources.gather_cells``; absent: 0)
``tsz_table_area``          the tSZ modulation's tables are of fluxes per    tsz
                            'pixel' [mJy] (absent) or per 'steradian'
                            [mJy/sr], a surface brightness
==========================  ===============================================  ===================

Missing entries are the identity. The transfer functions undo the tiling's losses, which depend on
how tiles sample the map (``mmdl.geometry.tiles.TILE_EXTRACTIONS``), so a run whose preset names
another ``tile_extraction`` is refused (:meth:`Calibration.check_tile_extraction`). A file without
the key (written before it existed) counts as 'exact': mmdl fitted it on its own sample positions
(with the former cubic-in, linear-out interpolation; recalibrate to fit the quintic one);
:func:`read_cosmikyu_transfer` gives 'reference'. ``mmdl.train.calibrate`` fits them; the corrections stage
(``mmdl.pipeline.corrections``) applies them. Version 2 (this one) applies the pixel tables last
and gives source maps no additive correction; a version-1 calibration with pixel tables or a
mixing of source maps (fitted by mmdl 0.1) is refused: recalibrate it with ``mmdl calibrate``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mmdl.geometry.tiles import TILE_EXTRACTIONS
from mmdl.products import SMOOTH_FIELDS, SOURCE_MAPS

SMOOTH_FOREGROUNDS = tuple(c for c in SMOOTH_FIELDS if c != "kappa")  # kappa is the networks' input
VERSION = 2
_KEY = re.compile(r"^(tf2d|tf1d|pix|src|mix|mod|split)_([a-z]+)"
                  r"(?:_(py|px|in|out|peaks|alpha|beta|levels|flux))?$")
_PARTS = {"tf2d": ("py", "px"), "tf1d": (None,), "pix": ("in", "out"), "src": ("in", "out", "peaks"),
          "mix": ("alpha", "beta"), "mod": ("alpha", "beta", "in", "out"), "split": ("levels", "flux")}
_ALLOWED = {"tf2d": SMOOTH_FIELDS, "tf1d": SMOOTH_FIELDS, "pix": SMOOTH_FOREGROUNDS, "src": SOURCE_MAPS,
            "mix": SMOOTH_FOREGROUNDS, "mod": (*SOURCE_MAPS, "tsz"), "split": SOURCE_MAPS}
_RECALIBRATE = "fitted by mmdl 0.1 (calibration version 1); recalibrate with `mmdl calibrate --model DIR`"
DEFAULT_TILE_EXTRACTION = "exact"  # of a file without the key
TSZ_TABLE_AREAS = ("pixel", "steradian")


@dataclass(frozen=True)
class SourceTable:
    """Pixel fluxes [mJy] at 148 GHz mapped from ``flux_in`` to ``flux_out`` (increasing tables);
    ``peaks``: applied to the network's blobs collapsed to single pixels."""

    flux_in: np.ndarray
    flux_out: np.ndarray
    peaks: bool = False


@dataclass(frozen=True)
class SourceModulation:
    """A source map's positive modulation exp(synth((beta_l - 1) delta_lm + alpha_l kappa_lm)),
    delta its contrast, then the quantile table ``flux_in`` -> ``flux_out`` [mJy at 148 GHz], in
    passes: one row of ``alpha``, ``beta`` (passes, lmax + 1) and of the tables (passes, points)
    each (``mmdl.pipeline.corrections.apply_source_modulation``)."""

    alpha: np.ndarray
    beta: np.ndarray
    flux_in: np.ndarray
    flux_out: np.ndarray


@dataclass(frozen=True)
class CellSplit:
    """The reference sky's pixel fluxes in cells of k pixels (``mmdl.sky.sources.fit_cell_splits``),
    to share a tile pixel's flux among the CAR pixels of its cell: quantile ``levels`` (points,)
    and ``flux`` (k_max - 1, points) [mJy at 148 GHz]."""

    levels: np.ndarray
    flux: np.ndarray


@dataclass(frozen=True)
class Calibration:
    """Per component: ``transfer_2d`` (py, px), ``transfer_1d`` fl, ``pixel_tables`` (in, out),
    ``source_tables`` :class:`SourceTable`, ``mixing`` (alpha, beta), ``modulation``
    :class:`SourceModulation`. Empty: no corrections.
    ``tile_extraction``: the mode they were fitted with (None: any, for an empty calibration).
    ``source_cells``: the source tables apply to fluxes gathered per tile pixel
    (:func:`mmdl.sky.sources.gather_cells`), so that they see the same fluxes at every
    declination; without it a table of CAR-pixel fluxes thins the sources toward the poles.
    ``tsz_table_area``: the unit area of the tSZ modulation's tables (``TSZ_TABLE_AREAS``); per
    CAR pixel (its solid angle falls as cos(dec)) they thinned the decrement toward the poles.
    ``cell_splits``: per source map, a :class:`CellSplit` that shares each gathered cell's flux
    among its pixels last, as the reference does (the counts per CAR pixel)."""

    transfer_2d: dict = field(default_factory=dict)
    transfer_1d: dict = field(default_factory=dict)
    pixel_tables: dict = field(default_factory=dict)
    source_tables: dict = field(default_factory=dict)
    mixing: dict = field(default_factory=dict)
    modulation: dict = field(default_factory=dict)
    cell_splits: dict = field(default_factory=dict)
    version: int = VERSION
    tile_extraction: str | None = None
    source_cells: bool = False
    tsz_table_area: str = "pixel"

    def __post_init__(self):
        if self.tsz_table_area not in TSZ_TABLE_AREAS:
            raise ValueError(f"calibration tsz_table_area {self.tsz_table_area!r}; "
                             f"valid: {', '.join(TSZ_TABLE_AREAS)}")
        if self.source_cells and not self.source_tables:
            raise ValueError("calibration source_cells applies to source tables, and there are none")
        if self.cell_splits and not self.source_cells:
            raise ValueError("calibration cell_splits share gathered cells: they need source_cells")
        if self.tsz_table_area != "pixel" and "tsz" not in self.modulation:
            raise ValueError("calibration tsz_table_area applies to the tSZ modulation, and there is none")
        if self.tile_extraction is not None and self.tile_extraction not in TILE_EXTRACTIONS:
            raise ValueError(f"calibration tile_extraction {self.tile_extraction!r}; "
                             f"valid: {', '.join(TILE_EXTRACTIONS)}")
        if self.tile_extraction is None and self:
            object.__setattr__(self, "tile_extraction", DEFAULT_TILE_EXTRACTION)

    def __bool__(self) -> bool:
        return any((self.transfer_2d, self.transfer_1d, self.pixel_tables, self.source_tables, self.mixing,
                    self.modulation, self.cell_splits))

    def check_tile_extraction(self, preset_mode: str, model: str = "the model") -> None:
        """Refuse (``ValueError``, naming both modes) a run whose preset's ``tile_extraction`` is not
        the one these corrections were fitted with."""
        if self.tile_extraction is not None and preset_mode != self.tile_extraction:
            raise ValueError(
                f"{model}'s calibration was fitted with tile_extraction = {self.tile_extraction!r}, but the "
                f"preset uses tile_extraction = {preset_mode!r}: its transfer functions undo the losses of "
                f"the other sampling. Use a preset with tile_extraction = {self.tile_extraction!r}, or "
                f"recalibrate the model with that preset (`mmdl calibrate --model DIR --preset ...`)")

    def transfer_1d_applies(self, comp: str) -> bool:
        """The 1-D transfer function is used unless a kappa mixing replaces it."""
        return comp in self.transfer_1d and comp not in self.mixing

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The flat arrays of ``calibration.npz`` (the grammar in the module doc)."""
        out = {}
        for comp, (py, px) in self.transfer_2d.items():
            out[f"tf2d_{comp}_py"], out[f"tf2d_{comp}_px"] = py, px
        for comp, fl in self.transfer_1d.items():
            out[f"tf1d_{comp}"] = fl
        for comp, (a, b) in self.pixel_tables.items():
            out[f"pix_{comp}_in"], out[f"pix_{comp}_out"] = a, b
        for comp, t in self.source_tables.items():
            out[f"src_{comp}_in"], out[f"src_{comp}_out"] = t.flux_in, t.flux_out
            out[f"src_{comp}_peaks"] = np.int64(bool(t.peaks))
        for comp, (alpha, beta) in self.mixing.items():
            out[f"mix_{comp}_alpha"], out[f"mix_{comp}_beta"] = alpha, beta
        for comp, mod in self.modulation.items():
            out[f"mod_{comp}_alpha"], out[f"mod_{comp}_beta"] = mod.alpha, mod.beta
            out[f"mod_{comp}_in"], out[f"mod_{comp}_out"] = mod.flux_in, mod.flux_out
        for comp, split in self.cell_splits.items():
            out[f"split_{comp}_levels"], out[f"split_{comp}_flux"] = split.levels, split.flux
        if out:
            out["version"] = np.int64(self.version)
            out["tile_extraction"] = np.str_(self.tile_extraction)
            if self.source_cells:
                out["source_cells"] = np.int64(1)
            if self.tsz_table_area != "pixel":
                out["tsz_table_area"] = np.str_(self.tsz_table_area)
        return out

    def keys(self) -> list[str]:
        return sorted(self.to_arrays())

    @classmethod
    def from_arrays(cls, arrays: dict, source: str = "calibration") -> Calibration:
        """Parse and validate flat arrays; unknown keys, components or incomplete pairs raise
        ``ValueError`` naming ``source`` and the key."""
        groups: dict[tuple[str, str], dict] = {}
        arrays = dict(arrays)
        version = int(arrays.pop("version", 1))
        if version not in (1, VERSION):
            raise ValueError(f"{source}: calibration version {version}; this mmdl reads 1 and {VERSION}")
        mode = str(np.asarray(arrays.pop("tile_extraction", DEFAULT_TILE_EXTRACTION)))
        cells = int(np.asarray(arrays.pop("source_cells", 0)))
        if cells not in (0, 1):
            raise ValueError(f"{source}: source_cells must be 0 or 1; got {cells}")
        tsz_area = str(np.asarray(arrays.pop("tsz_table_area", "pixel")))
        if tsz_area not in TSZ_TABLE_AREAS:
            raise ValueError(f"{source}: tsz_table_area {tsz_area!r}; valid: {', '.join(TSZ_TABLE_AREAS)}")
        if mode not in TILE_EXTRACTIONS:
            raise ValueError(f"{source}: tile_extraction {mode!r}; valid: {', '.join(TILE_EXTRACTIONS)}")
        for key, value in arrays.items():
            m = _KEY.match(key)
            if not m or m.group(3) not in _PARTS[m.group(1)]:
                raise ValueError(f"{source}: unknown calibration key {key!r} (see mmdl.pipeline.calibration)")
            kind, comp, part = m.groups()
            if comp not in _ALLOWED[kind]:
                valid = ", ".join(_ALLOWED[kind])
                old = f"; {_RECALIBRATE}" if version == 1 and kind in ("mix", "pix") else ""
                raise ValueError(f"{source}: {key!r}: {kind} corrections apply to {valid}{old}")
            if version == 1 and kind == "pix":
                raise ValueError(f"{source}: {key!r}: pixel tables were applied first in version 1, "
                                 f"last since version {VERSION}; {_RECALIBRATE}")
            arr = np.asarray(value)
            if kind == "mod":  # one row per pass
                if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 2 or not np.isfinite(arr).all():
                    raise ValueError(f"{source}: {key!r} must be a finite (passes, lmax + 1) or "
                                     f"(passes, points) array; got shape {arr.shape}")
            elif kind == "split":
                dims = 1 if part == "levels" else 2
                if arr.ndim != dims or arr.shape[-1] < 2:
                    shape = "(points,)" if dims == 1 else "(k_max - 1, points)"
                    raise ValueError(f"{source}: {key!r} must be a {shape} array; got shape {arr.shape}")
            elif part != "peaks" and (arr.ndim != 1 or arr.size < 2 or not np.isfinite(arr).all()):
                raise ValueError(f"{source}: {key!r} must be a finite 1-D array; got shape {arr.shape}")
            groups.setdefault((kind, comp), {})[part] = arr
        scalars = ("version", "tile_extraction", "source_cells", "tsz_table_area")
        fields: dict[str, dict] = {name: {} for name in cls.__dataclass_fields__ if name not in scalars}
        for (kind, comp), parts in groups.items():
            need = [p for p in _PARTS[kind] if p != "peaks"]
            missing = [p for p in need if p not in parts]
            if missing:
                raise ValueError(f"{source}: {kind}_{comp} lacks {', '.join(f'_{p}' for p in missing)}")
            if kind == "tf2d":
                fields["transfer_2d"][comp] = (parts["py"], parts["px"])
            elif kind == "tf1d":
                fields["transfer_1d"][comp] = parts[None]
            elif kind == "pix":
                fields["pixel_tables"][comp] = (parts["in"], parts["out"])
            elif kind == "src":
                peaks = bool(int(parts["peaks"])) if "peaks" in parts else False
                fields["source_tables"][comp] = SourceTable(parts["in"], parts["out"], peaks)
            elif kind == "mix":
                fields["mixing"][comp] = (parts["alpha"], parts["beta"])
            elif kind == "split":
                fields["cell_splits"][comp] = CellSplit(parts["levels"], parts["flux"])
            else:
                fields["modulation"][comp] = SourceModulation(parts["alpha"], parts["beta"], parts["in"],
                                                              parts["out"])
        for comp, (table_in, _) in fields["pixel_tables"].items():
            if np.any(np.diff(table_in) < 0):
                raise ValueError(f"{source}: pix_{comp}_in must be increasing")
        for comp, mod in fields["modulation"].items():
            if np.any(np.diff(mod.flux_in, axis=1) < 0):
                raise ValueError(f"{source}: mod_{comp}_in must be increasing")
            if np.any(np.diff(mod.flux_out, axis=1) < 0) or np.any(mod.flux_out < 0):
                raise ValueError(f"{source}: mod_{comp}_out must be non-negative and non-decreasing "
                                 f"(fluxes of a positive field)")
            if mod.alpha.shape != mod.beta.shape or mod.flux_in.shape != mod.flux_out.shape \
                    or len(mod.flux_in) != len(mod.alpha):
                raise ValueError(f"{source}: mod_{comp} arrays differ in their number of passes or shape")
            if comp in SOURCE_MAPS and comp not in fields["source_tables"]:
                raise ValueError(f"{source}: mod_{comp} needs the quantile table src_{comp}")
            if comp == "tsz" and comp not in fields["pixel_tables"]:
                raise ValueError(f"{source}: mod_tsz needs the pixel table pix_tsz")
        for comp, split in fields["cell_splits"].items():
            finite = np.isfinite(split.flux)
            levels = np.asarray(split.levels)
            if levels.ndim != 1 or split.flux.shape[1:] != levels.shape or levels[0] != 0 or levels[-1] != 1 \
                    or np.any(np.diff(levels) <= 0) or not (finite.all(1) | ~finite.any(1)).all() \
                    or np.any(np.diff(np.where(finite, split.flux, 0), axis=1) < 0) or np.any(split.flux < 0):
                raise ValueError(f"{source}: split_{comp}: levels (points,) increasing from 0 to 1 and flux "
                                 f"(k_max - 1, points) >= 0, non-decreasing along each row (or all NaN); "
                                 f"got shapes {levels.shape}, {split.flux.shape}")
            if not cells:
                raise ValueError(f"{source}: split_{comp} shares gathered cells: it needs source_cells")
        if cells and not fields["source_tables"]:
            raise ValueError(f"{source}: source_cells applies to source tables, and there are none")
        if tsz_area != "pixel" and "tsz" not in fields["modulation"]:
            raise ValueError(f"{source}: tsz_table_area applies to the tSZ modulation, "
                             f"and there is none")
        return cls(**fields, version=version, tile_extraction=mode if arrays else None,
                   source_cells=bool(cells),
                   tsz_table_area=tsz_area)

    @classmethod
    def coerce(cls, value) -> Calibration:
        """A :class:`Calibration` from itself, flat arrays, or None (empty)."""
        if value is None:
            return cls()
        return value if isinstance(value, Calibration) else cls.from_arrays(value)

    @classmethod
    def read(cls, path) -> Calibration:
        with np.load(path, allow_pickle=False) as f:
            return cls.from_arrays({k: np.asarray(f[k]) for k in f.files}, source=str(path))

    def write(self, path) -> Path:
        np.savez_compressed(path, **self.to_arrays())
        return Path(path)


def read_cosmikyu_transfer(path_1d=None, path_2d=None) -> Calibration:
    """The transfer functions of the reference files ``033021_mlsims_transf_1dspec_final.npz`` and
    ``..._2dspec_final.npz`` (the latter stores pickled dicts: read only a copy you trust), fitted on
    the reference's tiling: ``tile_extraction`` 'reference'."""
    tf1d, tf2d = {}, {}
    if path_1d:
        with np.load(path_1d, allow_pickle=False) as f:
            for comp in SMOOTH_FIELDS:
                tf1d[comp] = np.asarray(f[comp], dtype=np.float64)
    if path_2d:
        with np.load(path_2d, allow_pickle=True) as f:
            for comp in SMOOTH_FIELDS:
                d = f[comp].item()
                tf2d[comp] = (np.asarray(d["py"], np.float64), np.asarray(d["px"], np.float64))
    return Calibration(transfer_2d=tf2d, transfer_1d=tf1d, tile_extraction="reference")
