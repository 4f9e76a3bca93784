# @package _global_
# The leaderboard experiment (issue 30, docs/town.md): the 40 town routes, each repeated three
# times (seeds 0-2 draw the traffic and pedestrians), as the paper repeats them; results.md holds
# the driving score and fig9_town.png the infractions per route.
#   python -m observenet.evaluate suite=town drivers=[dwa,const_vel] repeats=3
defaults:
  - override /scenario: town
repeats: 3
