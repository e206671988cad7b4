"""Worst error of the kernel against the independent solve_ivp reference (``tests.reference``).

    python -m benchmarks.accuracy

Closed loop, both presets, several gain sets and conditions, 0.05 s each (500 controller steps, each
integrated by DOP853 at rtol 1e-10): prints the worst absolute and relative speed/current/voltage error.
"""

from __future__ import annotations

import argparse

import numpy as np

from dcmotor_env import Scenario, simulate
from dcmotor_env.params import get_preset
from tests.reference import closed_loop, options_of

CASES = [
    ("paper", (2.05, 10.0, 0.009), 500.0, 1500.0, 0.2),
    ("paper", (1.37, 10.0, 0.0025), 1000.0, 2000.0, 0.05),
    ("paper", (5.0, 2.0, 0.03), 2692.6, 2320.5, 0.061),
    ("paper", (0.5, 10.0, 0.0), 3000.0, 0.0, 0.5),
    ("realistic", (2.05, 10.0, 0.009), 500.0, 1500.0, 0.2),
    ("realistic", (8.0, 10.0, 0.04), 2500.0, 600.0, 0.4),
    ("realistic", (10.0, 10.0, 10.0), 500.0, 1500.0, 0.2),  # unstable gains, clipped: chatter
]


def main(argv: list[str] | None = None) -> None:
    argparse.ArgumentParser(description=__doc__).parse_args(argv)  # it takes no arguments: refuse typos
    worst = {"omega_rpm": 0.0, "current_a": 0.0, "voltage_v": 0.0}
    worst_rel = 0.0
    print(f"{'preset':>9} {'gains':>22} {'w0->sp (rpm)':>16} {'max|dw| rpm':>12} {'rel':>9}")
    for preset, gains, w0, sp, tl in CASES:
        sc = Scenario(w0, sp, tl, 0.05)
        r = simulate(sc, gains, preset=preset)
        # every drive option of the preset (the realistic one's current limit, encoder, filter,
        # derivative on the measurement and bumpless start too, not only its voltage limit)
        w, i, v, _ = closed_loop(w0, sp, tl, gains, sc.n_substeps, **options_of(get_preset(preset)))
        dw = float(np.max(np.abs(r.omega_rpm - w)))
        rel = dw / float(np.max(np.abs(w)))
        worst["omega_rpm"] = max(worst["omega_rpm"], dw)
        worst["current_a"] = max(worst["current_a"], float(np.max(np.abs(r.current_a - i))))
        worst["voltage_v"] = max(worst["voltage_v"], float(np.max(np.abs(r.voltage_v - v))))
        worst_rel = max(worst_rel, rel)
        print(f"{preset:>9} {gains!s:>22} {f'{w0:g}->{sp:g}':>16} {dw:12.3e} {rel:9.2e}")
    print(
        f"worst: speed {worst['omega_rpm']:.3e} rpm (relative {worst_rel:.2e}), current"
        f" {worst['current_a']:.3e} A, voltage {worst['voltage_v']:.3e} V"
    )


if __name__ == "__main__":
    main()
