"""Physics validation numbers of the rig: prints one JSON object.

isotropic vs anisotropic open-ground speed, fitted speed exponents, the straight-pipe
speed × amplitude × κ table with wall forces, and the energy-balance error.
"""

import argparse

from snakeop.experiments.bench import emit, machine_info
from snakeop.experiments.validation import energy_balance, fit_speed_exponents, open_ground_speed, passage_table

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--save", action="store_true", help="also write docs/bench/physics_validation.json")
    args = ap.parse_args()
    machine = machine_info()
    iso = {f"A={a}": {"isotropic_m_s": open_ground_speed(a, 0.5, isotropic=True), "anisotropic_m_s": open_ground_speed(a, 0.5)}
           for a in (0.12, 0.18, 0.5)}
    fit = fit_speed_exponents()
    table = passage_table(clearances=(1.05, 1.1, 1.2, 1.4, 1.6, 1.8), amplitudes=(0.05, 0.1, 0.2, 0.35, 0.5), cycles=3)
    table_short_wave = passage_table(clearances=(1.05, 1.1, 1.2, 1.4, 1.6, 1.8), amplitudes=(0.1, 0.2, 0.35, 0.5),
                                     phase_lag_rad=-1.5, cycles=3)
    emit("physics_validation", {"isotropic_vs_anisotropic": iso, "speed_exponents": fit, "pipe_table_phi_-0.6": table,
                                "pipe_table_phi_-1.5": table_short_wave,
                                "energy_balance": energy_balance(duration_s=4.0)}, machine=machine, save=args.save)
