# scenarios.build("rear_passby", seed, **params); params override the builder's keyword ranges,
# e.g. +scenario.params.ego_speed_mps=[9,10]
name: rear_passby
params: {}
