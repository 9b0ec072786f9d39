"""Progress and summaries of the long commands (issue 19 item 7): bars on stderr when asked (or on a
terminal), one summary line at the end (counts, bytes written, time); ``--dashboard none`` with
8787 taken warns about no port; errors never end in an empty list; bad seeds write nothing."""

import os
import re
import socket
import warnings

import pytest
from skies import tiny_model_and_preset, write_realization

from mmdl.bulk import cluster
from mmdl.bulk.jobs import JobSummary, SeedResult
from mmdl.bulk.log import error_text
from mmdl.catalog import open_catalog
from mmdl.cli import main
from mmdl.pipeline.presets import load_preset

SUMMARY = re.compile(r"^mmdl (\w+): (.*), ([\d.]+) (B|kB|MB|GB) written in ([\d.]+) s$")
UNITS = {"B": 1, "kB": 1e3, "MB": 1e6, "GB": 1e9}


def summary_of(stdout: str):
    """(command, counts, bytes, seconds) of the last stdout line, which must be the summary."""
    m = SUMMARY.match(stdout.strip().splitlines()[-1])
    assert m, stdout
    return m.group(1), m.group(2), float(m.group(3)) * UNITS[m.group(4)], float(m.group(5))


def du(path) -> int:
    return sum(os.path.getsize(os.path.join(top, f)) for top, _, files in os.walk(path) for f in files)


@pytest.fixture(scope="module")
def stored(module_tmp):
    root = module_tmp("progress")
    write_realization(root, 0)
    return root


def test_export_bar_and_summary(stored, tmp_path, capsys):
    out = tmp_path / "fits"
    assert main(["export", "--root", str(stored), "--seeds", "0", "--out", str(out), "--progress"]) == 0
    cap = capsys.readouterr()
    assert "seed 0" in cap.err and "file" in cap.err and "30/30" in cap.err  # the 29 and y
    command, counts, nbytes, _ = summary_of(cap.out)
    assert command == "export" and counts == f"1 seed(s), 30 FITS files in {out}"
    assert abs(nbytes - du(out)) <= 0.05e6 + 0.001 * du(out)  # to the rounding of "N.N MB"
    # not a terminal and not asked: no bar, the same summary
    assert main(["export", "--root", str(stored), "--seeds", "0", "--out", str(out), "--force"]) == 0
    cap = capsys.readouterr()
    assert cap.err == "" and summary_of(cap.out)[1] == counts


def test_convert_bar_and_summary(stored, capsys):
    assert main(["convert", "--root", str(stored), "--seeds", "0", "--to", "healpix", "--progress"]) == 0
    cap = capsys.readouterr()
    assert "29/29" in cap.err and "map" in cap.err
    command, counts, nbytes, seconds = summary_of(cap.out)
    assert command == "convert" and counts == "1 seed(s) to healpix, 29 maps" and seconds > 0
    group = stored / "store" / "mmdl" / "00000" / "healpix.zarr"
    assert abs(nbytes - du(group)) <= 0.05e6 + 0.001 * du(group)


def test_mock_and_prepare_bars_and_summaries(tmp_path, capsys):
    s10 = tmp_path / "s10"
    args = ["mock", "--root", str(tmp_path), "--res", "30", "--source-scale", "0.001", "--s10", str(s10)]
    assert main([*args, "--progress"]) == 0
    cap = capsys.readouterr()
    assert "mock" in cap.err and "1/1" in cap.err
    command, counts, nbytes, _ = summary_of(cap.out)
    assert command == "mock" and counts == "1 seed(s) at 30.0'"
    written = du(tmp_path / "store" / "mock") + du(s10)
    assert abs(nbytes - written) <= 0.05e6 + 0.001 * written
    out = tmp_path / "patches.zarr"
    assert main(["prepare", "--s10", str(s10), "--res", "30", "--lmax", "150", "--out", str(out), "--counts",
                 "4,2,2", "--tile", "16", "--rotations", "1", "--progress"]) == 0
    cap = capsys.readouterr()
    assert "skies" in cap.err and "1/1" in cap.err
    command, counts, nbytes, _ = summary_of(cap.out)
    assert command == "prepare" and counts == "8 patches of 16 px from 1 skies"
    assert abs(nbytes - du(out)) <= 50 + 0.001 * du(out)  # "N.N kB"
    quiet = tmp_path / "quiet.zarr"
    assert main(["prepare", "--s10", str(s10), "--res", "30", "--lmax", "150", "--out", str(quiet),
                 "--counts", "4,2,2", "--tile", "16", "--rotations", "1", "--no-progress"]) == 0
    assert capsys.readouterr().err == ""


