import json
import subprocess
import sys

import pytest
from skies import write_realization

from mmdl.cli import _seeds, main


def run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "mmdl.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=600, check=False)


def test_seed_ranges():
    assert _seeds("0-3,7") == [0, 1, 2, 3, 7]
    with pytest.raises(ValueError, match="seeds must look like"):
        _seeds("a-b")


def test_ls_export_ingest_convert(tmp_path, capsys):
    write_realization(tmp_path, 2)
    assert main(["ls", "--root", str(tmp_path)]) == 0
    assert "mmdl" in capsys.readouterr().out
    assert main(["export", "--root", str(tmp_path), "--seeds", "2", "--out", str(tmp_path / "fits")]) == 0
    assert (tmp_path / "fits" / "00002" / "combined_T_148ghz_00002.fits").is_file()
    other = tmp_path / "other"
    assert main(["ingest", str(tmp_path / "fits"), "--root", str(other), "--release", "pub"]) == 0
    assert main(["ls", "--root", str(other), "--products", "--component", "kappa"]) == 0
    out = capsys.readouterr().out
    assert "pub" in out and "1 product maps" in out
    assert main(["convert", "--root", str(tmp_path), "--seeds", "2", "--to", "healpix"]) == 0
    assert main(["ls", "--root", str(tmp_path), "--pixelization", "healpix"]) == 0
    assert "healpix" in capsys.readouterr().out
    # errors are one line on stderr with exit code 2
    assert main(["ls", "--root", str(tmp_path), "--component", "dust"]) == 2
    assert "valid values" in capsys.readouterr().err


def test_reading_never_imports_torch(tmp_path):
    write_realization(tmp_path, 1)
    code = (
        "import sys, mmdl; da = mmdl.open_product(1, 'tsz', 90, root=sys.argv[1]); da.values; "
        "cat = mmdl.open_catalog(sys.argv[1]); import json; "
        "print(json.dumps({'torch': 'torch' in sys.modules, 'n': len(cat.df)}))"
    )
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True,
                         check=True)
    assert json.loads(out.stdout) == {"torch": False, "n": 30}
    r = run("ls", "--root", str(tmp_path))
    assert r.returncode == 0 and "1 seeds" in r.stdout


def test_roundtrip_demo_runs():
    r = run("roundtrip", "--res", "16", "--tile", "32", "--overlap", "5")
    assert r.returncode == 0, r.stderr
    assert "relative RMS residual" in r.stdout and "relative flux change" in r.stdout
    r = run("roundtrip", "--tile", "30", "--overlap", "20")
    assert r.returncode == 2 and "overlap < tile / 2" in r.stderr
