# Replanning vs one-shot plans (issue 13): TCE on box pushing whose box-table friction changes at a
# random moment of each episode; the MP re-plans every replan_every control steps from the measured
# state (algo.replan_every) or is planned once (null). Also measures the continuity of position and
# velocity at replanning points (float64) for BMP and ProDMP.
#   python -m erl.experiments.replanning size=short|medium
#   python -m erl.experiments.replanning size=medium skip_train=true   # redraw from disk, evaluate nothing
#   python -m erl.experiments.replanning size=medium skip_train=true final_eval=true   # and evaluate again
size: short
replan_every: [null, 25]
algo: tce
mp: bmp
task: box_pushing_friction_change
seeds: [0]
run_name: experiments_replanning
launcher: null
skip_train: false         # only redraw from disk: the runs' metrics, the final-eval CSVs, replanning_continuity.csv
finished_only: false      # report only runs that reached `iterations` (an interim look at a running sweep)
sweep_dir: null
results_dir: null
success_column: train/success_rate
continuity_mps: [bmp, prodmp]
final_eval_episodes: 0    # > 0: every finished run's checkpoint evaluated again on that many contexts
final_eval: null          # evaluate them: null after training only; true also with skip_train=true
                          # (rewrites the *_final_eval*.csv); false never
final_eval_jobs: 1        # evaluations at once (processes of one thread each; the same numbers)
final_eval_variants: {}   # {name: [key=value, ...]}: also evaluated on that changed task
final_eval_baselines: {}  # {name: {runs: dir of seed_<k> runs, overrides: [key=value, ...]}}: evaluated beside the modes
sizes:
  short:
    iterations: 4
    overrides: [budget=small, eval_every=0, progress=false]
  medium:                 # the box-pushing sweep's budget (docs/results/box_pushing_medium)
    iterations: 329
    seeds: [0, 1, 2, 3]
    launcher: local
    sweep_dir: docs/results/replanning_medium/runs
    results_dir: docs/results/replanning_medium
    success_column: eval/success_rate
    final_eval_episodes: 256
    final_eval_variants: {without_change: [task.change=none]}   # do the policies rely on the change?
    final_eval_baselines:   # trained on dense box pushing without the change, one plan per episode
      trained_without_change: {runs: docs/results/box_pushing_medium/runs/tce_bmp_box_pushing_dense,
                               overrides: [task.change=friction]}
    overrides: [budget=full, eval_every=10, checkpoint_every=10, num_threads=1, task.num_threads=1, progress=false]
hydra:
  run:
    dir: logs/experiments/replanning/${size}
  job:
    chdir: false
