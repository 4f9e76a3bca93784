# @package _global_
horizon_s: 20.0  # prediction horizon, s: K = horizon_s / frame_dt_s branches
