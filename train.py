"""python train.py [+experiment=NAME] [overrides]: generate or reuse the dataset, train
ObserveNet, test its predictions. The work is ``observenet.training.train(cfg)``."""

import json
import os
import sys

# OpenMP threads that spin-wait between parallel regions compete with the DataLoader's workers
# for the same cores: sleeping threads train 10-24 % faster on 2 cores (README). Read when torch
# loads, so before any import of it; an OMP_WAIT_POLICY already set wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import hydra  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

import observenet.config  # noqa: F401  (registers the config schemas)


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    from hydra.core.hydra_config import HydraConfig

    from observenet.data.format import DatasetError
    from observenet.model.system import CheckpointMismatch
    from observenet.training import ConfigError, train

    run_dir = cfg.run_dir or HydraConfig.get().runtime.output_dir
    try:
        result = train(cfg, run_dir=run_dir)
    except (ConfigError, DatasetError, CheckpointMismatch, FileNotFoundError, FloatingPointError) as exc:
        print(f"train: {exc}", file=sys.stderr)
        sys.exit(2)
    from lightning.fabric.utilities.rank_zero import rank_zero_only

    summary = {k: result[k] for k in ("run_dir", "n_parameters", "best_checkpoint")}
    summary["test"] = {k: round(v, 4) for k, v in result["test"].items() if "@1s" in k or k == "test/loss"}
    if rank_zero_only.rank == 0:  # under DDP every rank returns here; one summary is enough
        print(json.dumps(summary, indent=1))
    return result["fit"].get("val/loss")  # the value a Hydra sweeper optimises


if __name__ == "__main__":
    main()
