"""Presets: small TOML files of the values that define a realization; recorded in every product."""

from __future__ import annotations

import tomllib
from dataclasses import MISSING, asdict, dataclass
from importlib import resources
from pathlib import Path

from mmdl.products import OPTIONAL

PRESETS = ("demo", "paper")
# the allowed values of each input key: "mmdl" names this project's own numbers, "reference" the
# files of the reference code (dwhan89/cosmikyu) shipped in mmdl/data/reference
INPUT_CHOICES = {
    "kappa_spectrum": ("mmdl", "reference"),
    "cmb_spectra": ("mmdl", "reference"),
    "spectral_index_tables": ("mmdl", "reference"),
    "spectral_index_mode": ("full", "reference"),
    "tile_extraction": ("exact", "sky", "reference"),
}
# how the CMB is lensed (``mmdl.pipeline.cmb``): pixell's ``lens_map_curved`` (the route of the maps
# released before issue 18) or ducc0's ``synthesis_general`` called directly (fewer, larger bands)
LENSING_BACKENDS = ("pixell", "ducc0")


@dataclass(frozen=True)
class Preset:
    """res_arcmin [arcmin], tile/overlap [pixels], lmax (kappa, ksz, tsz band limit), lmax_cmb,
    batch_size [tiles], flux_cut_mjy [mJy at 148 GHz], model (name or path of the model directory).

    The inputs, by name (``INPUT_CHOICES``): ``kappa_spectrum`` and ``cmb_spectra`` (the C_ell the
    Gaussian kappa and the unlensed CMB are drawn from), ``spectral_index_tables`` and
    ``spectral_index_mode`` (how 148 GHz source fluxes scale), ``tile_extraction`` (how tiles sample
    the CAR map). The network normalisation and the transfer functions are the model directory's.

    ``optional_products``: the optional products (``mmdl.products.OPTIONAL``: ``cmb_unlensed``,
    ``phi``, ``cmb_e``, ``cmb_b``) stored beside the 29, in the spec's order; may be left out of a
    preset file (none).

    ``lensing_backend``: how the CMB is lensed (``LENSING_BACKENDS``; may be left out: "ducc0").
    The two agree to ~1e-7 of the maps' rms; "pixell" reproduces maps made before issue 18.
    """

    name: str
    description: str
    res_arcmin: float
    tile: int
    overlap: int
    lmax: int
    lmax_cmb: int
    batch_size: int
    flux_cut_mjy: float
    flux_cut_all_frequencies: bool
    model: str
    kappa_spectrum: str
    cmb_spectra: str
    spectral_index_tables: str
    spectral_index_mode: str
    tile_extraction: str
    optional_products: tuple[str, ...] = ()
    lensing_backend: str = "ducc0"

    def __post_init__(self):
        if self.lensing_backend not in LENSING_BACKENDS:
            raise ValueError(f"preset {self.name}: lensing_backend = {self.lensing_backend!r}; "
                             f"valid: {', '.join(LENSING_BACKENDS)}")
        asked = self.optional_products
        if isinstance(asked, str) or not all(isinstance(n, str) for n in asked):
            raise ValueError(f"preset {self.name}: optional_products is a list of names; got {asked!r}")
        unknown = [n for n in asked if n not in OPTIONAL]
        if unknown:
            names = ", ".join(map(repr, unknown))
            raise ValueError(f"preset {self.name}: unknown optional product(s) {names}; "
                             f"valid: {', '.join(OPTIONAL)}")
        object.__setattr__(self, "optional_products", tuple(n for n in OPTIONAL if n in asked))

    def record(self) -> dict:
        rec = asdict(self)
        rec["optional_products"] = list(self.optional_products)
        return rec


def load_preset(name_or_path) -> Preset:
    """A shipped preset by name (``PRESETS``) or a TOML file; unknown keys or names raise ``ValueError``."""
    path = Path(str(name_or_path))
    if path.suffix == ".toml" and path.is_file():
        raw = tomllib.loads(path.read_text())
    elif str(name_or_path) in PRESETS:
        raw = tomllib.loads(resources.files("mmdl.data").joinpath(f"presets/{name_or_path}.toml").read_text())
    else:
        raise ValueError(f"unknown preset {name_or_path!r}; "
                         f"shipped presets: {', '.join(PRESETS)} (or a .toml file)")
    fields = Preset.__dataclass_fields__
    required = {k for k, f in fields.items() if f.default is MISSING}
    unknown, missing = set(raw) - set(fields), required - set(raw)
    if unknown or missing:
        what = ([f"unknown keys {sorted(unknown)}"] if unknown else []) + \
               ([f"missing keys {sorted(missing)}"] if missing else [])
        raise ValueError(f"preset {name_or_path}: {', '.join(what)} (the keys: {', '.join(fields)})")
    for key, choices in INPUT_CHOICES.items():
        if raw[key] not in choices:
            raise ValueError(f"preset {name_or_path}: {key} = {raw[key]!r}; valid: {', '.join(choices)}")
    return Preset(**raw)
