"""The calibration record: the key grammar read, written and refused in one place."""

import numpy as np
import pytest
from skies import modulation_arrays, tiny_calibration

from mmdl.pipeline.calibration import Calibration
from mmdl.pipeline.model import load_model


def test_the_shipped_demo_calibration_round_trips(tmp_path):
    demo = load_model("demo").calibration
    path = demo.write(tmp_path / "calibration.npz")
    with np.load(path) as f, np.load(load_model("demo").path / "calibration.npz") as g:
        assert sorted(f.files) == demo.keys() == sorted(g.files)
        assert str(f["tile_extraction"]) == "sky"
        assert int(f["source_cells"]) == 1
        # the tSZ tables' unit is recorded with a tSZ modulation (per steradian), absent without one
        assert ("tsz_table_area" in f.files) == ("mod_tsz_alpha" in f.files)
        for key in g.files:
            np.testing.assert_array_equal(f[key], g[key])
    assert demo.source_tables["radio"].peaks and not demo.source_tables["cib"].peaks
    assert not demo.transfer_1d_applies("ksz") and demo.transfer_1d_applies("kappa")


def test_every_kind_of_correction_is_parsed():
    cal = Calibration.from_arrays(tiny_calibration())
    assert set(cal.transfer_2d) == {"kappa"} and set(cal.transfer_1d) == {"kappa", "tsz"}
    assert set(cal.pixel_tables) == {"ksz"} and set(cal.mixing) == {"ksz", "tsz"}
    assert cal.to_arrays().keys() == tiny_calibration().keys() | {"tile_extraction"}
    assert not Calibration() and Calibration.coerce(None).keys() == []


def test_a_source_modulation_round_trips(tmp_path):
    from mmdl.pipeline.calibration import SourceModulation

    arrays = tiny_calibration() | modulation_arrays()
    cal = Calibration.from_arrays(arrays)
    assert set(cal.modulation) == {"cib"} and isinstance(cal.modulation["cib"], SourceModulation)
    back = Calibration.read(cal.write(tmp_path / "c.npz"))
    for key, value in arrays.items():
        np.testing.assert_array_equal(back.to_arrays()[key], value)


@pytest.mark.parametrize("arrays, message", [
    ({"tf3d_kappa": np.ones(3)}, "unknown calibration key 'tf3d_kappa'"),
    ({"tf1d_cib": np.ones(3)}, "tf1d corrections apply to kappa, ksz, tsz"),
    ({"mix_kappa_alpha": np.ones(3), "mix_kappa_beta": np.ones(3)}, "mix corrections apply to ksz"),
    ({"version": 2, "mix_radio_alpha": np.ones(3), "mix_radio_beta": np.ones(3)},
     "mix corrections apply to ksz, tsz$"),
    ({"mix_radio_alpha": np.ones(3), "mix_radio_beta": np.ones(3)}, "version 1.*recalibrate"),
    ({"pix_tsz_in": np.arange(3.0), "pix_tsz_out": np.arange(3.0)}, "applied first in version 1"),
    ({"version": 3, "tf1d_ksz": np.ones(3)}, "calibration version 3"),
    ({"tf2d_tsz_py": np.ones(3)}, "tf2d_tsz lacks _px"),
    ({"src_radio_in": np.ones(3), "src_radio_peaks": np.array(1)}, "src_radio lacks _out"),
    ({"tf1d_ksz": np.array([1.0, np.nan])}, "must be a finite 1-D array"),
    ({"version": 2, "pix_tsz_in": np.array([1.0, 0.0]), "pix_tsz_out": np.ones(2)},
     "pix_tsz_in must be increasing"),
    ({"version": 2, "mod_ksz_alpha": np.ones((1, 3)), "mod_ksz_beta": np.ones((1, 3)),
      "mod_ksz_in": np.arange(3.0)[None], "mod_ksz_out": np.arange(3.0)[None]},
     "mod corrections apply to cib, radio, tsz"),
    ({"version": 2, "mod_tsz_alpha": np.ones((1, 3)), "mod_tsz_beta": np.ones((1, 3)),
      "mod_tsz_in": np.arange(3.0)[None], "mod_tsz_out": np.arange(3.0)[None]},
     "mod_tsz needs the pixel table pix_tsz"),
    ({"version": 2, "mod_cib_alpha": np.ones(3), "mod_cib_beta": np.ones(3), "mod_cib_in": np.arange(3.0),
      "mod_cib_out": np.arange(3.0)}, r"mod_cib_alpha' must be a finite \(passes, lmax \+ 1\)"),
    ({"version": 2, "mod_cib_alpha": np.ones((2, 3)), "mod_cib_beta": np.ones((2, 3)),
      "mod_cib_in": np.arange(3.0)[None], "mod_cib_out": np.arange(3.0)[None], "src_cib_in": np.arange(3.0),
      "src_cib_out": np.arange(3.0)}, "mod_cib arrays differ in their number of passes"),
    ({"version": 2, "mod_cib_alpha": np.ones((1, 3)), "mod_cib_beta": np.ones((1, 3)),
      "mod_cib_in": np.arange(3.0)[None], "mod_cib_out": np.arange(3.0)[None]},
     "mod_cib needs the quantile table"),
    ({"version": 2, "mod_cib_alpha": np.ones((1, 3)), "mod_cib_beta": np.ones((1, 3))},
     "mod_cib lacks _in, _out"),
])
def test_bad_calibrations_are_refused_with_the_key_named(arrays, message):
    with pytest.raises(ValueError, match=message):
        Calibration.from_arrays(arrays, source="model x")


