"""python -m observenet.lbc.train [overrides]: train LBC's teacher or student
(``observenet.lbc.training.train_lbc``; the config is ``conf/lbc.yaml``)."""

import json
import os
import sys

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as train.py: sleeping OpenMP threads beside DataLoader workers

import hydra  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

import observenet.config  # noqa: F401,E402  (registers the schemas)


@hydra.main(version_base="1.3", config_path="../../conf", config_name="lbc")
def main(cfg: DictConfig) -> float | None:
    from hydra.core.hydra_config import HydraConfig

    from observenet.data.format import DatasetError
    from observenet.errors import ConfigError
    from observenet.lbc.training import train_lbc
    from observenet.model.system import CheckpointMismatch

    try:
        result = train_lbc(cfg, run_dir=cfg.run_dir or HydraConfig.get().runtime.output_dir)
    except (ConfigError, DatasetError, CheckpointMismatch, FileNotFoundError, ValueError) as exc:
        print(f"lbc: {exc}", file=sys.stderr)
        sys.exit(2)
    print(json.dumps({k: result[k] for k in ("run_dir", "best_checkpoint", "test")}, indent=1))
    return result["fit"].get("val/loss")


if __name__ == "__main__":
    main()