def test_generate_products_stage_bar_and_summary(tmp_path, capsys):
    """The products stage counts its shards; generate ends with the summary of what it stored."""
    model, preset = tiny_model_and_preset(tmp_path)
    preset.write_text(preset.read_text().replace("optional_products = []", 'optional_products = ["phi"]'))
    root = tmp_path / "root"
    args = ["generate", "--seed", "2", "--preset", str(preset), "--model", str(model), "--root", str(root)]
    assert main(args) == 0
    cap = capsys.readouterr()
    assert re.search(r"seed 2 products: .*1/1 .*shard", cap.err), cap.err
    command, counts, nbytes, _ = summary_of(cap.out)
    group = root / "store" / "mmdl" / "00002" / "car.zarr"
    assert command == "generate" and counts == f"seed 2, 30 product maps in {group}"  # the 29 and phi
    assert abs(nbytes - du(group)) <= 0.05e6 + 0.001 * du(group)
    assert main(args) == 0
    assert summary_of(capsys.readouterr().out)[1:3] == ("seed 2 already committed", 0)


def test_bad_seeds_write_nothing_and_say_what_is_there(stored, tmp_path, capsys):
    out = tmp_path / "fits"
    assert main(["export", "--root", str(stored), "--seeds", "0-1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "seed 1 of release 'mmdl' is not in the catalogue; committed seeds: 0" in err
    assert not out.exists()
    assert main(["convert", "--root", str(stored), "--seeds", "0,7", "--to", "healpix", "--force"]) == 2
    assert "seed 7 of release 'mmdl' is not in the catalogue; committed seeds: 0" in capsys.readouterr().err
    assert main(["export", "--root", str(tmp_path), "--seeds", "0", "--out", str(out)]) == 2
    assert "is empty (no catalog/manifest/*.json there)" in capsys.readouterr().err
    assert main(["mock", "--root", str(tmp_path), "--no-store"]) == 2
    assert "would write nothing" in capsys.readouterr().err and not (tmp_path / "store").exists()


def test_no_message_lists_nothing(tmp_path):
    """Messages that name a list say something when the list is empty."""
    assert error_text(MemoryError()) == "MemoryError (no message)"
    assert error_text(OSError("disk full")) == "OSError: disk full"
    summary = JobSummary(job="j", results={3: SeedResult(seed=3, status="failed", attempts=2,
                                                         error=error_text(KeyError()))})
    assert "seed 3 FAILED after 2 attempt(s): KeyError (no message)" in summary.table()
    with pytest.raises(ValueError, match=r"the catalogue at .* is empty") as err:
        open_catalog(tmp_path).search(seed=1)
    assert "[]" not in str(err.value)
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n')
    with pytest.raises(ValueError, match=r"missing keys \[") as err:
        load_preset(bad)
    assert "[]" not in str(err.value)


def test_dashboard_none_warns_about_no_port(recwarn):
    """With 8787 taken (another cluster's dashboard), ``--dashboard none`` neither binds it nor warns,
    and reports no dashboard; the default warns and moves (distributed's behaviour)."""
    held = socket.socket()
    try:
        held.bind(("", 8787))
        held.listen(1)
    except OSError:
        held.close()  # taken already: the case itself
        held = None
    try:
        plan = cluster.LocalPlan(1, 1, 1, 2 * 2**30)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with cluster.open_client(plan=plan, dashboard_address=None) as (client, _):
                assert client.submit(abs, -3).result() == 3
                assert cluster.dashboard_link(client) is None
        assert not [w for w in caught if "already in use" in str(w.message)]
    finally:
        if held is not None:
            held.close()
