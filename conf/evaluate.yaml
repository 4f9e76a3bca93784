# Closed-loop evaluation: python -m observenet.evaluate [overrides]
#   python -m observenet.evaluate ckpt=outputs/train/RUN/checkpoints/last.ckpt scenario=overtake seeds=20
#   python -m observenet.evaluate suite=screen drivers=[dwa,const_vel,observenet]   (the shipped h5s, 30 episodes each)
#   python -m observenet.evaluate scenario=all drivers=[dwa,const_vel,oracle] seeds=20 workers=2   (no checkpoint needed)
#   python -m observenet.evaluate suite=town drivers=[dwa,const_vel] repeats=3   (the 40 town routes, docs/town.md;
#     routes=[r00,r07] for some; results.md: driving score, fig9_town.png: infractions per route)
# Writes out_dir/episodes.csv (one row per scenario, seed and driver, appended as each finishes;
# a re-run with the same out_dir skips those already there), results.csv and results.md (the
# paper's Table I), fig8_<scenario>.png, trajectories_<scenario>.png and, with video=true,
# videos/<scenario>_<driver>_seed<NNN>.mp4. Schema: observenet/config.py (EvaluateConfig).
defaults:
  - evaluate_schema
  - scenario: all          # conf/scenario/<name>.yaml: one scenario or all six
  - _self_
  - suite: null            # screen: seeds 0-4 of all six scenarios; full: seeds 0-19 (conf/suite/)

# Every value is the EvaluateConfig schema's (observenet/config.py); python -m observenet.evaluate
# --cfg job prints them, and an unknown driver name fails with the registry's list.

hydra:
  run:
    dir: ${first_not_none:${out_dir},outputs/evaluate/${now:%Y-%m-%d}/${now:%H-%M-%S}}
  sweep:
    dir: multirun/evaluate/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
