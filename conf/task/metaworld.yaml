# a Meta-World MT1 task (tasks.metaworld.MetaWorldEnv's defaults: reach-v3, 5 s at 0.0125 s);
# pick another of the 50 with task.env_name=<name>-v3 (e.g. push-v3, door-open-v3)
defaults:
  - /schema/task/metaworld@_here_
  - _self_
