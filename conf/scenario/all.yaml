# Every scenario in sim_pybullet.scenarios.SCENARIOS; params go to every builder.
name: all
params: {}
