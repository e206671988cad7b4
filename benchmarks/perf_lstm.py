"""Latency of one closed-loop decision of the learned controllers (issue: LSTM). Prints; asserts nothing.

    python -m benchmarks.perf_lstm

Reference: a plain torch ``nn.LSTM`` step (LSTM(128) -> LSTM(64) -> Linear(3), batch 1, one time step,
state carried) against ``LSTMController.act`` (feature standardisation, the numpy LSTM step, gains ->
action). Goal: ratio <= 0.75. Then the closed-loop phase: a CMA-ES generation in 1 and 2 processes, and
one process's 8 candidates sharing the harness's vector env (as the phase scores them) against one
harness call each (as it did before), side by side, with a check that the objectives are the same.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from agents.models import build_torch


def per_call(fn: Callable[[], object], n: int) -> float:
    fn()
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best


def main(argv: list[str] | None = None) -> None:
    argparse.ArgumentParser(description=__doc__).parse_args(argv)  # it takes no arguments: refuse typos
    import torch

    from agents.lstm import LSTMController

    torch.manual_seed(0)
    ctrl = LSTMController.load()  # the shipped checkpoint
    cfg = ctrl.model_config
    model = build_torch(cfg).eval()  # plain torch, same sizes
    x = torch.randn(1, 1, cfg.n_features)
    state: list = [None] * len(cfg.hidden)

    def torch_step() -> None:
        with torch.no_grad():
            h = x
            for k, layer in enumerate(model.lstm):
                h, state[k] = layer(h, state[k])
            model.head(h)

    t_torch = per_call(torch_step, 2000)
    f = np.random.default_rng(0).normal(size=(1, cfg.n_features)).astype(np.float32)
    t_np = per_call(lambda: ctrl.net.step(f), 5000)
    info = _info(1)
    t_ctrl = per_call(lambda: ctrl.act(None, info), 5000)  # type: ignore[arg-type]
    print(f"torch nn.LSTM step (batch 1):       {t_torch * 1e6:7.1f} us")
    print(f"numpy LSTM step:                    {t_np * 1e6:7.1f} us")
    print(f"LSTMController.act (full decision): {t_ctrl * 1e6:7.1f} us")
    print(f"ratio act / torch step: {t_ctrl / t_torch:.2f} (goal <= 0.75)")
    n = 1024
    vinfo = _info(n)
    t_b = per_call(lambda: ctrl.act(None, vinfo), 200)  # type: ignore[arg-type]
    print(f"LSTMController.act, {n} envs batched: {t_b * 1e6:7.0f} us ({t_b / n * 1e6:.2f} us per env)")
    closed_loop_generations(ctrl)


def _info(n: int) -> dict:
    """A real info dict (every entry a controller may read) after 5 steps of ``n`` envs on Trial 1."""
    from dcmotor_env.scenario import Scenario
    from dcmotor_env.vector import DCMotorPIDVectorEnv

    venv = DCMotorPIDVectorEnv(num_envs=n)
    venv.reset(seed=0, options={"scenarios": [Scenario.trial(1)] * n})
    for _ in range(5):
        _, _, _, _, info = venv.step(np.zeros((n, 3)))
    venv.close()
    return info if n > 1 else {k: v[0] for k, v in info.items() if not k.startswith("_")}


def closed_loop_generations(ctrl: object, generations: int = 40) -> None:
    from dataclasses import replace

    from agents import checkpoint as ck
    from agents.closed_loop import (
        ClosedLoopConfig,
        finetune_head,
        head_objectives,
        head_vector,
        training_profiles,
        with_head,
    )
    from agents.lstm import LSTMController
    from dcmotor_env.evaluation import evaluate
    from dcmotor_env.scenario import Scenario

    weights, meta = ck.load(ctrl.path)  # type: ignore[attr-defined]
    shipped = ClosedLoopConfig(**meta["results"]["closed_loop"]["config"])
    cfg = replace(shipped, generations=generations, val_every=generations, n_val=16)
    train, val = Scenario.heldout(256, 31), Scenario.heldout(16, 32)

    def ref(scs: list[Scenario]) -> np.ndarray:  # the shipped head's own J: ratios start at 1
        return np.array([r.objective for r in evaluate([("c", ctrl)], scs)])  # type: ignore[list-item]

    ref_t, ref_v = ref(train), ref(val)
    out, secs = {}, {}
    for w in (1, 2):
        t0 = time.perf_counter()
        out[w], _ = finetune_head(
            lambda x: LSTMController(x, meta), weights, "paper", train, ref_t, val, ref_v, cfg, 0, workers=w
        )
        secs[w] = (time.perf_counter() - t0) / generations
    same = all(np.array_equal(out[1][k], out[2][k]) for k in out[1])
    print(
        f"closed-loop CMA-ES generation (batch {cfg.batch}, population {cfg.popsize}, profiles"
        f" {cfg.profile_share}): 1 process {secs[1]:.3f} s, 2 processes {secs[2]:.3f} s;"
        f" ratio {secs[1] / secs[2]:.2f}x; same head: {same}"
    )
    # one process's share of a generation (8 heads on one minibatch): the heads sharing the harness's
    # vector env (how the phase scores them) against one harness call per head (how it did before)
    theta = head_vector(weights)
    rng = np.random.default_rng(0)
    heads = [theta + cfg.sigma * rng.standard_normal(theta.size) for _ in range(cfg.popsize // 2)]
    n_prof = round(cfg.profile_share * cfg.batch)
    scs = train[: cfg.batch - n_prof] + training_profiles(n_prof, 1)

    def make(w: dict[str, np.ndarray]) -> LSTMController:
        return LSTMController(w, meta)

    def apart() -> list[np.ndarray]:
        return [
            np.array([r.objective for r in evaluate([("c", make(with_head(weights, t)))], scs)])
            for t in heads
        ]

    shared = head_objectives(make, weights, heads, scs, "paper")
    one_each = apart()
    t_shared = per_call(lambda: head_objectives(make, weights, heads, scs, "paper"), 3)
    t_apart = per_call(apart, 3)
    same = all(np.array_equal(a, b) for a, b in zip(shared, one_each, strict=True))
    print(
        f"{len(heads)} heads x {len(scs)} conditions, one process: one vector env each {t_apart:.3f} s,"
        f" sharing one {t_shared:.3f} s; ratio {t_apart / t_shared:.2f}x; same objectives: {same}"
    )


if __name__ == "__main__":
    main()
