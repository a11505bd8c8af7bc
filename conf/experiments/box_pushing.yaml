# Claim 5: box pushing, BMP vs ProDMP (9 basis per DoF each, conf/mp/) under BBRL and TCE, 4 seeds,
# launched as an erl.train Hydra sweep; plus the joint-3 velocity profile of both MPs.
#   python -m erl.experiments.box_pushing size=short|medium|full
#   python -m erl.experiments.box_pushing size=medium    # the 16-run reproduction at 5 M interactions
#                                                        # (docs/results/box_pushing_medium/; rerun to resume)
#   python -m erl.experiments.box_pushing size=full skip_train=true      # redraw an existing sweep from disk
#   python -m erl.experiments.box_pushing size=medium skip_train=true final_eval=true   # and evaluate again
#   python -m erl.experiments.box_pushing profiles_only=true             # velocity profiles only
size: short
seed: 0
mps: [bmp, prodmp]
algos: [bbrl, tce]
seeds: [0, 1, 2, 3]
task: box_pushing_dense
run_name: experiments_box_pushing
launcher: null            # e.g. local (joblib, 2 jobs) or slurm
skip_train: false         # only redraw from disk: the runs' metrics, the final-eval CSVs, the profiles
profiles_only: false      # only the velocity profiles (no sweep)
sweep_dir: null           # default: <output dir>/sweep
results_dir: null         # figures and tables; default: the Hydra output dir
finished_only: false      # plot only runs that reached `iterations` (an interim look at a running sweep)
success_column: train/success_rate   # or eval/success_rate (every eval_every iterations)
return_column: train/return
final_eval_episodes: 0    # > 0: every finished run's checkpoint evaluated again on that many contexts
final_eval: null          # evaluate them: null after training only; true also with skip_train=true
                          # (rewrites the *_final_eval*.csv); false never
final_eval_jobs: 1        # evaluations at once (processes of one thread each; the same numbers)
final_eval_variants: {}   # {name: [key=value, ...]}: also evaluated on that changed task
# velocity profile
joint: 3                  # joint3 (1-based MJCF name), index 2
duration: 2.0             # s, the box-pushing episode (100 steps x 0.02 s)
num_times: 201
num_dof: 7
profile_source: auto      # auto: final checkpoint's mean policy if present, else prior; checkpoint; prior
profile_algo: tce
# which of the sweep's algos and MPs play the parts of the BMP paper's statements (a)-(e)
# (erl.experiments.statements); a statement whose groups the sweep lacks is left out
statement_roles: {BBRL: bbrl, TCE: tce, BMP: bmp, ProDMP: prodmp}
prior_std: 1.0            # the trainer's initial policy std (conf/algo policy init_std)
init_pos: [0.0, 0.1, 0.0, -1.5, 0.0, 1.6, 0.8]   # rad, prior profile only (a Panda-like start)
sizes:
  short:
    iterations: 20
    overrides: [budget=small]
  medium:                 # the reproduction this project commits (docs/results/box_pushing_medium/)
    iterations: 329       # 329 x 152 episodes x 100 steps = 5.0 M interactions per run
    launcher: local       # 2 runs at once, 1 thread each: 8 % more iterations/s than 1 run on 2 threads
    sweep_dir: docs/results/box_pushing_medium/runs
    results_dir: docs/results/box_pushing_medium
    success_column: eval/success_rate
    final_eval_episodes: 256
    final_eval_variants:    # the box-table friction, or the box's mass, drops to 0.2-0.5x mid-episode
      friction_change: [task.change=friction]
      mass_change: [task.change=mass]
    overrides: [budget=full, eval_every=10, checkpoint_every=10, num_threads=1, task.num_threads=1, progress=false]
  full:
    iterations: 2000      # the reference budget (38 envs x 4 episodes per iteration)
    overrides: [budget=full]
hydra:
  run:
    dir: logs/experiments/box_pushing/${size}
  job:
    chdir: false
