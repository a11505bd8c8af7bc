# rerun .rrd recording of scalars and episodes in the run dir; live views:
#   logger.rerun.spawn=true                                   start a viewer and stream to it
#   logger.rerun.stream=rerun+http://127.0.0.1:9876/proxy     stream to a running viewer (rerun --port 9876)
rerun:
  _target_: erl.logging.RerunLogger
  log_every: 10
  num_episodes: 4
  spawn: false
  stream: null
