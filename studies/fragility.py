"""Fragile references: the conditions on which the GA oracle's J is a cliff of eq. 21, and how controllers
fare with and without them (docs/metrics.md, "Fragile references").

    python -m studies.fragility --scenarios heldout:300:2027 --controllers lstm,gain-table,ann
                                    [--load-change 0.01] [--factor 3] [--schedules G] [--preset paper]
                                    [--out DIR]

For every scenario the benchmark's ``ga-oracle`` (``agents.ga.GAOracleController``: its config and its
seed, so J_oracle is the bench's) tunes constant gains. Those gains are then run again three ways:
with the load torque scaled by ``1 - c`` and by ``1 + c`` (``--load-change c``), and scored one decision
(0.01 s) before the end. A scenario is *fragile* when the worst of the three costs more than
``--factor`` times J_oracle. The oracle then stands on a cliff, and a controller with constant gains
lands on one side of it or the other by a hair. Prints, per controller, the
ratio summaries (``experiments.summary``) over all scenarios, the robust ones and the fragile ones, and
writes DIR/fragility.json. J_ref is always J_oracle: a scenario file's ``reference_objective`` is not used.

``--schedules G`` also asks, for every fragile step, whether the cliff is one of constant gains only: CMA-ES
(``cma``, G generations) searches gain *schedules* (``SCHEDULE_PHASES`` piecewise-constant phases, in the
env's action coordinates, starting from the oracle's constant gains) for the lowest worst-case J over the
nominal run and wider perturbations than the oracle's: the load x (1 -/+ ``SCHEDULE_LOAD_CHANGE``) and the
horizon 0.01 s and ``SCHEDULE_MARGIN_S`` shorter (``robust_schedule``). A schedule whose worst case is
below J_oracle is a time-varying controller that beats the oracle on that condition with a margin on
both sides of the cliff: what an adaptive scheduler could do there."""

from __future__ import annotations

import argparse
import json
import math
import numbers
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

import dcmotor_env
from agents.ga import GAOracleController, labeller, tune_many
from agents.registry import parse_specs
from dcmotor_env.actions import ActionMap
from dcmotor_env.evaluation import by_controller, evaluate
from dcmotor_env.files import atomic_write_text, output_folder
from dcmotor_env.metrics import SETTLE_BAND
from dcmotor_env.params import CONTROL_DT_S, get_preset
from dcmotor_env.scenario import Scenario
from experiments import summary as sm
from experiments.bench import parse_scenarios
from experiments.cli import user_errors

LOAD_CHANGE = 0.01
FACTOR = 3.0
#: phase boundaries of ``robust_schedule``'s gain schedules, as fractions of the horizon: short phases
#: early (the transient), long ones late (the approach to the band)
SCHEDULE_PHASES = (0.0, 0.02, 1 / 15, 0.2, 0.4, 2 / 3, 1.0)
#: the perturbations a schedule must survive, wider than those that define "fragile": a schedule tuned
#: only to the oracle's +-1 % and one decision moves the cliff's edge by a decision or two, no more
SCHEDULE_LOAD_CHANGE = 0.05
SCHEDULE_MARGIN_S = 0.2


def scaled_load(sc: Scenario, factor: float) -> Scenario:
    """``sc`` with its load torque (constant or profile) multiplied by ``factor``."""
    d = sc.to_dict()
    tl = d["load_torque_nm"]
    d["load_torque_nm"] = [[t, v * factor] for t, v in tl] if isinstance(tl, list) else tl * factor
    return Scenario.from_dict(d)


def check_load_change(load_change: float) -> None:
    if not 1e-6 <= load_change < 1.0:
        raise ValueError(f"load_change = {load_change!r}: must be in [1e-6, 1)")


def check(load_change: float, factor: float) -> None:
    check_load_change(load_change)
    if not 1.0 < factor < math.inf:
        raise ValueError(f"factor = {factor!r}: must be a finite number > 1")


def shortened(sc: Scenario, by_s: float = CONTROL_DT_S) -> Scenario | None:
    """``sc`` scored ``by_s`` earlier (None when that leaves no horizon or cuts off a profile's change)."""
    d = sc.to_dict()
    d["duration_s"] = round(sc.duration_s - by_s, 9)
    try:
        return Scenario.from_dict(d) if d["duration_s"] > 0 else None
    except ValueError:
        return None


def perturbed(
    sc: Scenario, load_change: float, earlier_s: Sequence[float] = (CONTROL_DT_S,)
) -> dict[str, Scenario]:
    """The runs that test ``sc``'s reference, by name: the load x (1 -/+ ``load_change``) and the horizon
    each of ``earlier_s`` shorter (left out where :func:`shortened` leaves none; 0 is no run)."""
    out = {f"load x{f:g}": scaled_load(sc, f) for f in (1.0 - load_change, 1.0 + load_change)}
    for by in sorted(set(earlier_s)):
        short = shortened(sc, by) if by > 0 else None
        if short is not None:
            out[f"{by:g} s earlier"] = short
    return out


