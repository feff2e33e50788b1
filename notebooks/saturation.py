# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Saturation statistics: where `sat` and the projection act, and the margins left
#
# Short traversals of the open-space default wave, the tuned nominal (the fixed baseline)
# and the impedance-only baseline in a straight
# pipe (κ = 1.4 and 1.8), then `snakeop.analysis.saturation.saturation_report`: how
# often and where the smooth saturation and the OSQP projection are active, the torque
# margin (peak − |τ|) and the clearance margin (half width − |lateral offset| − radius of
# every link centre). Environment: `SNAKEOP_NB_OUT` (figure directory, default a temp
# dir), `SNAKEOP_NB_SECONDS` (trial length, default 6 s).

# %%
import json
import os
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

from snakeop.analysis.saturation import plot_saturation, saturation_report
from snakeop.control.loop import LoopConfig, run_traversal
from snakeop.control.registry import make_controller
from snakeop.dynamics.rig import Rig
from snakeop.dynamics.scene import SceneParams, build_scene

OUT = Path(os.environ.get("SNAKEOP_NB_OUT") or tempfile.mkdtemp(prefix="snakeop_saturation_"))
OUT.mkdir(parents=True, exist_ok=True)
SECONDS = float(os.environ.get("SNAKEOP_NB_SECONDS", "6"))
print("figures ->", OUT)

# %%
t0 = time.time()
reports = {}
for kappa in (1.4, 1.8):
    scene = build_scene(SceneParams(clearance=kappa, length_m=1.0))
    logs = {}
    # the open-space default wave, the tuned nominal (the fixed baseline) and the impedance baseline
    for name in ("fixed_open_space", "fixed", "impedance"):
        logs[name] = run_traversal(Rig(scene, seed=1), make_controller(name), config=LoopConfig(time_limit_s=SECONDS),
                                   seed=1)
    reports[kappa] = saturation_report(logs)
print(f"{time.time() - t0:.1f} s")

# %%
for kappa, rep in reports.items():
    for name, r in rep.items():
        c = r["clearance"]
        print(f"kappa={kappa} {name:9s} sat any {r['sat']['any_frac']:.3f} | proj {r['projection']['active_frac']:.3f}"
              f" | torque margin min {r['torque']['min_margin_nm']:.3f} p5 {r['torque']['p5_margin_nm']:.3f} N m"
              f" (near limit {r['torque']['near_limit_frac']:.3f})"
              f" | clearance min {1e3 * c['min_margin_m']:.2f} p5 {1e3 * c['p5_margin_m']:.2f} mm"
              f" | wall contact {r['wall']['contact_frac']:.2f}")

# %%
paths = []
for kappa, rep in reports.items():
    paths += plot_saturation(rep, OUT, prefix=f"saturation_k{kappa}")
slim = {str(k): {n: {kk: (vv if not isinstance(vv, dict) else {a: b for a, b in vv.items() if "quantiles" not in a})
                      for kk, vv in r.items()} for n, r in rep.items()} for k, rep in reports.items()}
(OUT / "saturation_summary.json").write_text(json.dumps(slim, indent=1))
print("wrote", [p.name for p in paths])
