#!/usr/bin/env python3
"""Observability of the PSN layout over its working range (eqs. (1), (2), (4)).

For each object position ``(q1, q2)`` on a grid over the working range (default |q1| <= 12 mm,
q2 = 40..150 mm, lambda = 1) this stacks the sensors' measurement Jacobian H = dh/dx (eq. (4),
one row per sensor) over the statically observable states ``(q1, q2, lambda)`` (one sample says
nothing about the velocities) and prints, at R = I (1 mV² per sensor):

- the smallest singular value and the condition number of H, with lambda measured in percent
  (a column of dh/dlambda * 0.01 mV per %), so that all three columns are "mV per unit" with
  units of comparable size (1 mm, 1 %);
- the Cramer-Rao bounds of one sample, sqrt(diag(J^-1)) with the Fisher information
  J = H^T R^-1 H: the best standard deviation of q1, q2 (mm) and lambda (%) from one frame;
- the correlation of the q2 and lambda estimates (close to ±1 means range and reflectance are
  hard to tell apart, the weak direction of an intensity-based PSN);
- how many sensors are in the model's domain (|u| < r, eq. (2)); a position with fewer than 3
  makes H rank-deficient.

Usage: ``tools/observability.py [--config config/psn4.yaml] [--q1 12] [--q2 40 150] [--step 2]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from psn_daemon.config import load_config
from psn_daemon.model.measurement import SensorArray, measure

COLS = (0, 2, 4)   # q1, q2, lambda
LAM_UNIT = 0.01    # lambda measured in % for the singular values


def analyse(cfg_path: Path, q1_max: float, q2_lo: float, q2_hi: float, step: float) -> dict[str, np.ndarray]:
    cfg = load_config(cfg_path)
    arr = SensorArray.from_config(cfg)
    r_inv = 1.0 / cfg.r_diag()
    q1s = np.arange(-q1_max, q1_max + 1e-9, step)
    q2s = np.arange(q2_lo, q2_hi + 1e-9, step)
    shape = (q2s.size, q1s.size)
    out = {k: np.full(shape, np.nan) for k in ("smin", "cond", "sd_q1", "sd_q2", "sd_lam", "corr", "n_valid")}
    for i, q2 in enumerate(q2s):
        for j, q1 in enumerate(q1s):
            m = measure(np.array([q1, 0.0, q2, 0.0, 1.0]), arr)
            H = m.H[m.valid][:, COLS]
            out["n_valid"][i, j] = m.valid.sum()
            if H.shape[0] < 3:
                continue
            Hs = H * np.array([1.0, 1.0, LAM_UNIT]) * np.sqrt(r_inv[m.valid])[:, None]
            sv = np.linalg.svd(Hs, compute_uv=False)
            out["smin"][i, j] = sv[-1]
            out["cond"][i, j] = sv[0] / sv[-1]
            J = H.T @ (H * r_inv[m.valid][:, None])
            C = np.linalg.inv(J)
            sd = np.sqrt(np.diag(C))
            out["sd_q1"][i, j], out["sd_q2"][i, j], out["sd_lam"][i, j] = sd[0], sd[1], sd[2] * 100
            out["corr"][i, j] = C[1, 2] / (sd[1] * sd[2])
    out["q1"], out["q2"] = q1s, q2s
    return out


def main(argv: list[str] | None = None) -> int:
    root = Path(__file__).resolve().parent.parent
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=root / "config" / "psn4.yaml")
    ap.add_argument("--q1", type=float, default=12.0, help="|q1| range, mm")
    ap.add_argument("--q2", type=float, nargs=2, default=(40.0, 150.0), help="q2 range, mm")
    ap.add_argument("--step", type=float, default=2.0, help="grid step, mm")
    a = ap.parse_args(argv)
    res = analyse(a.config, a.q1, a.q2[0], a.q2[1], a.step)
    print(f"{a.config}: |q1| <= {a.q1:g} mm, q2 = {a.q2[0]:g}..{a.q2[1]:g} mm, lambda = 1, R = I")
    nv = res["n_valid"]
    print(f"sensors in the model's domain: min {int(np.nanmin(nv))}, max {int(np.nanmax(nv))} "
          f"(of {int(np.nanmax(nv))}) over {nv.size} grid points")
    print("\nper q2 row, over q1 (worst of the row):")
    print("   q2 mm   smin mV/unit   cond H   CRLB sd q1 mm   sd q2 mm   sd lambda %   corr(q2,lambda)")
    for i, q2 in enumerate(res["q2"]):
        if i % max(1, round(10.0 / a.step)) and i != len(res["q2"]) - 1:
            continue
        corr = res["corr"][i][np.nanargmax(np.abs(res["corr"][i]))]
        print(f"  {q2:6.1f}   {np.nanmin(res['smin'][i]):12.3f}   {np.nanmax(res['cond'][i]):6.1f}"
              f"   {np.nanmax(res['sd_q1'][i]):13.3f}   {np.nanmax(res['sd_q2'][i]):8.3f}"
              f"   {np.nanmax(res['sd_lam'][i]):11.3f}   {corr:+15.4f}")
    print("\nover the whole working range:")
    print(f"  smallest singular value (lambda in %): min {np.nanmin(res['smin']):.3f} mV per unit")
    print(f"  condition number of H:                 max {np.nanmax(res['cond']):.1f}")
    print(f"  one-sample CRLB: sd q1 <= {np.nanmax(res['sd_q1']):.3f} mm, sd q2 <= "
          f"{np.nanmax(res['sd_q2']):.3f} mm, sd lambda <= {np.nanmax(res['sd_lam']):.3f} %")
    print(f"  |corr(q2, lambda)| max {np.nanmax(np.abs(res['corr'])):.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
