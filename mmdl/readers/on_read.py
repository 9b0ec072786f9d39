"""Maps of a base-only group computed on read, region by region (the math: :mod:`mmdl.readers.derived`).

Each map is a small array type (``shape``, ``dtype``, ``ndim``, ``[...]`` with slices, integers or
index arrays) that reads from the group only the stored pixels a region needs and computes only
the index blocks the region covers. :func:`as_dask` wraps one in a dask array of the store chunks;
dask hands a slice of it (a cutout) to ``__getitem__`` whole, so a cutout of a CIB map reads the
chunks of the 148 GHz map it touches and draws the spectral indices of the blocks it covers, not
of the whole chunks. Stored arrays are read through zarr with the store's checks
(:func:`mmdl.store.open_group`: CRC-32C per chunk, missing chunks raise).
"""

from __future__ import annotations

import functools
import threading
from concurrent.futures import ThreadPoolExecutor

import dask.array as dsa
import numpy as np

from mmdl import products
from mmdl.readers import derived
from mmdl.store import MapGeometry, component_axis, open_group


class GroupArrays:
    """The zarr arrays of one committed group, opened once on first use (again after unpickling, so
    a dask worker opens the group itself); safe to share between threads."""

    def __init__(self, path):
        self.path = str(path)
        self._group = None
        self._arrays: dict = {}
        self._lock = threading.Lock()

    def __getstate__(self):
        return {"path": self.path}

    def __setstate__(self, state):
        self.__init__(state["path"])

    def _opened(self):
        with self._lock:
            if self._group is None:
                self._group = open_group(self.path)
            return self._group

    def __getitem__(self, name: str):
        if name not in self._arrays:
            array = self._opened()[name]
            with self._lock:
                self._arrays.setdefault(name, array)
        return self._arrays[name]

    def names(self) -> set[str]:
        return set(self._opened().array_keys())


class RegionArray:
    """A map of ``shape`` (float32) computed one region at a time by ``region(slices)``."""

    dtype = np.dtype(np.float32)

    def __init__(self, shape: tuple[int, ...]):
        self.shape = tuple(int(n) for n in shape)
        self.ndim = len(self.shape)

    def region(self, where: tuple[slice, ...]) -> np.ndarray:
        raise NotImplementedError

    def __getitem__(self, key) -> np.ndarray:
        where, rest = bounding_region(key, self.shape)
        if any(s.stop <= s.start for s in where):
            return np.zeros([max(s.stop - s.start, 0) for s in where], self.dtype)[rest]
        return self.region(where)[rest]


class Stored(RegionArray):
    """A stored map: array ``name`` of the group, at ``lead`` on its leading axes (cmb T: (0,))."""

    def __init__(self, arrays: GroupArrays, name: str, shape, lead: tuple[int, ...] = ()):
        super().__init__(shape)
        self.arrays, self.name, self.lead = arrays, name, tuple(lead)

    def region(self, where):
        return np.asarray(self.arrays[self.name][self.lead + where], np.float32)


class TszAt(RegionArray):
    """The tSZ map at ``nu`` [GHz] from its stored 148 GHz map (``derived.tsz_at``)."""

    def __init__(self, base: Stored, nu: int):
        super().__init__(base.shape)
        self.base, self.nu = base, nu

    def region(self, where):
        return derived.tsz_at(self.base.region(where), self.nu)


class SourcesAt(RegionArray):
    """A source map (cib, radio) at ``nu`` [GHz] from its stored 148 GHz map: the region's index
    blocks computed whole (``derived.sources_region``), then cut to the region."""

    def __init__(self, base: Stored, component: str, nu: int, geometry: MapGeometry, derivation: dict):
        super().__init__(base.shape)
        self.base, self.component, self.nu = base, component, nu
        self.geometry, self.derivation = geometry, derivation
        self.block = derived.block_shape(derivation, geometry)

    def region(self, where):
        whole = derived.aligned_region(where, self.block, self.shape)
        out = derived.sources_region(self.component, self.base.region(whole), self.nu, self.geometry,
                                     tuple(s.start for s in whole), self.derivation)
        return out[tuple(slice(s.start - w.start, s.stop - w.start) for s, w in zip(where, whole))]


class Total(RegionArray):
    """The sum of ``parts`` (region arrays, in the total's ``sum_of`` order, float32); the parts are
    read and computed in threads of one pool per process (zarr's reads and numpy's arithmetic
    release the GIL)."""

    def __init__(self, parts: list[RegionArray]):
        super().__init__(parts[0].shape)
        self.parts = parts

    def region(self, where):
        return derived.total_of(list(_part_pool().map(lambda p: p.region(where), self.parts)))


