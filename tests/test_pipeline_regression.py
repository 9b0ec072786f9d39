"""The tiny calibrated pipeline against recorded figures: a guard against unintended change.

``tests/data/tiny_products.json`` holds, per product of seed 3 of the tiny preset with a model
that carries every kind of correction (``skies.tiny_calibration``), the float64 sum, the sum of
squares and 16 fixed pixels. They were recorded before the issue-14 refactor, which promised no
behaviour change and kept them (bit-identical arrays on the recording machine:
``scripts/product_digest.py``), and recorded again for the deliberate changes of issue 15 (the
pixel tables applied last, negative source fluxes zeroed, no mixing of source maps) and of issue 18
(spectral indices drawn per 135 x 135 index block instead of per store chunk: only the cib and
total maps off 148 GHz moved, by 0.1-0.7 % in their sums of squares; cmb_U in its last digits,
the lensing's rounding). Record them
anew only for a change meant to alter the products: ``python tests/test_pipeline_regression.py DIR``.
Compared to float32 rounding, so that other CPUs' arithmetic passes.
"""

import json

import numpy as np
from skies import tiny_calibration, tiny_model_and_preset

import mmdl
from mmdl import products
from mmdl.pipeline.run import generate

RECORD = "data/tiny_products.json"
SEED = 3
PIXELS = [(y, x) for y in (1, 100, 250, 337, 338, 500, 600, 673) for x in (0, 777)]


def summary(root) -> dict:
    out = {}
    for p in products.PRODUCTS:
        m = np.asarray(mmdl.open_product(SEED, p.component, p.frequency, stokes=p.stokes, root=root).values,
                       np.float64)
        out[p.key] = {"sum": float(m.sum()), "sum2": float((m * m).sum()),
                      "pixels": [float(m[y, x]) for y, x in PIXELS]}
    return out


def tiny_calibrated_run(base) -> dict:
    model, preset = tiny_model_and_preset(base, tiny_calibration())
    generate(SEED, preset=preset, root=base, model=model, progress=False)
    return summary(base)


def test_tiny_calibrated_products_equal_the_recorded_ones(tmp_path, request):
    record = json.loads((request.path.parent / RECORD).read_text())
    got = tiny_calibrated_run(tmp_path)
    assert set(got) == set(record) == {p.key for p in products.PRODUCTS}
    for key, want in record.items():
        scale = np.sqrt(want["sum2"] / (675 * 1350)) or 1.0  # the map's rms
        np.testing.assert_allclose(got[key]["sum2"], want["sum2"], rtol=1e-4, err_msg=key)
        np.testing.assert_allclose(got[key]["sum"], want["sum"], rtol=1e-4, atol=1e-3 * scale * 675 * 1350,
                                   err_msg=key)
        np.testing.assert_allclose(got[key]["pixels"], want["pixels"], rtol=1e-4, atol=1e-4 * scale,
                                   err_msg=key)


if __name__ == "__main__":  # records the figures: python tests/test_pipeline_regression.py DIR
    import pathlib
    import sys

    base = pathlib.Path(sys.argv[1])
    base.mkdir(parents=True, exist_ok=True)
    (pathlib.Path(__file__).parent / RECORD).write_text(json.dumps(tiny_calibrated_run(base), indent=0))
