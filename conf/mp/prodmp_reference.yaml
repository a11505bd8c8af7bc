# ProDMP as TCE's reference computes it for box pushing: MP_PyTorch 0.1.4 built by TCE_RL's
# mprl/util/util_mp.py::get_mp from mprl/config/box_push_random_init/tcp/entire/shared.yaml params.mp.args
# (bbrl/entire/shared.yaml gives the same values where it sets them). Same positions and velocities as
# mp_pytorch to rounding (tests/mp/test_prodmp_reference.py). Values equal to mp.prodmp.ProDMP's
# defaults are noted in comments, not restated:
#   alpha_phase: 3.0         # shared.yaml params.mp.args.alpha_phase
#   width_factor: 3.0        # shared.yaml params.mp.args.basis_bandwidth_factor
#   num_basis_outside: 0     # shared.yaml params.mp.args.num_basis_outside
#   relative_goal: false     # shared.yaml params.mp.args.relative_goal
#   duration: null           # the task's 2.0 s = shared.yaml params.mp.args.tau
#   the goal is learned      # shared.yaml params.mp.args.disable_goal: false (ProDMP always learns it)
defaults:
  - /schema/mp/prodmp@_here_
  - _self_
num_basis: 8                       # shared.yaml params.mp.args.num_basis
alpha: 10.0                        # shared.yaml params.mp.args.alpha
auto_scale_basis: true             # shared.yaml params.mp.args.auto_scale_basis
weights_scale: 0.3                 # shared.yaml params.mp.args.weights_scale
goal_scale: 0.3                    # shared.yaml params.mp.args.goal_scale
num_grid_steps: 100                # tau / dt = 2.0 / 0.02: shared.yaml params.mp.args.dt, the grid step of mp_pytorch's ProDMPBasisGenerator
pre_compute_length_factor: 5.0     # util_mp.py::get_mp: ProDMPBasisGenerator(pre_compute_length_factor=5)
interpolate_closed_forms: true     # mp_pytorch 0.1.4 ProDMPBasisGenerator.general_solution_values: y1, y2 and the goal basis interpolated too
