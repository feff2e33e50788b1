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
# # Orbital stability of the closed-loop gait, and the incremental gain of the residual
#
# Floquet multipliers of the stroboscopic (gait-phase) Poincaré map by central
# differences on MuJoCo (`snakeop.analysis.stability`), for the fixed serpenoid gait on
# open ground and in straight pipes (κ = 1.4, 1.8), plus an open-loop gait that fits
# the κ = 1.8 pipe; then the analytic and measured incremental gain of the bounded
# correction path.
#
# Environment: `SNAKEOP_NB_OUT` (figure directory, default a temp dir),
# `SNAKEOP_NB_FULL=1` (full velocity state in the pipes too; slower).

# %%
import json
import os
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from snakeop.analysis.stability import (
    RigPeriodMap,
    empirical_incremental_gain,
    floquet_multipliers,
    incremental_gain_bound,
)
from snakeop.control.fixed import fixed_serpenoid, OpenLoopSerpenoid
from snakeop.dynamics.scene import SceneParams

OUT = Path(os.environ.get("SNAKEOP_NB_OUT") or tempfile.mkdtemp(prefix="snakeop_stability_"))
OUT.mkdir(parents=True, exist_ok=True)
FULL = os.environ.get("SNAKEOP_NB_FULL", "0") == "1"
PIPE_REDUCED = "x+y+heading+shape+velocity" if FULL else "x+y+heading+shape"
print("figures ->", OUT, "| full:", FULL)

# %% [markdown]
# ## Open ground: x, y and heading are neutral
# The reduced map includes the three symmetry coordinates as a check: their block must
# give multipliers ≈ 1 and must not feed back (coupling ≈ 0).

# %%
t0 = time.time()
pm_open = RigPeriodMap(SceneParams(walls=False, length_m=3.0), fixed_serpenoid, n_settle_cycles=8,
                       reduced="x+y+heading+shape+velocity")
res = {}
res["open_ground"] = floquet_multipliers(eps=(1e-5, 1e-4), period_map=pm_open)
if FULL:  # the 10x step check (also in tests/test_stability.py)
    res["open_ground_eps10"] = floquet_multipliers(eps=(1e-4, 1e-3), period_map=pm_open)
for k in [k for k in res if k.startswith("open_ground")]:
    print(k, json.dumps(res[k].summary()))
print(f"{time.time() - t0:.1f} s")

# %% [markdown]
# ## Straight pipes, fixed gait
# Only x is neutral. The fixed open-space gait is far wider than these pipes: it is
# pressed against both walls, the supervisor intervenes, and the settled motion is not
# periodic (the return residual stays large); the one-period linearisation then shows
# the finite-time growth of an aperiodic, stick-slip motion rather than an orbit's
# stability.

# %%
t0 = time.time()
for kappa in (1.4, 1.8):
    pm = RigPeriodMap(SceneParams(clearance=kappa, length_m=3.0), fixed_serpenoid, n_settle_cycles=6,
                      reduced=PIPE_REDUCED)
    res[f"pipe_{kappa}_fixed"] = floquet_multipliers(period_map=pm)
    print(f"kappa={kappa}", json.dumps(res[f"pipe_{kappa}_fixed"].summary()))
    print("   settle residuals per period:", np.round(pm.settle_residuals, 4).tolist())
print(f"{time.time() - t0:.1f} s")

# %% [markdown]
# ## A gait that fits the κ = 1.8 pipe (open loop, A = 0.2 rad, φ = −1.2 rad)
# This one settles onto a periodic orbit (return residual ~1e-4) without touching the
# walls: y and heading are then locally neutral too (multipliers ≈ 1), as on open
# ground. Gaits with intermittent wall contact make P non-smooth at the ε scale (the
# multipliers then change with ε): see the module docstring.

# %%
t0 = time.time()
pm_fit = RigPeriodMap(SceneParams(clearance=1.8, length_m=3.0),
                      lambda: OpenLoopSerpenoid(amplitude_rad=0.2, phase_lag_rad=-1.2), n_settle_cycles=6,
                      reduced=PIPE_REDUCED)
res["pipe_1.8_fitted_open_loop"] = floquet_multipliers(period_map=pm_fit)
if FULL:
    res["pipe_1.8_fitted_open_loop_eps10"] = floquet_multipliers(eps=(1e-4, 1e-3), period_map=pm_fit)
for k in [k for k in res if k.startswith("pipe_1.8_fitted")]:
    print(k, json.dumps(res[k].summary()))
print(f"{time.time() - t0:.1f} s")

# %%
fig, axs = plt.subplots(1, 3, figsize=(12, 4))
th = np.linspace(0, 2 * np.pi, 200)
for ax, key in zip(axs, ("open_ground", "pipe_1.8_fitted_open_loop", "pipe_1.8_fixed")):
    r = res[key]
    ax.plot(np.cos(th), np.sin(th), "k", lw=0.6)
    ax.plot(r.nonneutral_multipliers.real, r.nonneutral_multipliers.imag, "o", ms=4, label="non-neutral")
    ax.plot(r.neutral_multipliers.real, r.neutral_multipliers.imag, "x", ms=8, label="neutral")
    lim = max(1.2, 1.1 * float(np.abs(r.multipliers).max()))
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_title(f"{key}\nmax|λ| non-neutral = {r.max_abs_nonneutral:.3g}", fontsize=9)
axs[0].legend(fontsize=8)
fig.tight_layout()
fig.savefig(OUT / "floquet_multipliers.png", dpi=110)
plt.close(fig)

# %% [markdown]
# ## Incremental gain of the bounded residual (per tick, field -> projected command)

# %%
t0 = time.time()
bound = incremental_gain_bound()
emp = empirical_incremental_gain(n_states=6, n_random=6, seed=0)
gain = {"analytic_bound": bound.gain, "product_bound": bound.product_bound, "a_max_rad": bound.a_max_rad,
        "sampling_norm": bound.sampling_norm, "factors": bound.factors,
        "large_signal_bound_rad": bound.large_signal_bound_rad,
        "empirical_max_ratio": emp.max_ratio, "empirical_over_bound": emp.max_ratio / bound.gain,
        "empirical_random_states_max": float(emp.ratios[:-7].max()), "n_pairs": emp.n_pairs}
print(json.dumps(gain, indent=1))
print(f"{time.time() - t0:.1f} s")

fig, ax = plt.subplots(figsize=(6, 3.5))
ax.hist(emp.ratios, bins=30)
ax.axvline(bound.gain, color="r", label=f"analytic bound {bound.gain:.2f}")
ax.set_xlabel("||Δq_cmd|| / ||Δu||")
ax.set_ylabel("pairs")
ax.legend()
fig.tight_layout()
fig.savefig(OUT / "incremental_gain.png", dpi=110)
plt.close(fig)

# %%
summary = {k: v.summary() for k, v in res.items()}
summary["incremental_gain"] = gain
(OUT / "stability_summary.json").write_text(json.dumps(summary, indent=1, default=float))
print("wrote", sorted(p.name for p in OUT.iterdir()))
