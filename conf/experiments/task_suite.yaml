# Beyond box pushing (issue: Meta-World and hopper jump as erl tasks): TCE with the reference settings,
# BMP and ProDMP, on five Meta-World MT1 tasks and hopper jump, 2 seeds, 2 M interactions per run.
# Each task is its own erl.train sweep (its own directory); its report, then the suite's table.
#   python -m erl.experiments.task_suite size=short                 # 2 iterations per run: the pipeline
#   python -m erl.experiments.task_suite size=medium                # every run (rerun to resume)
#   python -m erl.experiments.task_suite size=medium only=[reach,hopper_jump]   # some tasks only
#   python -m erl.experiments.task_suite size=medium skip_train=true     # redraw from disk
# scripts/task_suite_sweep.sh runs size=medium (resumable).
size: short
seed: 0
seeds: [0, 1]
algos: [tce_reference]          # + conf/specialize/tce_reference_{metaworld,hopper_jump}.yaml (TCE_RL's per-task values)
run_name: experiments_task_suite
launcher: null                  # e.g. local (joblib, 2 jobs) or slurm
skip_train: false               # only redraw from disk: the runs' metrics and the final-eval CSVs
finished_only: false            # report only runs that reached their iterations (a running sweep)
only: null                      # a subset of `tasks` by name; null: all
reverse: false                  # the tasks, seeds and MPs last first: a second process sharing the suite's runs from its other end
interactions: null              # per run; the iterations follow from each task's batch (null: `iterations`)
iterations: null
metric_source: train            # train (the sampled plans) or eval (the mean policy, every eval_every)
final_eval_episodes: 0          # > 0: every finished run's checkpoint evaluated again on that many contexts
final_eval: null                # null: after training only; true: also with skip_train=true; false: never
final_eval_jobs: 1
sweep_root: null                # default: <output dir>/sweeps; a task's runs: <sweep_root>/<task>/runs
results_dir: null               # default: the Hydra output dir
overrides: []                   # every run's, before the task's own
# Meta-World: the MP plans xyz + gripper over 5 s at 12.5 ms (400 steps; tasks/metaworld.py), success as
# TCE counts it (info["success"] of the last step). Held-out goals: metaworld.MT1 draws its 50 goal
# variants from `variants_seed`; training uses seed 0's, the final evaluation also another seed's 50, and
# fresh goals drawn at every reset (task.goals=uniform: the papers' envs' goals, see reach_uniform_goals).
# Hopper jump: 250 steps of 8 ms (tasks/hopper_jump.py), its metric the largest torso height (m). The
# hopper_jump arm runs the sparse reward TCE and TOP-ERL report (TCE_RL mprl/config/hopper_jump/tcp/entire/
# shared.yaml and TOP_ERL's shared_hopper_top_erl.yaml: env_id fancy_ProDMP_TCE/HopperJumpSparse-v0);
# hopper_jump_dense (fancy/HopperJump-v0) runs only when named: only=[hopper_jump_dense].
tasks:
  reach:
    task: metaworld
    num_steps: 400
    mps: [bmp_metaworld, prodmp_metaworld_reference]
    metric: success_rate
    overrides: [task.env_name=reach-v3]
    final_eval_variants: {held_out_goals: [task.variants_seed=1], fresh_goals: [task.goals=uniform]}
  push:
    task: metaworld
    num_steps: 400
    mps: [bmp_metaworld, prodmp_metaworld_reference]
    metric: success_rate
    overrides: [task.env_name=push-v3]
    final_eval_variants: {held_out_goals: [task.variants_seed=1], fresh_goals: [task.goals=uniform]}
  pick_place:
    task: metaworld
    num_steps: 400
    mps: [bmp_metaworld, prodmp_metaworld_reference]
    metric: success_rate
    overrides: [task.env_name=pick-place-v3]
    final_eval_variants: {held_out_goals: [task.variants_seed=1], fresh_goals: [task.goals=uniform]}
  door_open:
    task: metaworld
    num_steps: 400
    mps: [bmp_metaworld, prodmp_metaworld_reference]
    metric: success_rate
    overrides: [task.env_name=door-open-v3]
    final_eval_variants: {held_out_goals: [task.variants_seed=1], fresh_goals: [task.goals=uniform]}
  button_press:
    task: metaworld
    num_steps: 400
    mps: [bmp_metaworld, prodmp_metaworld_reference]
    metric: success_rate
    overrides: [task.env_name=button-press-v3]
    final_eval_variants: {held_out_goals: [task.variants_seed=1], fresh_goals: [task.goals=uniform]}
  reach_uniform_goals:          # sensitivity: the goals as the papers' envs draw them, afresh every reset over the
    task: metaworld             # task's reset space (fancy_gym/meta/metaworld_adapter.py make_metaworld:
    num_steps: 400              # _freeze_rand_vec = False), where the issue's MT1 arms draw one of 50 variants;
    mps: [bmp_metaworld, prodmp_metaworld_reference]   # every evaluation's goals are then held out
    metric: success_rate
    overrides: [task.env_name=reach-v3, task.goals=uniform]
    final_eval_variants: {}
  hopper_jump:
    task: hopper_jump_sparse
    num_steps: 250
    mps: [bmp_hopper, prodmp_hopper_reference]
    metric: max_height
    overrides: [task.num_threads=1]   # one physics thread per run (runs go two at once; Meta-World's envs have no threads)
    final_eval_variants: {}     # the hopper's context is its start noise: every evaluation's is held out
    published: &hopper_published     # the TOP-ERL paper's figure, its hopper jump panel (the sparse task, IQM of max height)
      csv: docs/results/published/top_erl_results.csv
      panel: hopper_jump
      methods: [TCE, BBRL, TOP-ERL]
  hopper_jump_observation:      # sensitivity: TCE_RL's policy input (the whole reset observation, unnormalised)
    task: hopper_jump_sparse    # where fancy_gym's context_mask (the hopper_jump arm) is the issue's context
    num_steps: 250
    mps: [prodmp_hopper_reference]   # the reference's MP only: the arm asks whether the input matters there
    metric: max_height
    overrides: [task.num_threads=1, task.context=observation, algo.policy.normalize_context=false]
    final_eval_variants: {}
    published: *hopper_published
  hopper_jump_bmp_hold:         # sensitivity: the BMP's spline over the reference ProDMP's tau (0.8 s), then held
    task: hopper_jump_sparse    # (mp.bmp.BMP hold_after): the hopper_jump arm's BMP spans all 2 s, so its initial
    num_steps: 250              # policy's plans move too slowly to leave the floor high (docs/results/task_suite)
    mps: [bmp_hopper]
    metric: max_height
    overrides: [task.num_threads=1, mp.hold_after=0.8]
    final_eval_variants: {}
    published: *hopper_published
  hopper_jump_bmp_fine:         # sensitivity: the BMP over all 2 s with 13 control points, knots 0.2 s apart as in
    task: hopper_jump_sparse    # the hold arm (the hopper_jump arm's 7 are 0.5 s apart): which of the two, the finer
    num_steps: 250              # knots or the held end, makes the hold arm's BMP jump (benchmarks/hopper_mp_capacity.py:
    mps: [bmp_hopper]           # both jump when the weights are searched directly)
    metric: max_height
    overrides: [task.num_threads=1, mp.num_basis=13]
    final_eval_variants: {}
    published: *hopper_published
  hopper_jump_reference_schedules:   # sensitivity: TCE_RL's learning-rate decay, to 0.01 over its agent's total_iterations
    task: hopper_jump_sparse    # (mprl/rl/agent/abstract_agent.py, unset in the hopper cfgs: 10000), where the hopper_jump
    num_steps: 250              # arm decays to 0 over its own 125 iterations (ours); the reference's MP only. The
    mps: [prodmp_hopper_reference]   # Meta-World runs take the reference's horizons already
    metric: max_height
    overrides: [task.num_threads=1, algo.lr_horizon=10000, algo.lr_end_factor=0.01]
    final_eval_variants: {}
    published: *hopper_published
  hopper_jump_dense:
    task: hopper_jump
    num_steps: 250
    mps: [bmp_hopper, prodmp_hopper_reference]
    metric: max_height
    overrides: [task.num_threads=1]
    final_eval_variants: {}
