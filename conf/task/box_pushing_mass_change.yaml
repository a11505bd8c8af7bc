# Dense box pushing where the box's mass and inertia drop to 0.2-0.5x at a random control step in
# [20, 70] of each episode (tasks.box_pushing.change): the box slides further than the plan expects
defaults:
  - /schema/task/box_pushing@_here_
  - _self_
change: mass
