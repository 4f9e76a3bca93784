name: csv  # <run_dir>/logs/version_N/metrics.csv
