"""mmdl ls --model: the catalogue's model facet as a filter, an unknown model named with the ones there."""

from skies import write_realization

from mmdl.catalog import commit
from mmdl.cli import main


def test_ls_filters_by_model(tmp_path, capsys):
    for seed, model in ((0, "demo"), (1, "demo"), (2, "paper")):
        write_realization(tmp_path, seed)
        commit(tmp_path, "mmdl", seed, "car", provenance={"model": model})  # as generate records it
    write_realization(tmp_path, 5, release="other")  # no model recorded: 'unknown'
    assert main(["ls", "--root", str(tmp_path), "--model", "demo"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split() == ["mmdl", "car", "2", "seeds:", "0-1", "(model", "demo)"]
    assert lines[-1] == "60 product maps" and len(lines) == 2  # 2 seeds x 30 maps (29 and y)
    assert main(["ls", "--root", str(tmp_path), "--model", "paper", "--products", "--component",
                 "kappa"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[1].split() == ["mmdl", "2", "kappa", "none", "none", "car", "1", "paper"]
    assert main(["ls", "--root", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "(model demo)" in out and "(model paper)" in out and "(model unknown)" in out
    assert main(["ls", "--root", str(tmp_path), "--model", "s10"]) == 2
    err = capsys.readouterr().err
    assert "no model 's10'" in err and all(m in err for m in ("'demo'", "'paper'", "'unknown'"))
