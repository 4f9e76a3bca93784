"""python -m observenet.wor.train stage=<ego_model|values|policy> [overrides]: a training stage of
World on Rails (``observenet.wor.training``; the config is ``conf/wor.yaml``)."""

import json
import os
import sys

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as train.py: sleeping OpenMP threads beside DataLoader workers

import hydra  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

import observenet.config  # noqa: F401,E402  (registers the schemas)


@hydra.main(version_base="1.3", config_path="../../conf", config_name="wor")
def main(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    from observenet.data.format import DatasetError
    from observenet.errors import ConfigError
    from observenet.model.system import CheckpointMismatch
    from observenet.wor.labels import run_values
    from observenet.wor.training import run_ego_model, run_policy, settings_from_config, values_settings

    try:
        c = OmegaConf.to_container(cfg, resolve=True)
        stage, transitions, fit = settings_from_config(c)
        if stage == "ego_model":
            report = run_ego_model(transitions, fit, c["out_dir"], transitions_dir=c["transitions_dir"],
                                   progress=c["progress_bar"])
            shown = ("out_dir", "cached", "params", "held_out")
        elif stage == "values":
            backup, values = values_settings(c)
            report = run_values(c["data"], backup, values, tau_i=c["tau_i"], frame_dt_s=c["frame_dt_s"],
                                ego_params=c["ego_params"], out_dir=c["out_dir"], progress=c["progress_bar"])
            shown = ("out_dir", "cached", "samples", "cost_s_per_sample", "total_s", "brake_best_fraction")
        else:
            report = run_policy(c, run_dir=c["run_dir"] or HydraConfig.get().runtime.output_dir)
            shown = ("run_dir", "values_dir", "best_checkpoint", "fit")
    except (ConfigError, DatasetError, CheckpointMismatch, FileNotFoundError, ValueError) as exc:
        print(f"wor: {exc}", file=sys.stderr)
        sys.exit(2)
    print(json.dumps({k: report[k] for k in shown}, indent=1))


if __name__ == "__main__":
    main()
