"""Structured-config schemas of observenet's command lines, registered in Hydra's ConfigStore
so a wrong type fails at start-up naming the key; value checks happen in the typed objects the
configs are turned into (``GridSpec``, ``PerceptionConfig``, ``GenerationSpec``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from hydra.core.config_store import ConfigStore

from sim_pybullet.scenarios import SCENARIOS


@dataclass
class GenerateConfig:
    """``python -m observenet.data.generate``."""

    scenarios: List[str] = field(default_factory=lambda: list(SCENARIOS))
    n_samples: int = 90_000  # lidar + state pairs, one per 10 Hz tick
    samples_per_shard: int = 3_000
    seed: int = 0
    out_dir: Optional[str] = None  # null: outputs/datasets/<digest of the generation spec>
    workers: int = 2  # local process pool
    shard_index: int = 0  # this job's share of the shards: k % num_shards == shard_index
    num_shards: int = 1
    lidar_noise_std_m: float = 0.02
    grid: Dict[str, Any] = field(default_factory=dict)  # GridSpec fields (size_m, resolution_m, ...)
    perception: Dict[str, Any] = field(default_factory=dict)  # PerceptionConfig fields


def register_configs() -> None:
    """Idempotent; runs on import so that ``@hydra.main`` entry points find the schemas."""
    ConfigStore.instance().store(name="generate_schema", node=GenerateConfig)


register_configs()
