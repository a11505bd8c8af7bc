# Kinodynamic bounds inside RL (issue 13): TCE + BMP on dense box pushing with
# algo.kinodynamic=none|penalty|hard on the same seeds and budget; the share of executed
# trajectories beyond the Panda's joint velocity limits, and success, vs interactions.
#   python -m erl.experiments.kinodynamic size=short|medium
#   python -m erl.experiments.kinodynamic size=medium skip_train=true   # redraw from disk, evaluate nothing
#   python -m erl.experiments.kinodynamic size=medium skip_train=true final_eval=true   # and evaluate again
size: short
modes: [none, penalty, hard]
algo: tce
mp: bmp
task: box_pushing_dense
seeds: [0]
run_name: experiments_kinodynamic
launcher: null
skip_train: false         # only redraw from disk: the runs' metrics, the final-eval CSVs
finished_only: false      # report only runs that reached `iterations` (an interim look at a running sweep)
sweep_dir: null
results_dir: null
success_column: train/success_rate
violation_column: train/vel_violation_rate
final_eval_episodes: 0    # > 0: every finished run's checkpoint evaluated again on that many contexts
final_eval: null          # evaluate them: null after training only; true also with skip_train=true
                          # (rewrites the *_final_eval*.csv); false never
final_eval_jobs: 1        # evaluations at once (processes of one thread each; the same numbers)
final_eval_variants: {}   # {name: [key=value, ...]}: also evaluated on that changed task
sizes:
  short:
    iterations: 10
    overrides: [budget=small, eval_every=0, progress=false]
  medium:                 # the box-pushing sweep's budget (docs/results/box_pushing_medium)
    iterations: 329
    seeds: [0, 1, 2, 3]
    launcher: local
    sweep_dir: docs/results/kinodynamic_medium/runs
    results_dir: docs/results/kinodynamic_medium
    success_column: eval/success_rate
    final_eval_episodes: 256
    overrides: [budget=full, eval_every=10, checkpoint_every=10, num_threads=1, task.num_threads=1, progress=false]
hydra:
  run:
    dir: logs/experiments/kinodynamic/${size}
  job:
    chdir: false
