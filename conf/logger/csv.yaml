# one row per iteration in <run dir>/metrics.csv
csv:
  _target_: erl.run.metrics.MetricsLogger
  filename: metrics.csv
