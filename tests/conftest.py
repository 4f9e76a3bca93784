"""Shared fixtures: Hydra composition of conf/train.yaml and a tiny generated dataset."""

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


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """The ``data=tiny`` dataset (about 20 s to generate), once per test session."""
    from observenet.data.generate import generate
    from observenet.training import _generation_spec

    c = as_dict(compose_train(["data=tiny"]))
    root = tmp_path_factory.mktemp("tinyds")
    generate(_generation_spec(c["data"]), root, workers=1, progress=False)
    return root


def tiny_cfg(data_dir, run_dir, *extra):
    return as_dict(compose_train(["data=tiny", f"data.data_dir={data_dir}", "horizon=2s", f"run_dir={run_dir}",
                                  "callbacks.progress_bar=false", *extra]))
