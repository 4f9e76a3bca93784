# ObserveNet (observenet/model/network.py) and its training loss (observenet/model/system.py):
# every value is the ModelConfig schema's (observenet/model/hparams.py), which this file does not repeat.
# Override on the command line, e.g. model.branch_channels=8 model.init_from=h5s.
