# The full dataset: 90K lidar+state pairs of all six scenarios, generated once into
# $OBSERVENET_CACHE/datasets/<hash of the generation spec> (~/.cache/observenet) and then read from
# there. Every value is the DataConfig schema's (observenet/config.py); small.yaml and tiny.yaml
# override the sample counts.
