"""Speed and memory benchmark of the simulator (issue: core). Prints ratios; asserts nothing.

    python -m benchmarks.perf            # full run (~1 min on 2 cores)
    python -m benchmarks.perf --quick    # smaller sizes

1. env steps/s through ``gym.make("DCMotorPID-v0")`` against a minimal pure-Python env of the same model
   (same ZOH motor and PID law in a plain loop over local variables, made through ``gym.make`` too, so both
   pay the same wrapper cost). Goal: ratio >= 0.5.
2. motor-substeps/s of the kernel (whole 1.5 s episode in one call, metrics streamed, no trace) at
   N = 1, 50, 1000, 10000 against a plain numpy version vectorised over N. Goal: >= 1e9 and >= 10x numpy
   at N >= 1000.
3. peak memory of a 10,000-motor 1.5 s batch run that records no trace (tracemalloc; goal O(N), << 100 MB).
"""

from __future__ import annotations

import argparse
import math
import time
import tracemalloc
from typing import Any

import gymnasium as gym
import numpy as np

import dcmotor_env
from dcmotor_env.batch import MotorBatch
from dcmotor_env.params import PRESETS, RAD_S_PER_RPM
from dcmotor_env.plant import zoh_coefficients


class PurePythonPIDEnv(gym.Env):
    """Baseline only: the smallest honest env of the same task, for the speed comparison."""

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
        self.c = tuple(float(x) for x in zoh_coefficients(PRESETS["paper"].motor, 1e-4)[:8])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        r = self.np_random
        w0 = r.uniform(500, 3000) * RAD_S_PER_RPM
        self.sp = r.uniform(0, 3000) * RAD_S_PER_RPM
        self.tl = r.uniform(0, 0.5)
        self.i, self.w = (self.tl + 5e-3 * w0) / 0.0382, w0
        self.integ, self.ep, self.k = 0.0, self.sp - w0, 0
        return np.array([self.ep, 0.0, 0.0], np.float32), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        g = np.clip(action, -1, 1)
        kp, ki, kd = (float(x) for x in 10.0 * np.expm1(np.log(1e3) * (g + 1) / 2) / 999.0)
        a11, a12, a21, a22, bv1, bv2, bt1, bt2 = self.c
        i, w, integ, ep, sp, tl = self.i, self.w, self.integ, self.ep, self.sp, self.tl
        d = 0.0
        iae = 0.0
        for _ in range(100):
            e = sp - w
            integ += e * 1e-4
            d = (e - ep) * 1e4
            ep = e
            v = kp * e + ki * integ + kd * d
            i, w = a11 * i + a12 * w + bv1 * v + bt1 * tl, a21 * i + a22 * w + bv2 * v + bt2 * tl
            iae += abs(e)
        self.i, self.w, self.integ, self.ep = i, w, integ, ep
        self.k += 1
        ok = math.isfinite(w) and abs(w) < 6283.0
        obs = np.array([sp - w, integ, d], np.float32) if ok else np.zeros(3, np.float32)
        return obs, -iae * 1e-4, not ok, self.k >= 150, {}


def env_steps_per_s(env_id: str, seconds: float) -> float:
    env = gym.make(env_id)
    env.reset(seed=0)
    a = np.array([0.0, 0.9, -0.5], np.float32)  # stable gains, full-length episodes
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(100):
            _, _, te, tr, _ = env.step(a)
            n += 1
            if te or tr:
                env.reset()
    return n / (time.perf_counter() - t0)


def numpy_batch(
    n: int, n_sub: int, gains: np.ndarray, w0: np.ndarray, sp: np.ndarray, tl: np.ndarray
) -> np.ndarray:
    """Plain numpy baseline of the same law (one vectorised step per substep); returns final speed."""
    a11, a12, a21, a22, bv1, bv2, bt1, bt2 = zoh_coefficients(PRESETS["paper"].motor, 1e-4)[:8]
    kp, ki, kd = gains.T
    w = w0.copy()
    i = (tl + 5e-3 * w0) / 0.0382
    integ = np.zeros(n)
    ep = sp - w0
    for _ in range(n_sub):
        e = sp - w
        integ += e * 1e-4
        v = kp * e + ki * integ + kd * (e - ep) * 1e4
        ep = e
        i, w = a11 * i + a12 * w + bv1 * v + bt1 * tl, a21 * i + a22 * w + bv2 * v + bt2 * tl
    return w


def batch_case(n: int, rng: np.random.Generator) -> tuple[list, np.ndarray]:
    scs = [dcmotor_env.Scenario.sample(rng) for _ in range(n)]
    gains = np.column_stack([rng.uniform(0.5, 3, n), rng.uniform(1, 10, n), rng.uniform(0, 0.02, n)])
    return scs, gains


