"""The bands and stitch stages: tile inference and stitching by bands of the tile grid.

``infer_band`` runs one band (extract kappa tiles, normalise, PIXGAN + VAEGAN, stitch the band's
rows; extraction and stitching as the preset's ``tile_extraction`` says, see
``mmdl.geometry.tiles.SMOOTH_METHODS``) and saves, for its rows: the final *core* rows no other
band touches, and the numerator and weight of the overlap rows it shares with its neighbours.
``assemble`` then writes the stitched 5-channel map row block by row block, adding the overlaps
of neighbouring bands. Both stream: memory holds one band.
"""

from __future__ import annotations

import functools

import numpy as np

from mmdl import products
from mmdl.geometry import Tiling, extract_band, stitch_band
from mmdl.geometry.tiles import SMOOTH_METHODS, check_extraction
from mmdl.pipeline.model import load_model
from mmdl.pipeline.process import worker_share
from mmdl.sky.normalization import normalize

ROW_BLOCK = 1080  # rows per block when the stitch stage restores the input kappa outside a patch


@functools.lru_cache(maxsize=2)
def cached_runner(model_path: str, threads: int | None, batch_size: int, skip_vaegan: bool):
    """The model's tile-inference runner (``mmdl.nets.TileInference``), built once per process."""
    run = load_model(model_path, calibration=False).runner(threads=threads, batch_size=batch_size)
    if skip_vaegan:
        run.vaegan = None
    return run


def todo_bands(real) -> list[int]:
    """The bands of ``real`` not saved in its work yet."""
    return [b for b in real.bands if not real.workdir.has_band(b)]


def check_tile_extraction(real) -> None:
    """Refuse a realization whose preset's ``tile_extraction`` differs from the one the model's
    calibration was fitted with (``ValueError`` naming both)."""
    real.model.calibration.check_tile_extraction(real.preset.tile_extraction, f"model {real.model.name!r}")


def run_band(real, band: int, threads: int | None = None) -> dict:
    """Infer, stitch and save one band of ``real`` (a no-op when saved before); a small record."""
    check_tile_extraction(real)
    kappa = real.workdir.kappa()  # in a work directory, a memory map: the band's rows only are read
    threads = threads or worker_share()  # inside a dask worker: its share of the host's cores
    run = cached_runner(str(real.model.path), threads, real.preset.batch_size, real.skip_vaegan)
    return infer_band(real.workdir, kappa, real.tiling, band, run, real.preset.tile_extraction,
                      None if real.cols is None else real.cols[band])


def infer_bands(real, opts=None) -> None:
    """The bands stage: every missing band, in this process or, given ``opts.client``, as dask
    tasks (each ships the realization's spec, not its maps; see ``Realization.__reduce__``)."""
    check_tile_extraction(real)
    client = getattr(opts, "client", None)
    progress = getattr(opts, "progress", None)
    todo = todo_bands(real)
    if client is None:
        for b in todo:
            real.run_band(b)
            if progress:
                progress(1)
        return
    from dask.distributed import as_completed  # noqa: PLC0415 - lazy: distributed only with a client

    futures = [client.submit(real.run_band, b, pure=False, retries=2) for b in todo]
    for _ in as_completed(futures):
        if progress:
            progress(1)
    client.gather(futures)


def assemble_raw(real, opts=None) -> None:
    """The stitch stage: the saved bands -> the raw 5-channel work maps ``raw_<channel>``; in a patch
    run the input kappa is kept outside the patch's pixels, so that lensing sees a full-sky field."""
    shape = real.shape
    raw = real.workdir.channels("raw", shape, chunk_rows=real.tiling.stride)  # one chunk per band
    assemble(real.workdir, real.tiling, real.bands, raw)
    if not real.patch:
        return
    kappa = real.workdir.kappa()
    y0, y1, xs, _ = real.cut
    inside = np.zeros(shape[1], bool)
    inside[xs] = True
    ik = products.NETWORK_CHANNELS.index("kappa")
    for a in range(0, shape[0], ROW_BLOCK):
        b = min(a + ROW_BLOCK, shape[0])
        rows = np.arange(a, b)
        keep = ((rows >= y0) & (rows < y1))[:, None] & inside[None, :]
        raw[ik][a:b] = np.where(keep, raw[ik][a:b], kappa[a:b])


