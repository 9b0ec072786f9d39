"""Readers of stored products, after xarray's backends: one opener per kind of stored product.

Each reader module has ``open_array(root, rows, component, frequency, stokes, pixelization)`` ->
lazy ``xarray.DataArray``, where ``rows`` are the catalogue rows of one (release, seed, component)
in every pixelization it is stored in; a stored reader also has ``can_open(rows, pixelization)``:

- :mod:`mmdl.readers.zarr_group`: a Zarr group in the store;
- :mod:`mmdl.readers.fits`: FITS files registered by reference;
- :mod:`mmdl.readers.converted`: a pixelization that is not stored, converted lazily.

:mod:`mmdl.readers.stored` picks the reader of a stored pixelization; :mod:`mmdl.readers.api` holds
``open_product``, which dispatches on the catalogue rows. This package imports none of them, so
:mod:`mmdl.convert` can read its sources through :mod:`mmdl.readers.stored` without a circle.
"""