def _duration_groups(scs: Sequence[Scenario]) -> list[list[int]]:
    """Indices of ``scs`` grouped by duration (the kernel and the batched GA take one duration at a time)."""
    return [[i for i, s in enumerate(scs) if s.duration_s == d] for d in sorted({s.duration_s for s in scs})]


def _objectives(scs: Sequence[Scenario], gains: np.ndarray, preset: str) -> np.ndarray:
    """eq. 21 of constant ``gains[i]`` on ``scs[i]``."""
    out = np.empty(len(scs))
    for idx in _duration_groups(scs):
        roll = dcmotor_env.simulate(
            [scs[i] for i in idx], gains[idx], preset=preset, batch=True, record="none", stats="objective"
        )
        out[idx] = roll.objective
    return out


def oracle_fragility(
    scenarios: Sequence[Scenario],
    preset: str = "paper",
    *,
    load_change: float = LOAD_CHANGE,
    factor: float = FACTOR,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """Per scenario: the oracle's gains and J; the worst J of those gains with the load x (1 -/+
    load_change) and scored one decision (0.01 s) earlier (``perturbed``); and whether that is more than
    ``factor`` times J (``fragile``)."""
    check(load_change, factor)
    scs = list(scenarios)
    # the bench's ga-oracle, batched: its config and its seed for an episode reset with ``seed``
    oracle = GAOracleController()
    gains = np.empty((len(scs), 3))
    for idx in _duration_groups(scs):  # a condition's result does not depend on its group
        seeds = [oracle.seed_sequence(seed) for _ in idx]
        res = tune_many([scs[i] for i in idx], seeds, preset, config=oracle.settings or labeller(preset))
        gains[idx] = [r.gains for r in res]
    gains = oracle.applied_gains(gains)  # J of the gains it acts with
    j = _objectives(scs, gains, preset)
    worse = np.zeros_like(j)
    per = [perturbed(s, load_change) for s in scs]
    for name in dict.fromkeys(k for p in per for k in p):  # each kind of run once, in order
        idx = [i for i, p in enumerate(per) if name in p]
        worse[idx] = np.maximum(worse[idx], _objectives([per[i][name] for i in idx], gains[idx], preset))
    horizon = np.array([f"{CONTROL_DT_S:g} s earlier" in p for p in per], dtype=bool)
    return {
        "gains": gains,
        "objective": j,
        "perturbed": worse,
        "fragile": worse > factor * j,
        "horizon_tested": horizon,
    }


def _in_band_from_start(sc: Scenario) -> bool:
    """A step whose initial speed is already inside its settling band: rise and settling times are 0, so J
    is only the overshoot and the last sample's error (a degenerate case of eq. 21; docs/metrics.md)."""
    sp = sc.setpoint_at(0.0)
    return abs(sc.omega0_rpm - sp) <= SETTLE_BAND * abs(sp)


def robust_schedule(
    sc: Scenario,
    gains: Sequence[float] | np.ndarray,
    preset: str = "paper",
    *,
    load_change: float = SCHEDULE_LOAD_CHANGE,
    margin_s: float = SCHEDULE_MARGIN_S,
    generations: int = 200,
    popsize: int = 24,
    seed: int = 0,
) -> dict[str, Any]:
    """The gain schedule (piecewise constant on ``SCHEDULE_PHASES``) with the lowest worst-case J over the
    nominal run, the load x (1 -/+ ``load_change``), and the horizon one decision and ``margin_s`` shorter,
    found by CMA-ES (seeded by ``seed``) from the constant ``gains``. Returns the schedule (n_steps, 3),
    its nominal J (``objective``), that worst case (``perturbed_objective``) and the runs it covers
    (``runs``: a horizon that leaves none is not run). ``sc`` must be a step (one set-point)."""
    import cma

    from agents.ga import global_rng_untouched

    check_load_change(load_change)
    if not (
        isinstance(margin_s, (int, float)) and not isinstance(margin_s, bool) and 0.0 <= margin_s < math.inf
    ):
        raise ValueError(f"margin_s = {margin_s!r}: must be a finite number >= 0")
    for name, val, lo in (("generations", generations, 1), ("popsize", popsize, 2), ("seed", seed, 0)):
        if isinstance(val, bool) or not isinstance(val, numbers.Integral) or val < lo:
            raise ValueError(f"{name} = {val!r}: must be an int >= {lo}")
    g0 = np.asarray(gains, dtype=np.float64)
    if g0.shape != (3,) or not np.all(np.isfinite(g0)):
        raise ValueError(f"gains = {gains!r}: must be 3 finite numbers (Kp, Ki, Kd)")
    if not sc.is_step:
        raise ValueError(f"robust_schedule: {sm.describe(sc.to_dict(), 0)[3:]} is not a step (one set-point)")
    plant = get_preset(preset)
    n = sc.grid(plant)[0]
    cuts = sorted({round(f * n) for f in SCHEDULE_PHASES})
    k = len(cuts) - 1
    amap = ActionMap()
    runs = {"nominal": (sc, n)}
    earlier = (CONTROL_DT_S, round(margin_s / CONTROL_DT_S) * CONTROL_DT_S)
    runs.update({k: (s, s.grid(plant)[0]) for k, s in perturbed(sc, load_change, earlier).items()})

    def schedules(x: np.ndarray) -> np.ndarray:
        g = amap.to_gains(np.asarray(x).reshape(len(x), k, 3))  # clipped to [-1, 1] by the map
        out = np.empty((len(x), n, 3))
        for p in range(k):
            out[:, cuts[p] : cuts[p + 1]] = g[:, p, None, :]
        return out

    def objectives(x: np.ndarray) -> np.ndarray:
        sch = schedules(x)
        return np.array(
            [
                dcmotor_env.simulate(
                    [s] * len(x),
                    sch[:, :m],
                    preset=preset,
                    batch=True,
                    record="none",
                    stats="objective",
                    features=False,
                ).objective
                for s, m in runs.values()
            ]
        )

    x0 = np.tile(np.asarray(amap.to_action(g0), dtype=np.float64), k)
    best_x, best = x0, objectives(x0[None])[:, 0]
    with global_rng_untouched():  # cma seeds numpy's global generator
        es = cma.CMAEvolutionStrategy(
            x0, 0.05, {"popsize": int(popsize), "seed": int(seed) + 1, "verbose": -9, "bounds": [-1.0, 1.0]}
        )
        for _ in range(int(generations)):
            xs = np.asarray(es.ask())
            js = objectives(xs)
            worst = js.max(axis=0)
            es.tell(list(xs), list(np.log(np.maximum(worst, 1e-300))))
            i = int(np.argmin(worst))
            if worst[i] < best.max():
                best_x, best = xs[i].copy(), js[:, i]
    return {
        "schedule": schedules(best_x[None])[0],
        "objective": float(best[0]),
        "perturbed_objective": float(best.max()),
        "runs": list(runs),
    }


def run(
    controllers: Sequence[str],
    scenarios: str,
    preset: str = "paper",
    *,
    load_change: float = LOAD_CHANGE,
    factor: float = FACTOR,
    workers: int | None = None,
    out: str | Path | None = None,
    schedules: int = 0,
) -> dict[str, Any]:
    check(load_change, factor)
    if isinstance(schedules, bool) or not isinstance(schedules, int) or schedules < 0:
        raise ValueError(f"schedules = {schedules!r}: must be an int >= 0 (CMA-ES generations; 0: no search)")
    sset = parse_scenarios(scenarios)
    scs = sset.scenarios
    plant = get_preset(preset)
    specs = parse_specs(list(controllers))
    for s in specs:
        s.build(plant)  # fail fast on a bad name or artifact, before the oracle's work
    folder = output_folder(out) if out is not None else None
    t0 = time.perf_counter()
    frag = oracle_fragility(scs, preset, load_change=load_change, factor=factor)
    t_oracle = time.perf_counter() - t0
    runs = evaluate(specs, scs, plant, workers=workers)
    fragile = frag["fragile"]
    names = [sm.describe(s.to_dict(), i) for i, s in enumerate(scs)]
    ref = frag["objective"]
    result: dict[str, Any] = {
        "scenarios": sset.source,
        "preset": preset,
        "load_change": load_change,
        "factor": factor,
        "n": len(scs),
        "n_fragile": int(fragile.sum()),
        "fragile": [names[i] for i in np.flatnonzero(fragile)],
        # a profile that changes in its last 0.01 s (or a 0.01 s scenario) is not scored earlier
        "horizon_untested": [names[i] for i in np.flatnonzero(~frag["horizon_tested"])],
        "oracle_seconds": t_oracle,
        "controllers": {},
        "per_scenario": [
            {"scenario": n, "oracle_objective": float(a), "perturbed_objective": float(b), "fragile": bool(f)}
            for n, a, b, f in zip(names, ref, frag["perturbed"], fragile, strict=True)
        ],
    }
    if schedules:
        result["schedule_search"] = {
            "generations": schedules,
            "phases": list(SCHEDULE_PHASES),
            "load_change": SCHEDULE_LOAD_CHANGE,
            "margin_s": SCHEDULE_MARGIN_S,
            "seed": 0,
        }
        result["schedules"] = []
        result["schedules_not_searched"] = [names[i] for i in np.flatnonzero(fragile) if not scs[i].is_step]
        for i in (i for i in np.flatnonzero(fragile) if scs[i].is_step):
            ss = result["schedule_search"]  # what is recorded is what is run
            r = robust_schedule(
                scs[i],
                frag["gains"][i],
                preset,
                load_change=ss["load_change"],
                margin_s=ss["margin_s"],
                generations=schedules,
                seed=ss["seed"],
            )
            result["schedules"].append(
                {
                    "scenario": names[i],
                    "oracle_objective": float(ref[i]),
                    "oracle_perturbed_objective": float(frag["perturbed"][i]),
                    "objective": r["objective"],
                    "perturbed_objective": r["perturbed_objective"],
                    "runs": r["runs"],
                    "in_band_from_start": _in_band_from_start(scs[i]),
                    "schedule": r["schedule"].tolist(),
                }
            )
    for label, rs in by_controller(runs).items():
        j = np.array([r.objective for r in rs])
        parts: dict[str, Any] = {}
        for part, m in (("all", np.ones_like(fragile)), ("robust", ~fragile), ("fragile", fragile)):
            if m.any():
                parts[part] = sm.ratio_stats(j[m], ref[m], [n for n, k in zip(names, m, strict=True) if k])
        result["controllers"][label] = parts
    if folder is not None:
        atomic_write_text(folder / "fragility.json", json.dumps(result, indent=1, allow_nan=False) + "\n")
    return result


def report(result: dict[str, Any]) -> str:
    lines = [
        f"{result['scenarios']}: {result['n_fragile']} of {result['n']} fragile (the oracle's gains cost more"
        f" than {result['factor']:g}x its J with the load {100 * result['load_change']:g} % off"
        " or 0.01 s less)",
        f"{'controller':<14} {'part':<8} {'n':>4} {'gmean J/J_oracle':>16} {'<=1.1x':>7} {'worst':>9}"
        "  worst scenario",
    ]
    for label, parts in result["controllers"].items():
        for part, st in parts.items():
            lines.append(
                f"{label:<14} {part:<8} {st['n']:>4} {st['geomean_ratio']:>16.3g} {st['within_1.1']:>7.0%}"
                f" {st['worst_ratio']:>9.3g}  {st['worst_scenario']}"
            )
    lines += [f"  fragile: {n}" for n in result["fragile"][:50]]
    if "schedule_search" in result:
        ss = result["schedule_search"]
        lines.append(
            f"  schedules (CMA-ES, {ss['generations']} generations): worst J over the load"
            f" x(1 -/+ {ss['load_change']:g}) and the horizon 0.01 s and {ss['margin_s']:g} s shorter"
        )
    for r in result.get("schedules", []):
        lines.append(
            f"  schedule: {r['scenario']}: oracle J {r['oracle_objective']:.3g} (perturbed"
            f" {r['oracle_perturbed_objective']:.3g}), schedule J {r['objective']:.3g} (worst"
            f" {r['perturbed_objective']:.3g})"
            + (
                "; in the band from t = 0: J is overshoot + last error only"
                if r["in_band_from_start"]
                else ""
            )
        )
    lines += [f"  no schedule searched (not a step): {n}" for n in result.get("schedules_not_searched", [])]
    lines += [
        f"  not scored 0.01 s earlier (a change in its last 0.01 s): {n}" for n in result["horizon_untested"]
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", required=True, help="trials | heldout:N:SEED[:LO-HI] | FILE.json")
    ap.add_argument("--controllers", required=True, help="comma-separated, as for dcmotor bench")
    ap.add_argument("--preset", default="paper", choices=["paper", "realistic"])
    ap.add_argument(
        "--load-change", type=float, default=LOAD_CHANGE, help="relative load change (0.01: 1 %%)"
    )
    ap.add_argument("--factor", type=float, default=FACTOR, help="J increase that makes a reference fragile")
    ap.add_argument(
        "--schedules",
        type=int,
        default=0,
        metavar="G",
        help="search robust gain schedules on the fragile steps (G CMA-ES generations; 0: off)",
    )
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--out", default=None, help="folder for fragility.json")
    a = ap.parse_args(argv)
    if a.workers is not None and a.workers < 1:  # checked before the oracle's tuning, naming the flag
        ap.exit(2, f"studies.fragility: --workers {a.workers}: must be an int >= 1\n")
    try:
        res = run(
            a.controllers.split(","),
            a.scenarios,
            a.preset,
            load_change=a.load_change,
            factor=a.factor,
            workers=a.workers,
            out=a.out,
            schedules=a.schedules,
        )
    except user_errors() as e:
        print(f"studies.fragility: {e}", file=sys.stderr)
        return 2
    print(report(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