def test_a_version_1_model_is_refused_until_recalibrated(tmp_path):
    import shutil

    model = tmp_path / "old"
    shutil.copytree(load_model("demo").path, model)
    np.savez(model / "calibration.npz", pix_tsz_in=np.arange(3.0), pix_tsz_out=np.arange(3.0) - 5)
    with pytest.raises(ValueError, match="recalibrate with `mmdl calibrate --model DIR`"):
        load_model(str(model))
    assert not load_model(str(model), calibration=False).calibration  # what mmdl calibrate reads


def test_mmdl_calibrate_can_run_the_networks_of_a_refused_model(tmp_path):
    import shutil

    from mmdl.pipeline.bands import cached_runner

    model = tmp_path / "old"
    shutil.copytree(load_model("demo").path, model)
    np.savez(model / "calibration.npz", pix_tsz_in=np.arange(3.0), pix_tsz_out=np.arange(3.0) - 5)
    run = cached_runner(str(model), 1, 4, False)  # the bands stage of `mmdl calibrate`
    assert run(np.zeros((2, 1, 64, 64), np.float32)).shape == (2, 5, 64, 64)


def test_a_version_1_file_keeps_its_version():
    cal = Calibration.from_arrays({"tf1d_kappa": np.ones(5)})
    assert cal.version == 1 and cal.to_arrays()["version"] == 1


def test_source_cells_round_trip_and_need_source_tables(tmp_path):
    tables = {"src_cib_in": np.array([0.0, 1.0]), "src_cib_out": np.array([0.0, 2.0])}
    cal = Calibration.from_arrays(tables | {"source_cells": np.array(1)})
    assert cal.source_cells
    back = Calibration.read(cal.write(tmp_path / "c.npz"))
    assert back.source_cells and int(back.to_arrays()["source_cells"]) == 1
    assert not Calibration.from_arrays(tables).source_cells
    assert "source_cells" not in Calibration.from_arrays(tables).to_arrays()
    with pytest.raises(ValueError, match="source_cells applies to source tables"):
        Calibration.from_arrays({"tf1d_kappa": np.ones(5), "source_cells": np.array(1)})


def test_tsz_table_area_round_trips_and_needs_a_tsz_modulation(tmp_path):
    arrays = tiny_calibration() | modulation_arrays(components=("tsz",))
    cal = Calibration.from_arrays(arrays | {"tsz_table_area": np.str_("steradian")})
    back = Calibration.read(cal.write(tmp_path / "c.npz"))
    assert back.tsz_table_area == "steradian"
    assert Calibration.from_arrays(arrays).tsz_table_area == "pixel"
    with pytest.raises(ValueError, match="tsz_table_area 'arcmin2'; valid: pixel, steradian"):
        Calibration.from_arrays(arrays | {"tsz_table_area": np.str_("arcmin2")})
    with pytest.raises(ValueError, match="tsz_table_area applies to the tSZ modulation"):
        Calibration.from_arrays(tiny_calibration() | {"tsz_table_area": np.str_("steradian")})


def test_a_calibration_that_could_not_be_read_back_is_refused_when_made():
    from mmdl.pipeline.calibration import SourceTable

    with pytest.raises(ValueError, match="source_cells applies to source tables"):
        Calibration(transfer_1d={"kappa": np.ones(5)}, source_cells=True)
    with pytest.raises(ValueError, match="tsz_table_area applies to the tSZ modulation"):
        Calibration(transfer_1d={"kappa": np.ones(5)}, tsz_table_area="steradian")
    with pytest.raises(ValueError, match="source_cells must be 0 or 1; got 7"):
        Calibration.from_arrays({"src_cib_in": np.array([0.0, 1.0]), "src_cib_out": np.array([0.0, 2.0]),
                                 "source_cells": np.array(7)})
    cal = Calibration(source_tables={"cib": SourceTable(np.array([0.0, 1.0]), np.array([0.0, 2.0]))},
                      source_cells=True)
    assert Calibration.from_arrays(cal.to_arrays()).source_cells


def test_cell_splits_round_trip_and_need_source_cells(tmp_path):
    tables = {"src_cib_in": np.array([0.0, 1.0]), "src_cib_out": np.array([0.0, 2.0])}
    levels = np.linspace(0, 1, 4)
    flux = np.full((3, 4), np.nan)
    flux[0] = [0.0, 0.0, 0.4, 2.5]  # cells of 2 pixels only
    split = {"split_cib_levels": levels, "split_cib_flux": flux}
    cal = Calibration.from_arrays(tables | split | {"source_cells": np.array(1)})
    back = Calibration.read(cal.write(tmp_path / "c.npz"))
    np.testing.assert_array_equal(back.cell_splits["cib"].flux, flux)
    np.testing.assert_array_equal(back.cell_splits["cib"].levels, levels)
    with pytest.raises(ValueError, match="split_cib shares gathered cells: it needs source_cells"):
        Calibration.from_arrays(tables | split)
    with pytest.raises(ValueError, match="split_cib: levels .* non-decreasing"):
        Calibration.from_arrays(tables | split | {"source_cells": np.array(1),
                                                  "split_cib_flux": flux[:, ::-1]})
    with pytest.raises(ValueError, match="split_cib lacks _levels"):
        Calibration.from_arrays(tables | {"source_cells": np.array(1), "split_cib_flux": flux})
