"""sha256 of every stored product of one seed: ``python scripts/product_digest.py ROOT SEED [RELEASE]``.

Prints one JSON object {product key: sha256 of its float32 array}; two runs of the same seed
(before and after a refactor, say) are bit-identical when the objects are equal."""

import hashlib
import json
import sys

import numpy as np

import mmdl
from mmdl import products


def digest(root, seed: int, release: str | None = None) -> dict:
    out = {}
    for p in products.PRODUCTS:
        da = mmdl.open_product(seed, p.component, p.frequency, stokes=p.stokes, root=root, release=release)
        out[p.key] = hashlib.sha256(np.ascontiguousarray(da.values, np.float32).tobytes()).hexdigest()
    return out


if __name__ == "__main__":
    args = sys.argv[1:]
    print(json.dumps(digest(args[0], int(args[1]), args[2] if len(args) > 2 else None), indent=1))