def kernel_rate(
    n: int, level: str, repeats: int, rng: np.random.Generator, preset: str = "paper"
) -> tuple[float, np.ndarray]:
    """motor-substeps/s of one 1.5 s kernel call over n motors (best of ``repeats``), and final speeds."""
    scs, gains = batch_case(n, rng)
    mb = MotorBatch(PRESETS[preset], n, stats=level)
    best = math.inf
    for _ in range(repeats):
        mb.reset(scs)
        t0 = time.perf_counter()
        mb.advance(gains, 15000)
        best = min(best, time.perf_counter() - t0)
    return n * 15000 / best, mb.omega_rad_s / RAD_S_PER_RPM


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    secs = 1.0 if args.quick else 3.0
    # registered by import path (this module, also under ``python -m``): gymnasium's ``EnvCreator``
    # protocol wants a constructor that takes ``**kwargs``
    gym.register("DCMotorPurePython-v0", entry_point=f"{__name__}:{PurePythonPIDEnv.__name__}")
    dcmotor_env.simulate("trial1", (1, 1, 0), batch=False)  # compile / load the kernel cache
    dcmotor_env.simulate("trial1", np.ones((300, 3)), batch=True, record="none", features=False)

    print("== env steps/s through gym.make (one step = 0.01 s = 100 substeps) ==")
    ours = env_steps_per_s("DCMotorPID-v0", secs)
    pure = env_steps_per_s("DCMotorPurePython-v0", secs)
    print(f"DCMotorPID-v0        {ours:10.0f} steps/s")
    print(f"pure-Python baseline {pure:10.0f} steps/s")
    print(f"ratio ours/baseline  {ours / pure:10.2f}   (goal >= 0.5)")

    print("\n== batched kernel, one call per 1.5 s episode, no trace (motor-substeps/s) ==")
    print("   metrics streamed: 'none' = physics only, 'objective' = eq.-21 terms (the GA), 'full' = all")
    print(f"{'N':>6} {'none':>11} {'objective':>11} {'full':>11} {'numpy':>11} {'obj/numpy':>10}")
    sizes = (1, 50, 1000) if args.quick else (1, 50, 1000, 10000)
    for n in sizes:
        rates = {}
        for level in ("none", "objective", "full"):
            rates[level], w_kernel = kernel_rate(n, level, 3, np.random.default_rng(n))
        scs, gains = batch_case(n, np.random.default_rng(n))
        w0 = np.array([s.omega0_rpm for s in scs]) * RAD_S_PER_RPM
        sp = np.array([s.setpoint_at(0) for s in scs]) * RAD_S_PER_RPM
        tl = np.array([s.load_at(0) for s in scs])
        n_sub = 15000 if n >= 50 else 3000
        t0 = time.perf_counter()
        w_np = numpy_batch(n, n_sub, gains, w0, sp, tl)
        np_rate = n * n_sub / (time.perf_counter() - t0)
        if n_sub == 15000:  # the baseline is the same law: same answer
            np.testing.assert_allclose(w_np / RAD_S_PER_RPM, w_kernel, rtol=1e-6, atol=1e-6)
        print(
            f"{n:>6} {rates['none']:11.3e} {rates['objective']:11.3e} {rates['full']:11.3e} {np_rate:11.3e}"
            f" {rates['objective'] / np_rate:10.1f}"
        )

    print("\n== the realistic drive's kernel variant (current limit, encoder, ...) against the paper's ==")
    print(f"{'N':>6} {'paper':>11} {'realistic':>11} {'ratio':>7}   (objective level, motor-substeps/s)")
    for n in (50, 1000):
        paper, _ = kernel_rate(n, "objective", 3, np.random.default_rng(n))
        real, _ = kernel_rate(n, "objective", 3, np.random.default_rng(n), "realistic")
        print(f"{n:>6} {paper:11.3e} {real:11.3e} {paper / real:7.2f}")

    print("\n== peak memory, N motors x 1.5 s, no trace (tracemalloc, Python + numpy allocations) ==")
    for n in (1000, 10000) if not args.quick else (1000, 2000):
        scs, gains = batch_case(n, np.random.default_rng(0))
        tracemalloc.start()
        r = dcmotor_env.simulate(scs, gains, batch=True, record="none", features=False, stats="objective")
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        del r
        print(f"N = {n:>6}: peak {peak / 2**20:6.2f} MiB ({peak / n:.0f} B per motor; goal O(N), << 100 MB)")


if __name__ == "__main__":
    main()
