from __future__ import annotations

import numpy as np
import pytest

from agents.models import ModelConfig, build_torch, numpy_model

torch = pytest.importorskip("torch")


def weights_of(model) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}


def test_numpy_lstm_matches_torch_step_by_step() -> None:
    torch.manual_seed(0)
    cfg = ModelConfig("lstm", hidden=(16, 8))
    model = build_torch(cfg).eval()
    x = torch.randn(4, 30, 3)
    with torch.no_grad():
        ref = model(x).numpy()
    net = numpy_model(cfg, weights_of(model))
    net.reset(4)
    out = np.stack([net.step(x[:, t, :].numpy()) for t in range(30)], axis=1)
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6)
    # the state carries over: a reset restarts the sequence
    net.reset(4)
    np.testing.assert_allclose(net.step(x[:, 0, :].numpy()), ref[:, 0], rtol=1e-5, atol=1e-6)


def test_numpy_mlp_matches_torch() -> None:
    torch.manual_seed(1)
    cfg = ModelConfig("ann", hidden=(32, 16))
    model = build_torch(cfg).eval()
    x = torch.randn(50, 3)
    with torch.no_grad():
        ref = model(x).numpy()
    np.testing.assert_allclose(numpy_model(cfg, weights_of(model)).step(x.numpy()), ref, rtol=1e-5, atol=1e-6)
    assert np.all(ref > 0)  # softplus head: gains are positive


def test_model_config_validation() -> None:
    with pytest.raises(ValueError, match="kind"):
        ModelConfig("gru")
    with pytest.raises(ValueError, match="hidden"):
        ModelConfig("lstm", hidden=())
    with pytest.raises(ValueError, match="unknown"):
        ModelConfig.from_dict({"kind": "lstm", "n_features": 3, "hidden": [4], "n_out": 3, "x": 1})