sizes:
  short:                        # the pipeline end to end: 2 iterations of 4 episodes per run
    iterations: 2
    seeds: [0]
    only: [reach, hopper_jump]
    final_eval_episodes: 4
    overrides: [budget=full, algo.num_envs=2, algo.episodes_per_env=2, eval_every=1, num_eval=4,
                checkpoint_every=1, num_threads=1, progress=false]
  medium:                       # the issue's runs: 2 seeds x 2 MPs x 6 tasks at 2 M interactions, and the sensitivity arms'
    only: [reach, push, pick_place, door_open, button_press, reach_uniform_goals, hopper_jump, hopper_jump_observation,
           hopper_jump_bmp_hold, hopper_jump_bmp_fine, hopper_jump_reference_schedules]  # not the dense hopper
    interactions: 2.0e6         # Meta-World: 16 episodes x 400 steps per iteration -> 313; hopper: 64 x 250 -> 125
    launcher: local             # 2 runs at once, 1 thread each
    sweep_root: docs/results/task_suite
    results_dir: docs/results/task_suite
    metric_source: eval
    final_eval_episodes: 256
    final_eval_jobs: 2
    overrides: [budget=full, eval_every=10, checkpoint_every=10, num_threads=1, progress=false]
hydra:
  run:
    dir: logs/experiments/task_suite/${size}
  job:
    chdir: false
