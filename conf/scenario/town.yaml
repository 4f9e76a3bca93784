# The town's routes (conf/town/routes.yaml: town_r00 ... town_r39), each built by
# sim_pybullet.scenarios.town.build(route, seed); routes=[r00,r07] picks some. No params.
name: town
params: {}
