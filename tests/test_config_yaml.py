"""Each default is defined once, in the schema (observenet/config.py): the yaml of the primary
configs and of the data, model, trainer and callbacks groups sets only what differs from it.
The choice groups (horizon, ablation, logger, scenario, suite) and the experiments, which pin the
paper's settings, are not checked."""

from pathlib import Path

import pytest
import yaml
from omegaconf import OmegaConf

import observenet.config as oc

CONF = Path(__file__).resolve().parents[1] / "conf"
SCHEMA = {"train": oc.TrainConfig, "evaluate": oc.EvaluateConfig, "generate": oc.GenerateConfig}
GROUPS = {"data": "data.", "model": "model.", "trainer": "trainer.", "callbacks": "callbacks."}
FILES = [CONF / f"{n}.yaml" for n in SCHEMA] + [p for g in GROUPS for p in sorted((CONF / g).glob("*.yaml"))]


def _leaves(d: dict, prefix: str = ""):
    for k, v in d.items():
        if isinstance(v, dict) and v:
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def _schema_default(schema, key: str):
    node = OmegaConf.structured(schema)
    for part in key.split("."):
        if not OmegaConf.is_config(node) or part not in node:
            return KeyError  # free-form dicts (generate's grid) and Lightning's trainer.extra
        node = node[part]
    return OmegaConf.to_container(node) if OmegaConf.is_config(node) else node


def repeated_defaults(path: Path, conf: Path = CONF) -> list[str]:
    """``key = value`` for every value in ``path`` (below ``conf``) equal to the schema's default."""
    rel = path.relative_to(conf)
    name, prefix = (rel.stem, "") if len(rel.parts) == 1 else ("train", GROUPS[rel.parts[0]])
    raw = yaml.safe_load(path.read_text()) or {}
    body = {k: v for k, v in raw.items() if k not in ("defaults", "hydra")}
    return [f"{k} = {v!r}" for k, v in _leaves(body) if _schema_default(SCHEMA[name], prefix + k) == v]


@pytest.mark.parametrize("path", FILES, ids=lambda p: str(p.relative_to(CONF)))
def test_the_yaml_overrides_only_what_differs_from_the_schema(path):
    assert repeated_defaults(path) == []


def test_the_check_finds_a_repeated_default(tmp_path):
    (tmp_path / "trainer").mkdir()
    bad = tmp_path / "trainer" / "cpu.yaml"
    bad.write_text("max_epochs: 9\nprecision: 32-true\n")
    assert repeated_defaults(bad, tmp_path) == ["max_epochs = 9"]
