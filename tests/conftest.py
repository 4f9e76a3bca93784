"""Shared fixtures: Hydra composition of conf/train.yaml and a tiny generated dataset."""

import os

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

import observenet.config  # noqa: F401  (registers the schemas)
from sim_pybullet.config import CONF_DIR


def compose_train(overrides):
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        return compose("train", overrides=overrides)


def message_chain(exc: BaseException) -> str:
    """An exception's message with those of its causes, one per line."""
    parts = []
    while exc is not None:
        parts.append(str(exc))
        exc = exc.__cause__ or exc.__context__
    return "\n".join(parts)


def as_dict(cfg):
    return OmegaConf.to_container(cfg, resolve=True)


@pytest.fixture(scope="session", autouse=True)
def dataset_cache(tmp_path_factory):
    """A dataset cache of the test session's own: a test that lets the DataModule choose its
    directory generates there, never into the user's ~/.cache/observenet."""
    old = os.environ.get("OBSERVENET_CACHE")
    os.environ["OBSERVENET_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    yield os.environ["OBSERVENET_CACHE"]
    if old is None:
        os.environ.pop("OBSERVENET_CACHE", None)
    else:
        os.environ["OBSERVENET_CACHE"] = old


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """The ``data=tiny`` dataset (about 20 s to generate on one core), once per test session;
    two workers write the same bytes as one (``test_generate_faults.py``)."""
    from observenet.data.generate import generate
    from observenet.training import _generation_spec

    c = as_dict(compose_train(["data=tiny"]))
    root = tmp_path_factory.mktemp("tinyds")
    generate(_generation_spec(c["data"]), root, workers=2, progress=False)
    return root


def tiny_cfg(data_dir, run_dir, *extra):
    return as_dict(compose_train(["data=tiny", f"data.data_dir={data_dir}", "horizon=2s", f"run_dir={run_dir}",
                                  "callbacks.progress_bar=false", *extra]))


def turning_memory(cells: int = 32):
    """An AugmentedMemory of tau_i = 5 random frames (5 % occupied) from a car moving and turning,
    so that the frames are warped, and a straight route ahead: (memory, route (20, 2))."""
    import numpy as np

    from observenet.memory import AugmentedMemory

    memory = AugmentedMemory(tau_i=5, frame_dt_s=0.5)
    rng = np.random.default_rng(0)
    for i in range(25):  # 2.5 s at the 10 Hz tick: 5 frames kept
        memory.push(0.1 * i, (rng.random((cells, cells)) < 0.05).astype(np.uint8), [1.0 * i, 0.2 * i, 10.0, 0.02 * i])
    return memory, np.stack([np.linspace(0, 50, 20), np.zeros(20)], 1)


@pytest.fixture
def small_module():
    """A fresh ObserveNetModule of 32 x 32 cells (0.8 m) and a 2 s horizon (K = 4), seeded 0."""
    import torch

    from observenet.model import ObserveNetModule

    torch.manual_seed(0)
    return ObserveNetModule(grid_size_m=25.6, grid_resolution_m=0.8, horizon_s=2.0)


def assert_same_outputs(trained, loaded, past_grids, route, past_states):
    """Two modules, put in eval mode, give identical grids and states on the same inputs."""
    import torch

    trained.eval()
    loaded.eval()
    with torch.no_grad():
        a, sa = trained(past_grids, route, past_states)
        c, sc = loaded(past_grids, route, past_states)
    assert torch.equal(a, c) and torch.equal(sa, sc)
