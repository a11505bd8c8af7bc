mp:
  _target_: mp.prodmp.ProDMP
  num_basis: 8
  duration: null
  alpha: 10.0
  alpha_phase: 3.0
  width_factor: 5.0
  num_basis_outside: 0
  relative_goal: true
  weights_scale: 0.1
  goal_scale: 0.1
  auto_scale_basis: true
  num_grid_steps: 400
  t0: 0.0
  clamp_times: false
  pre_compute_length_factor: 5.0
  interpolate_closed_forms: true
  tau: null
algo:
  name: tce
  num_envs: 16
  episodes_per_env: 1
  policy_lr: 0.0003
  critic_lr: 0.0003
  weight_decay: 0.0
  policy_epochs: 50
  critic_epochs: 50
  policy_minibatches: 1
  critic_minibatches: 1
  lr_decay: true
  lr_horizon: 7600
  lr_end_factor: 0.01
  max_grad_norm: null
  trust_region: kl
  mean_bound: 0.005
  cov_bound: 0.0005
  trust_region_coeff: 1.0
  clip_eps: 0.2
  entropy_schedule: linear
  target_entropy: 0.0
  entropy_horizon: 7600
  kinodynamic: none
  kinodynamic_coeff: 1.0
  kinodynamic_scale: absolute
  max_vel: null
  max_acc: null
  bound_acc: false
  replan_every: null
  condition_on: measured
  policy:
    _target_: erl.nets.policy.make_policy
    hidden:
    - 128
    - 128
    activation: relu
    init_std: 1.0
    min_std: 1.0e-05
    contextual_cov: false
    output_gain: 0.01
    normalize_context: true
    full_cov: true
  critic:
    _target_: erl.nets.value.make_value_net
    hidden:
    - 128
    - 128
    activation: relu
    normalize_input: true
    output_gain: 1.0
  loss:
    _target_: erl.algos.tce.TCELoss
    num_points: 25
    interval: 4
    gamma: 1.0
    lmbda: 0.95
    normalize_advantages: true
    noise_std: 0.0001
    noise_rule: relative
    relative_noise: 0.0001
    entropy_coeff: 0.0
    double: true
    append_phase: true
    decision_mps: null
    mdp_reward: false
task:
  _target_: tasks.metaworld.MetaWorldEnv
  env_name: reach-v3
  duration: 5.0
  variants_seed: 0
  success_at: last
  context: mask
  goals: variants
logger:
  csv:
    _target_: erl.run.metrics.MetricsLogger
    filename: metrics.csv
  rerun: null
  mcap: null
  tensorboard: null
  wandb: null
collector:
  kind: local
  workers: 2
  threads_per_worker: 1
  address: null
  bind: 127.0.0.1
name: experiments_task_suite
seed: 0
device: cpu
iterations: 313
num_threads: 1
eval_every: 10
num_eval: 32
checkpoint_every: 10
resume: null
extend: false
progress: false
