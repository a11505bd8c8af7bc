# Dense box pushing where the box-table friction drops to 0.2-0.5x at a random control step in
# [20, 70] of each episode (tasks.box_pushing.change): a plan made at the start goes stale there
defaults:
  - /schema/task/box_pushing@_here_
  - _self_
change: friction
