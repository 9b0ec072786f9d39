"""Generate the theory spectra shipped in ``mmdl/data/theory_spectra.npz`` with CAMB.

Cosmology: the WMAP5-like model of the Sehgal et al. (2010) simulation that the MillimeterDL
networks were trained on (Omega_m h^2 and Omega_b h^2 from Omega_m = 0.264, Omega_b = 0.044,
h = 0.71; n_s = 0.96; sigma_8 = 0.80; tau = 0.088; Y_He = 0.24). A_s is tuned so that sigma_8
comes out at 0.80.

Output (all C_ell, not D_ell; uK_CMB^2 for the CMB; dimensionless for kappa), ell = 0..LMAX:
``ell``, ``unlensed_{tt,ee,bb,te}``, ``lensed_{tt,ee,bb,te}``, ``kk`` (= [L(L+1)]^2 C_L^phiphi / 4).

Usage: ``pip install camb && python scripts/make_spectra.py [--out PATH]``.
"""

import argparse
import pathlib

import numpy as np

LMAX = 10000

COSMOLOGY = {"h": 0.71, "omega_m": 0.264, "omega_b": 0.044, "ns": 0.96, "sigma8": 0.80, "tau": 0.088,
             "yhe": 0.24}
# The reference spectra (2008-era CAMB) match best with the original Smith et al. (2003) halofit.
HALOFIT = "original"


def camb_results(lmax: int = LMAX, **cosmo):
    import camb

    p = {**COSMOLOGY, **cosmo}
    h = p["h"]
    ombh2 = p["omega_b"] * h**2
    omch2 = (p["omega_m"] - p["omega_b"]) * h**2
    params = camb.set_params(
        H0=100 * h, ombh2=ombh2, omch2=omch2, mnu=0.0, omk=0.0, tau=p["tau"],
        As=2.1e-9, ns=p["ns"], YHe=p["yhe"], lmax=lmax + 500, lens_potential_accuracy=4,
        WantTransfer=True, kmax=10.0, halofit_version=HALOFIT,
    )
    params.set_matter_power(redshifts=[0.0], kmax=10.0)
    sigma8 = camb.get_results(params).get_sigma8_0()
    params.InitPower.set_params(As=2.1e-9 * (p["sigma8"] / sigma8) ** 2, ns=p["ns"])
    params.NonLinear = camb.model.NonLinear_both
    return camb.get_results(params)


def spectra(lmax: int = LMAX) -> dict:
    res = camb_results(lmax)
    ell = np.arange(lmax + 1)
    fac = np.zeros(lmax + 1)
    fac[1:] = 2 * np.pi / (ell[1:] * (ell[1:] + 1))
    unl = res.get_unlensed_scalar_cls(lmax=lmax, CMB_unit="muK", raw_cl=False)
    len_ = res.get_lensed_scalar_cls(lmax=lmax, CMB_unit="muK", raw_cl=False)
    pp = res.get_lens_potential_cls(lmax=lmax, raw_cl=True)[:, 0]
    out = {"ell": ell}
    for name, arr in (("unlensed", unl), ("lensed", len_)):
        for i, xy in enumerate(("tt", "ee", "bb", "te")):
            out[f"{name}_{xy}"] = arr[: lmax + 1, i] * fac
    out["kk"] = (ell * (ell + 1.0)) ** 2 * pp / 4.0
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = pathlib.Path(__file__).resolve().parents[1] / "mmdl" / "data" / "theory_spectra.npz"
    ap.add_argument("--out", type=pathlib.Path, default=default)
    args = ap.parse_args()
    out = spectra()
    meta = np.array(str({**COSMOLOGY, "halofit": HALOFIT}))
    np.savez_compressed(args.out, **{k: v.astype(np.float64) for k, v in out.items()}, cosmology=meta)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
