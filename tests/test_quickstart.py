"""docs/quickstart.md, run: every ```python block (in one namespace, in order) and every line of
every ```bash block (``mmdl ...``, through ``mmdl.cli.main``), in an empty directory that becomes
the root, each block a test of its own.

The one substitution, so that the tour takes a minute rather than five: the demo preset (4', the
shipped demo model) becomes the tests' 16' preset with a random-weight model (``skies.TINY_PRESET``,
``skies.tiny_model_and_preset``): ``--preset demo`` -> ``--preset TINY --model MODEL`` and
``preset="demo"`` -> ``preset="TINY", model="MODEL"``, and ``ls --model demo`` names that model.
Everything else runs as written. With
``MMDL_QUICKSTART_DEMO=1`` in the environment nothing is substituted: the tour runs on the demo
itself, as a reader would (minutes).
"""

import os
import re
import shlex
from pathlib import Path

import matplotlib
import pytest
from skies import tiny_model_and_preset

from mmdl.cli import main

QUICKSTART = Path(__file__).resolve().parents[1] / "docs" / "quickstart.md"
FENCE = re.compile(r"^```(\w+)\n(.*?)^```$", re.DOTALL | re.MULTILINE)


def blocks(text: str) -> list[tuple[str, int, str]]:
    """(language, line number, code) of every fenced block of ``text``, in order."""
    return [(m.group(1), text.count("\n", 0, m.start()) + 1, m.group(2)) for m in FENCE.finditer(text)]


TEXT = QUICKSTART.read_text()
BLOCKS = [b for b in blocks(TEXT) if b[0] in ("python", "bash")]
SUBSTITUTIONS = ("--preset demo", 'preset="demo"', "ls --model demo")
STAND_IN_MODEL = "tiny-random"  # the name of skies.tiny_model_and_preset's uncalibrated model


def substituted(code: str, preset: Path, model: Path) -> str:
    if os.environ.get("MMDL_QUICKSTART_DEMO") == "1":
        return code
    return (code.replace("--preset demo", f"--preset {preset} --model {model}")
                .replace('preset="demo"', f'preset="{preset}", model="{model}"')
                .replace("ls --model demo", f"ls --model {STAND_IN_MODEL}"))


@pytest.fixture(scope="module")
def tour(module_tmp):
    """The tour's state: its directory, the preset and model standing in for the demo, the Python
    namespace the blocks share, the first block that failed."""
    matplotlib.use("Agg")
    base = module_tmp("quickstart")
    model, preset = tiny_model_and_preset(base)
    here = base / "tour"
    here.mkdir()
    return {"dir": here, "preset": preset, "model": model, "namespace": {}, "failed": None}


def test_the_tour_is_what_the_test_runs():
    langs = [lang for lang, _, _ in blocks(TEXT)]
    assert set(langs) <= {"python", "bash"}, "a block in another language would go untested"
    for sub in SUBSTITUTIONS:
        assert sub in TEXT, f"the quickstart no longer says {sub!r}: update the substitution"
    for lang, line, code in BLOCKS:
        for cmd in code.splitlines() if lang == "bash" else []:
            assert not cmd.strip() or cmd.startswith(("mmdl ", "#")), \
                f"quickstart.md line {line}: only mmdl commands run here: {cmd!r}"
    # the tour's steps, in this order, after the realization it looks at
    steps = ["Look up", "Load", "Cut out", "Plot", "Convert", "Observe with a beam", "Use in PySM",
             "Simulate in memory"]
    heads = re.findall(r"^## \d\. (.*)$", TEXT, re.MULTILINE)
    assert len(heads) == len(steps) + 1 and all(h.startswith(s) for h, s in zip(heads[1:], steps)), heads


@pytest.mark.parametrize("index", range(len(BLOCKS)), ids=[f"{lang}-line{line}" for lang, line, _ in BLOCKS])
def test_block(tour, index, monkeypatch, capsys):
    lang, line, code = BLOCKS[index]
    if tour["failed"] is not None:
        pytest.skip(f"an earlier block failed (quickstart.md line {tour['failed']})")
    monkeypatch.chdir(tour["dir"])
    monkeypatch.delenv("MMDL_ROOT", raising=False)
    code = substituted(code, tour["preset"], tour["model"])
    tour["failed"] = line
    if lang == "python":
        if "mmdl.simulate(" in code:
            import mmdl

            assert hasattr(mmdl, "simulate"), "mmdl.simulate does not exist (issue 19 item 1 adds it)"
        exec(compile(code, f"quickstart.md:{line}", "exec"), tour["namespace"])  # noqa: S102 - the doc's code
    else:
        for cmd in code.splitlines():
            argv = shlex.split(cmd, comments=True)
            if argv:
                rc = main(argv[1:])
                assert rc == 0, f"quickstart.md line {line}: `{cmd}` exited {rc}: {capsys.readouterr().err}"
    tour["failed"] = None
