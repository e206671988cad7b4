from __future__ import annotations

import numpy as np
import pytest

from agents.models import ModelConfig, build_torch, numpy_model

torch = pytest.importorskip("torch")


def weights_of(model) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy().copy() for k, v in model.state_dict().items()}


@pytest.mark.parametrize("skip", [False, True])
def test_numpy_lstm_matches_torch_step_by_step(skip: bool) -> None:
    torch.manual_seed(0)
    cfg = ModelConfig("lstm", hidden=(16, 8), skip=skip)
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


@pytest.mark.parametrize("skip", [False, True])
def test_numpy_mlp_matches_torch(skip: bool) -> None:
    torch.manual_seed(1)
    cfg = ModelConfig("ann", hidden=(32, 16), skip=skip)
    model = build_torch(cfg).eval()
    x = torch.randn(50, 3)
    with torch.no_grad():
        ref = model(x).numpy()
    np.testing.assert_allclose(numpy_model(cfg, weights_of(model)).step(x.numpy()), ref, rtol=1e-5, atol=1e-6)
    assert np.all(ref > 0)  # softplus head: gains are positive


@pytest.mark.parametrize("kind", ["lstm", "ann"])
@pytest.mark.parametrize("skip", [False, True])
@pytest.mark.parametrize("head", ["softplus", "action"])
def test_stacked_nets_are_bit_for_bit_each_net_alone(kind: str, skip: bool, head: str) -> None:
    """StackedNets steps k networks on k batches at once (the closed-loop phase's candidates); each
    network's outputs must be exactly those of its own step, over a sequence (the LSTM's state)."""
    from agents.models import StackedNets

    cfg = ModelConfig(kind, n_features=6, hidden=(16, 8), skip=skip, head=head)
    nets = []
    for seed in range(3):
        torch.manual_seed(seed)
        nets.append(numpy_model(cfg, weights_of(build_torch(cfg))))
    x = np.random.default_rng(0).normal(size=(12, 3, 64, 6)).astype(np.float32) * 3.0
    stack = StackedNets(nets)
    stack.reset(64)
    for net in nets:
        net.reset(64)
    for t in range(x.shape[0]):
        out = stack.step(x[t])
        for j, net in enumerate(nets):
            np.testing.assert_array_equal(out[j], net.step(x[t, j]))
    with pytest.raises(ValueError, match="one model config"):
        other = ModelConfig(kind, n_features=6, hidden=(16, 4), skip=skip, head=head)
        StackedNets([nets[0], numpy_model(other, weights_of(build_torch(other)))])


def test_model_config_validation() -> None:
    with pytest.raises(ValueError, match="kind"):
        ModelConfig("gru")
    with pytest.raises(ValueError, match="hidden"):
        ModelConfig("lstm", hidden=())
    with pytest.raises(ValueError, match="unknown"):
        ModelConfig.from_dict({"kind": "lstm", "n_features": 3, "hidden": [4], "n_out": 3, "x": 1})
    with pytest.raises(ValueError, match="skip"):
        ModelConfig("lstm", skip="yes")  # type: ignore[arg-type]
    # the skip connection: the output layer sees the last hidden layer and the inputs
    cfg = ModelConfig("lstm", n_features=6, hidden=(16, 8), skip=True)
    assert build_torch(cfg).head.in_features == cfg.head_inputs == 14
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
