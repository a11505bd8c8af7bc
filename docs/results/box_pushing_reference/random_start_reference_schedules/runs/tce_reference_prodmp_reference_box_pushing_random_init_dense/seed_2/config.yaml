mp:
  _target_: mp.prodmp.ProDMP
  num_basis: 8
  duration: null
  alpha: 10.0
  alpha_phase: 3.0
  width_factor: 3.0
  num_basis_outside: 0
  relative_goal: false
  weights_scale: 0.3
  goal_scale: 0.3
  auto_scale_basis: true
  num_grid_steps: 100
  t0: 0.0
  clamp_times: false
  pre_compute_length_factor: 5.0
  interpolate_closed_forms: true
  tau: null
algo:
  name: tce
  num_envs: 38
  episodes_per_env: 4
  policy_lr: 0.0003
  critic_lr: 0.001
  weight_decay: 5.0e-05
  policy_epochs: 50
  critic_epochs: 50
  policy_minibatches: 1
  critic_minibatches: 1
  lr_decay: true
  lr_horizon: 10000
  lr_end_factor: 0.01
  max_grad_norm: null
  trust_region: kl
  mean_bound: 0.05
  cov_bound: 0.0005
  trust_region_coeff: 1.0
  clip_eps: 0.2
  entropy_schedule: linear
  target_entropy: 0.0
  entropy_horizon: 7500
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
    activation: leaky_relu
    init_std: 1.0
    min_std: 0.0001
    contextual_cov: false
    output_gain: 0.01
    normalize_context: true
    full_cov: true
  critic:
    _target_: erl.nets.value.make_value_net
    hidden:
    - 256
    - 256
    activation: leaky_relu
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
  _target_: tasks.box_pushing.BoxPushingEnv
  reward: dense
  random_start: true
  num_threads: 1
  action_mode: pd
  clip_torque: true
  settle_steps: 5
  change: none
  change_steps:
  - 20
  - 70
  change_factor:
  - 0.2
  - 0.5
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
name: experiments_box_pushing_reference
seed: 2
device: cpu
iterations: 329
num_threads: 1
eval_every: 10
num_eval: 32
checkpoint_every: 10
resume: null
extend: false
progress: false
