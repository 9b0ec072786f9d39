"""The 29 products of a realization, read from the declarative spec ``data/products.toml``.

``PRODUCTS`` is the tuple of product records; ``COMPONENTS`` maps a component name to its spec;
``FREQUENCIES_GHZ`` are the six frequencies and ``REFERENCE_FREQUENCY_GHZ`` the one the networks
work at; ``NETWORK_CHANNELS`` is the channel order inside the networks, ``SMOOTH_FIELDS`` its
smooth fields (harmonic conversion) and ``SOURCE_MAPS`` its point-source maps (scaled by spectral
indices). Nothing else in mmdl hard-codes these lists.

``DERIVED`` and ``DERIVED_PRODUCTS`` are the products computed on read from a stored one (the
Compton-y map ``y`` from ``tsz_148``); they are not among the 29 stored ``PRODUCTS``, and
:func:`component`, :func:`product` and :func:`by_key` know them.

``BASE`` are the stored 148 GHz arrays of the frequency-scaled components (``tsz_148``, ``cib_148``,
``radio_148``, each with ``base_of``): a realization stores them, and its other frequencies and
totals are computed on read (:mod:`mmdl.readers.derived`) unless materialised; :func:`component`
knows them (the store writes them), they are not products of their own.

``OPTIONAL`` and ``OPTIONAL_PRODUCTS`` are the products a preset may ask for beside the 29
(``optional_products``): the unlensed CMB, the lensing potential phi, the lensed CMB's E and B
maps. They are stored with the 29 when asked for; :func:`component`, :func:`product` and
:func:`by_key` know them too.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib import resources

_SPEC = tomllib.loads(resources.files("mmdl.data").joinpath("products.toml").read_text())

FREQUENCIES_GHZ: tuple[int, ...] = tuple(_SPEC["frequencies_ghz"])
REFERENCE_FREQUENCY_GHZ: int = _SPEC["reference_frequency_ghz"]


@dataclass(frozen=True)
class Component:
    """One component of the spec (see the field notes in ``data/products.toml``)."""

    name: str
    description: str
    units: str
    frequency_axis: bool
    stokes: tuple[str, ...]
    scaling: str
    conversion: str
    lmax_reference: int
    network_channel: int
    reference_file: str
    extract: str | None = None
    stitch: str | None = None
    sum_of: tuple[str, ...] = ()
    derived_from: str | None = None
    base_of: str | None = None

    @property
    def polarized(self) -> bool:
        """Whether the component holds Q and U (converted and observed together, spin 2)."""
        return "Q" in self.stokes and "U" in self.stokes


@dataclass(frozen=True)
class Product:
    """One map of a realization: a component at one frequency (GHz) and stokes, or neither."""

    component: str
    frequency: int | None
    stokes: str | None
    units: str

    @property
    def spec(self) -> Component:
        return component(self.component)

    @property
    def key(self) -> str:
        """Short unique name, e.g. ``tsz_090``, ``cmb_Q``, ``kappa``."""
        if self.frequency is not None:
            return f"{self.component}_{self.frequency:03d}"
        if self.stokes is not None:
            return f"{self.component}_{self.stokes}"
        return self.component

    def reference_filename(self, seed: int) -> str:
        """File name of this map in the reference-code release layout (inside ``{seed:05d}/``)."""
        return self.spec.reference_file.format(seed=seed, freq=self.frequency or 0, stokes=self.stokes)


def _component(name: str, c: dict) -> Component:
    return Component(
        name=name,
        description=c["description"],
        units=c["units"],
        frequency_axis=c["frequency_axis"],
        stokes=tuple(c["stokes"]),
        scaling=c["scaling"],
        conversion=c["conversion"],
        lmax_reference=c["lmax_reference"],
        network_channel=c["network_channel"],
        reference_file=c["reference_file"],
        extract=c.get("extract"),
        stitch=c.get("stitch"),
        sum_of=tuple(c.get("sum_of", ())),
        derived_from=c.get("derived_from"),
        base_of=c.get("base_of"),
    )


COMPONENTS: dict[str, Component] = {name: _component(name, c) for name, c in _SPEC["component"].items()}
DERIVED: dict[str, Component] = {name: _component(name, c) for name, c in _SPEC.get("derived", {}).items()}
OPTIONAL: dict[str, Component] = {name: _component(name, c) for name, c in _SPEC.get("optional", {}).items()}
BASE: dict[str, Component] = {name: _component(name, c) for name, c in _SPEC.get("base", {}).items()}
BASE_OF: dict[str, str] = {c.base_of: name for name, c in BASE.items()}
"""component -> the name of its stored 148 GHz base array (``tsz`` -> ``tsz_148``)."""


def _expand(comp: Component) -> list[Product]:
    if comp.frequency_axis:
        return [Product(comp.name, nu, None, comp.units) for nu in FREQUENCIES_GHZ]
    if comp.stokes:
        return [Product(comp.name, None, s, comp.units) for s in comp.stokes]
    return [Product(comp.name, None, None, comp.units)]


PRODUCTS: tuple[Product, ...] = tuple(p for c in COMPONENTS.values() for p in _expand(c))
DERIVED_PRODUCTS: tuple[Product, ...] = tuple(p for c in DERIVED.values() for p in _expand(c))
OPTIONAL_PRODUCTS: tuple[Product, ...] = tuple(p for c in OPTIONAL.values() for p in _expand(c))

NETWORK_CHANNELS: tuple[str, ...] = tuple(
    c.name for c in sorted(COMPONENTS.values(), key=lambda c: c.network_channel) if c.network_channel >= 0
)


SMOOTH_FIELDS: tuple[str, ...] = tuple(c for c in NETWORK_CHANNELS if COMPONENTS[c].conversion == "harmonic")
SOURCE_MAPS: tuple[str, ...] = tuple(c for c in NETWORK_CHANNELS if COMPONENTS[c].scaling == "spectral_index")


def component(name: str) -> Component:
    """The spec of component ``name`` (stored, derived or optional); unknown names raise
    ``ValueError`` listing the valid ones."""
    spec = COMPONENTS.get(name) or DERIVED.get(name) or OPTIONAL.get(name) or BASE.get(name)
    if spec is None:
        valid = ", ".join([*COMPONENTS, *DERIVED, *OPTIONAL])
        raise ValueError(f"unknown component {name!r}; valid components: {valid}")
    return spec


def by_key(key: str) -> Product:
    """The product named ``key`` (e.g. ``tsz_090``, ``cmb_Q``); ``ValueError`` for unknown keys."""
    known = PRODUCTS + DERIVED_PRODUCTS + OPTIONAL_PRODUCTS
    for p in known:
        if p.key == key:
            return p
    valid = ", ".join(p.key for p in known)
    raise ValueError(f"unknown product key {key!r}; valid: {valid}")


def product(name: str, frequency: int | None = None, stokes: str | None = None) -> Product:
    """Look up one product; a missing or invalid frequency or stokes raises ``ValueError`` naming
    the valid values."""
    comp = component(name)
    if comp.frequency_axis:
        if frequency is None or int(frequency) not in FREQUENCIES_GHZ:
            raise ValueError(
                f"component {name!r} needs a frequency in GHz, one of {list(FREQUENCIES_GHZ)}; "
                f"got {frequency!r}"
            )
        frequency = int(frequency)
    elif frequency is not None:
        raise ValueError(f"component {name!r} has no frequency axis; got frequency={frequency!r}")
    if comp.stokes:
        if stokes not in comp.stokes:
            raise ValueError(f"component {name!r} needs stokes in {list(comp.stokes)}; got {stokes!r}")
    elif stokes is not None:
        raise ValueError(f"component {name!r} has no stokes axis; got stokes={stokes!r}")
    return Product(name, frequency, stokes, comp.units)