@functools.lru_cache(maxsize=1)
def _part_pool() -> ThreadPoolExecutor:
    parts = len(products.component("total").sum_of)
    return ThreadPoolExecutor(max_workers=parts, thread_name_prefix="mmdl-total")


def bounding_region(key, shape: tuple[int, ...]) -> tuple[tuple[slice, ...], tuple]:
    """(the smallest box of unit-step slices holding the pixels ``key`` selects, the index that
    selects them from that box): ``arr[key] == arr[box][rest]`` for slices (any step), integers and
    1-D integer or boolean arrays, one per axis; ``IndexError`` for what is out of bounds or not
    one of these."""
    key = key if isinstance(key, tuple) else (key,)
    if sum(k is Ellipsis for k in key) > 1:
        raise IndexError("an index can only have a single ellipsis ('...')")
    if any(k is Ellipsis for k in key):
        i = key.index(Ellipsis)
        key = key[:i] + (slice(None),) * (len(shape) - len(key) + 1) + key[i + 1:]
    if len(key) > len(shape):
        raise IndexError(f"too many indices: {len(key)} for a map of {len(shape)} dimensions")
    key = key + (slice(None),) * (len(shape) - len(key))
    where, rest = [], []
    for k, n in zip(key, shape):
        if isinstance(k, slice):
            start, stop, step = k.indices(n)
            picked = range(start, stop, step)
            if not len(picked):
                where.append(slice(0, 0))
                rest.append(slice(0, 0))
                continue
            lo, hi = min(picked[0], picked[-1]), max(picked[0], picked[-1])
            end = picked[-1] - lo + (1 if step > 0 else -1)  # one past the last, in the box
            where.append(slice(lo, hi + 1))
            rest.append(slice(picked[0] - lo, end if end >= 0 else None, step))
            continue
        if isinstance(k, (int, np.integer)):
            i = int(k) + n if k < 0 else int(k)
            if not 0 <= i < n:
                raise IndexError(f"index {k} is out of bounds for an axis of {n}")
            where.append(slice(i, i + 1))
            rest.append(0)
            continue
        k = np.asarray(k)
        if k.dtype == bool:
            if k.shape != (n,):
                raise IndexError(f"a boolean index of shape {k.shape} for an axis of {n}")
            k = np.flatnonzero(k)
        if k.ndim != 1 or (k.size and not np.issubdtype(k.dtype, np.integer)):
            raise IndexError(f"only slices, integers and 1-D integer or boolean arrays index a map; "
                             f"got {k!r}")
        k = np.where(k < 0, k + n, k).astype(np.int64)
        if k.size and (k.min() < 0 or k.max() >= n):
            raise IndexError(f"index array out of bounds for an axis of {n}")
        lo = int(k.min()) if k.size else 0
        where.append(slice(lo, int(k.max()) + 1 if k.size else 0))
        rest.append(k - lo)
    return tuple(where), tuple(rest)


def map_at(arrays: GroupArrays, component: str, nu: int | None, geometry: MapGeometry,
           derivation: dict | None) -> RegionArray:
    """The map of ``component`` at ``nu`` [GHz] (None: no frequency axis; cmb: its T) of the group:
    stored where the group holds it, else computed from the base fields (a total from its parts)."""
    shape = geometry.shape
    spec = products.component(component)
    if component in arrays.names():
        axis, labels = component_axis(component)
        lead = () if axis is None else (labels.index(int(nu)) if axis == "freq" else labels.index("T"),)
        return Stored(arrays, component, shape, lead)
    if spec.scaling == "sum":
        parts = [map_at(arrays, part, nu if products.component(part).frequency_axis else None, geometry,
                        derivation) for part in spec.sum_of]
        return Total(parts)
    base = Stored(arrays, derived.BASE_OF[component], shape)
    if nu == products.REFERENCE_FREQUENCY_GHZ:
        return base
    if spec.scaling == "tsz":
        return TszAt(base, nu)
    if spec.scaling != "spectral_index":
        raise ValueError(f"component {component!r}: no on-read rule for scaling {spec.scaling!r}")
    if derivation is None:
        raise ValueError(f"{arrays.path}: holds only the base fields but no {derived.DERIVATION_ATTR!r} "
                         f"attribute (how to compute {component} at {nu} GHz); regenerate it with --force")
    return SourcesAt(base, component, nu, geometry, derivation)


def as_dask(array: RegionArray, chunks: tuple[int, ...], name: str):
    """``array`` as a dask array of ``chunks`` named ``name`` (unique per group content and map)."""
    return dsa.from_array(array, chunks=chunks, name=name, meta=np.empty((0,) * array.ndim, array.dtype))
