"""Latency of one closed-loop decision of the learned controllers (issue: LSTM). Prints; asserts nothing.

    python -m experiments.perf_lstm

Reference: a plain torch ``nn.LSTM`` step (LSTM(128) -> LSTM(64) -> Linear(3), batch 1, one time step,
state carried) against ``LSTMController.act`` (feature standardisation, the numpy LSTM step, gains ->
action). Goal: ratio <= 0.75.
"""

from __future__ import annotations

import time

import numpy as np

from agents.models import ModelConfig, build_torch, numpy_model


def per_call(fn, n: int) -> float:
    fn()
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best


def main() -> None:
    import torch

    from agents.lstm import LSTMController

    torch.manual_seed(0)
    cfg = ModelConfig("lstm")
    model = build_torch(cfg).eval()
    x = torch.randn(1, 1, 3)
    state: list = [None, None]

    def torch_step() -> None:
        with torch.no_grad():
            h = x
            for k, layer in enumerate(model.lstm):
                h, state[k] = layer(h, state[k])
            model.head(h)

    t_torch = per_call(torch_step, 2000)
    weights = {k: v.detach().numpy() for k, v in model.state_dict().items()}
    net = numpy_model(cfg, weights)
    f = np.random.default_rng(0).normal(size=(1, 3)).astype(np.float32)
    t_np = per_call(lambda: net.step(f), 5000)
    meta = {"model": cfg.to_dict(), "normalization": {"mean": [0, 0, 0], "std": [1, 1, 1]}}
    ctrl = LSTMController(weights, meta)
    info = {"features": f[0].astype(np.float64)}
    t_ctrl = per_call(lambda: ctrl.act(None, info), 5000)  # type: ignore[arg-type]
    print(f"torch nn.LSTM step (batch 1):      {t_torch * 1e6:7.1f} us")
    print(f"numpy LSTM step:                   {t_np * 1e6:7.1f} us")
    print(
        f"LSTMController.act (full decision): {t_ctrl * 1e6:7.1f} us; ratio to the torch step"
        f" {t_ctrl / t_torch:.2f} (goal <= 0.75)"
    )
    venv_feats = np.random.default_rng(1).normal(size=(1024, 3))
    t_b = per_call(lambda: ctrl.act(None, {"features": venv_feats}), 200)  # type: ignore[arg-type]
    print(f"LSTMController.act, 1024 envs batched: {t_b * 1e6:7.0f} us ({t_b / 1024 * 1e6:.2f} us per env)")


if __name__ == "__main__":
    main()