def stitch_methods(extraction: str) -> list[str]:
    """Per network channel: the mode's smooth-field stitching, or the source maps' own ('nearest')."""
    smooth = SMOOTH_METHODS[check_extraction(extraction)][1]
    return [smooth if products.component(c).stitch == "linear" else products.component(c).stitch
            for c in products.NETWORK_CHANNELS]


def infer_band(work, kappa: np.ndarray, tiling: Tiling, band: int, runner, extraction: str = "exact",
               cols=None) -> dict:
    """Run one band and save it in ``work`` (``mmdl.pipeline.workdir``); returns a small record.
    ``extraction``: the tile extraction mode ('exact', 'sky' or 'reference'); ``cols`` restricts the
    tile columns (patches)."""
    if work.has_band(band):
        return {"band": band, "skipped": True}
    tiles_k = extract_band(kappa, tiling, band, method=SMOOTH_METHODS[check_extraction(extraction)][0],
                           extraction=extraction)
    z = normalize(tiles_k, "kappa", getattr(runner, "normalization", None))
    out = np.zeros((tiling.columns(band), len(products.NETWORK_CHANNELS), tiling.tile, tiling.tile),
                   np.float32)
    sel = np.arange(tiling.columns(band)) if cols is None else np.asarray(cols)
    out[sel] = runner(z[sel])  # tiles outside ``cols`` stay 0: a patch is exact one tile inside its margin
    num, den = stitch_band(out, tiling, band, stitch_methods(extraction), extraction=extraction,
                           active=None if cols is None else sel)
    ov, t = tiling.overlap, tiling.tile
    core = np.zeros_like(num[:, ov:t - ov])
    np.divide(num[:, ov:t - ov], den[:, ov:t - ov], out=core, where=den[:, ov:t - ov] > 0)
    work.save_band(band, {"core": core, "head_num": num[:, :ov], "head_den": den[:, :ov],
                          "tail_num": num[:, t - ov:], "tail_den": den[:, t - ov:]})
    return {"band": band, "skipped": False, "tiles": len(sel)}


def assemble(work, tiling: Tiling, bands, out) -> None:
    """Write the stitched maps from consecutive bands saved in ``work`` into ``out``: one (ny, nx)
    array-like per channel (numpy, memmap or zarr), filled one stride of rows per band
    (chunk-aligned when the arrays are chunked by ``tiling.stride`` rows)."""
    ny = tiling.shape[0]
    ov, t, s = tiling.overlap, tiling.tile, tiling.stride
    prev = None
    for b in bands:
        cur = work.load_band(b)
        r0 = s * b
        head_num, head_den = cur["head_num"], cur["head_den"]
        if prev is not None and prev[0] == b - 1:
            head_num = head_num + prev[1]["tail_num"]
            head_den = head_den + prev[1]["tail_den"]
        head = np.zeros_like(head_num)
        np.divide(head_num, head_den, out=head, where=head_den > 0)
        _put(out, r0, np.concatenate([head, cur["core"]], axis=1), ny)  # rows [s b, s b + s): one write
        if b == bands[-1]:
            tail = np.zeros_like(cur["tail_num"])
            np.divide(cur["tail_num"], cur["tail_den"], out=tail, where=cur["tail_den"] > 0)
            _put(out, r0 + t - ov, tail, ny)
        prev = (b, cur)


def _put(out, r0, rows, ny):
    n = min(rows.shape[1], ny - r0)
    if n > 0:
        for c, arr in enumerate(out):
            arr[r0:r0 + n] = rows[c, :n]
