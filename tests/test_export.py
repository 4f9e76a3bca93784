"""ObserveNet exported to ONNX (``observenet.model.export``) and ``predict(backend="onnxruntime")``:
the same numbers as the eager forward, for every variant of the network."""

import copy

import numpy as np
import pytest
import torch

from conftest import turning_memory
from observenet.model import ObserveNet, ObserveNetConfig, ObserveNetModule
from observenet.model.export import ExportForm, OnnxForward

SMALL = dict(grid_size_m=25.6, grid_resolution_m=0.8)  # 32 x 32 cells

VARIANTS = {
    "default": {},
    "no_prior": {"motion_prior": False},
    "gru": {"core": "gru"},
    "next_state_only": {"next_state_only": True, "horizon_frames": 1},
}


def perturbed_net(variant: str, seed: int = 0) -> ObserveNet:
    """A net whose every weight is off its initial value (the skip gains, biases and prior
    gains included), so that a wrongly rearranged weight cannot hide behind a zero or a constant."""
    torch.manual_seed(seed)
    kw = dict(VARIANTS[variant])
    net = ObserveNet(ObserveNetConfig(grid_cells=32, horizon_frames=kw.pop("horizon_frames", 4), **kw)).eval()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return net


def inputs(net: ObserveNet, b: int = 1, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    cfg = net.config
    return ((torch.rand(b, cfg.tau_i, 32, 32, generator=g) < 0.1).float(),
            (torch.rand(b, 32, 32, generator=g) < 0.1).float(),
            5 * torch.randn(b, cfg.tau_i, 4, generator=g),
            (torch.rand(b, cfg.horizon_frames, 32, 32, generator=g) < 0.1).float())


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_export_form_is_the_forward_rearranged(variant):
    net = perturbed_net(variant)
    args = inputs(net, b=2)
    with torch.no_grad():
        logits, states = net(*args)
        got = ExportForm(net)(*args)
    if logits is None:
        torch.testing.assert_close(got, states, atol=1e-5, rtol=0)
    else:
        assert got[0].abs().max() > 1  # logits far from 0: the skips and gains are in play
        torch.testing.assert_close(got[0], logits, atol=1e-5, rtol=0)
        torch.testing.assert_close(got[1], states, atol=1e-5, rtol=0)


@pytest.mark.parametrize("variant", ["default", pytest.param("gru", marks=pytest.mark.slow),
                                     pytest.param("next_state_only", marks=pytest.mark.slow)])
def test_onnx_runtime_forward_is_the_forward(variant):
    net = perturbed_net(variant)
    args = inputs(net)
    with torch.no_grad():
        logits, states = net(*args)
    got_logits, got_states = OnnxForward(net)(*(a.numpy() for a in args))
    np.testing.assert_allclose(got_states, states.numpy(), atol=1e-4)
    if logits is None:
        assert got_logits is None
    else:
        np.testing.assert_allclose(got_logits, logits.numpy(), atol=1e-4)
    with pytest.raises(ValueError, match="threads must be an integer >= 1, got 0"):
        OnnxForward(net, threads=0)


@pytest.mark.slow
def test_predict_with_onnxruntime_is_predict_with_torch_and_follows_the_weights(small_module):
    module = small_module
    memory, route = turning_memory()
    grids, states = module.predict(memory, route)
    fast_grids, fast_states = module.predict(memory, route, backend="onnxruntime")
    assert module.training and module.net.training  # the export left the module's mode as it was
    assert fast_grids.dtype == np.float32 and fast_grids.shape == grids.shape
    np.testing.assert_allclose(fast_grids, grids, atol=1e-5)
    np.testing.assert_allclose(fast_states, states, atol=1e-4)
    session = module.onnx_forward()
    assert module.onnx_forward() is session  # unchanged weights: no second export
    twin = copy.deepcopy(module)  # the session stays behind; the copy exports its own
    assert twin._onnx is None and module._onnx[1] is session
    # an optimizer step changes the weights: the next predict exports them again
    opt = torch.optim.Adam(module.parameters(), lr=1e-2)
    rng = np.random.default_rng(2)
    past = torch.from_numpy((rng.random((2, 5, 32, 32)) < 0.05).astype(np.float32))
    module.losses({"past_grids": past, "route": torch.zeros(2, 32, 32), "past_states": torch.randn(2, 5, 4),
                   "future_grids": past[:, -1:].expand(2, 4, 32, 32).clone(), "future_states": torch.randn(2, 4, 4),
                   "future_moving": torch.zeros(2, 4, 32, 32)})["loss"].backward()
    opt.step()
    assert module.onnx_forward() is not session
    np.testing.assert_allclose(module.predict(memory, route, backend="onnxruntime")[0],
                               module.predict(memory, route)[0], atol=1e-5)
    assert not np.allclose(module.predict(memory, route)[0], grids, atol=1e-3)
    with pytest.raises(ValueError, match="backend='onnxruntime' runs float32 on the CPU; got precision='bf16'"):
        module.predict(memory, route, backend="onnxruntime", precision="bf16")
    with pytest.raises(ValueError, match="backend='tvm'"):
        module.predict(memory, route, backend="tvm")
