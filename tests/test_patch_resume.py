"""Patch runs resume: the box survives the JSON round trip of state.json (issue 16, item 5).

A stopped patch run resumes at its next stage without recomputing the done ones (seen in the
state file and the work files' modification times), and a bulk patch job on a real LocalCluster
commits its seed, with the same network products as the single-process patch run."""

import json

import numpy as np
import pytest
from skies import tiny_model_and_preset

import mmdl
from mmdl.bulk.jobs import run_job
from mmdl.catalog import records
from mmdl.pipeline.process import host_cores, set_threads
from mmdl.pipeline.run import Realization, canonical_patch, generate

BOX = (10, 20, -5, 5)  # RA0, RA1, DEC0, DEC1 [deg], as `mmdl generate --patch 10 20 -5 5`
NETWORK_PRODUCTS = [("kappa", None), ("ksz", None), ("tsz", 148), ("cib", 148), ("radio", 148)]


@pytest.fixture(scope="module")
def tiny(module_tmp):
    base = module_tmp("patch-resume")
    model, preset = tiny_model_and_preset(base)
    return {"model": str(model), "preset": str(preset)}


def _work(root):
    return root / "store" / "_staging" / "work-mmdl-00000"


def _mtimes(work):
    return {p.relative_to(work).as_posix(): p.stat().st_mtime_ns
            for p in work.rglob("*") if p.is_file() and p.name != "state.json"}


def test_the_box_is_four_floats_that_survive_json():
    box = canonical_patch(np.array(BOX))
    assert box == [10.0, 20.0, -5.0, 5.0] and all(type(v) is float for v in box)
    assert json.loads(json.dumps(box)) == box
    assert canonical_patch(None) is None
    for bad in ((10, 20, -5), (10, 20, -5, float("nan"))):
        with pytest.raises(ValueError, match="4 finite numbers"):
            canonical_patch(bad)


def test_a_stopped_patch_run_resumes_at_its_next_stage(tiny, tmp_path):
    kw = {"preset": tiny["preset"], "root": tmp_path, "model": tiny["model"], "patch": BOX, "progress": False}
    first = generate(0, stop_after="bands", **kw)
    assert [s for s, r in first.stages.items() if not r["skipped"]] == ["kappa", "bands"]
    work = _work(tmp_path)
    state = json.loads((work / "state.json").read_text())
    assert state["done"] == ["kappa", "bands"] and state["identity"]["patch"] == list(map(float, BOX))
    before = _mtimes(work)
    assert "kappa.npy" in before and any(k.startswith("bands/band_") for k in before)
    # a new process's view of the same run: its identity equals the one state.json holds
    real = Realization(0, tiny["preset"], tmp_path, tiny["model"], patch=BOX)
    assert real.workdir.pending() == ["stitch", "corrections", "cmb", "products"]

    second = generate(0, stop_after="stitch", **kw)
    skipped = {s: r["skipped"] for s, r in second.stages.items()}
    assert skipped == {"kappa": True, "bands": True, "stitch": False}
    assert json.loads((work / "state.json").read_text())["done"] == ["kappa", "bands", "stitch"]
    after = _mtimes(work)
    assert after["kappa.npy"] == before["kappa.npy"]  # the kappa was not rewritten
    assert any(k.startswith("raw_") for k in after)
    assert not any(k.startswith("bands/") for k in after)  # stitched: no later stage reads the bands

    third = generate(0, stop_after="corrections", **kw)
    assert [s for s, r in third.stages.items() if not r["skipped"]] == ["corrections"]
    after = _mtimes(work)
    assert any(k.startswith("corrected_") for k in after) and not any(k.startswith("raw_") for k in after)

    last = generate(0, **kw)
    assert [s for s, r in last.stages.items() if not r["skipped"]] == ["cmb", "products"]
    assert not work.exists() and [r["seed"] for r in records(tmp_path)] == [0]


def test_a_bulk_patch_job_commits_its_seed(tiny, tmp_path):
    """`mmdl generate --seeds 0-0 --patch 10 20 -5 5 --workers 1`, as run_job on a 1-worker cluster."""
    from dask.distributed import Client, LocalCluster

    single = tmp_path / "single"
    set_threads(host_cores())  # the 1-thread worker's library threads (worker_share): the same rounding
    generate(0, preset=tiny["preset"], root=single, model=tiny["model"], patch=BOX, progress=False)
    bulk = tmp_path / "bulk"
    with LocalCluster(n_workers=1, processes=True, threads_per_worker=1, dashboard_address=None) as lc, \
            Client(lc, set_as_default=False) as client:
        summary = run_job([0], tiny["preset"], bulk, tiny["model"], client, patch=BOX, log=False,
                          progress=False)
    assert summary.count("committed") == 1 and not summary.failed, summary.table()
    assert [r["seed"] for r in records(bulk)] == [0]
    assert sorted(p.name for p in (bulk / "store" / "_staging").iterdir()) == []
    for comp, freq in NETWORK_PRODUCTS:
        a = mmdl.open_product(0, comp, freq, root=single).values
        b = mmdl.open_product(0, comp, freq, root=bulk).values
        assert comp in ("cib", "radio") or np.all(a != 0)  # random weights: sources clipped to 0
        np.testing.assert_array_equal(a, b, err_msg=comp)
