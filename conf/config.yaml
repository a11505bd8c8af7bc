# erl.train: episodic RL with movement primitives.
#   python -m erl.train                                  # default: small TCE + BMP job
#   python -m erl.train mp=prodmp algo=bbrl task=box_pushing_dense budget=full   # reference batch sizes
#   python -m erl.train -m mp=bmp,promp,prodmp seed=0,1,2,3   # 12-run sweep
# Schemas: erl/run/config.py (unknown keys / wrong types fail before any work starts).
defaults:
  - base_config
  - mp: bmp
  - algo: tce
  - task: box_pushing_dense
  - logger: [csv]
  - collector: local
  - budget: small
  - optional specialize: ${algo}_${task}
  - _self_

name: default
seed: 0
device: cpu
num_eval: 32

hydra:
  callbacks:
    preflight:              # a multirun checks every job's config before the first starts (erl.run.preflight)
      _target_: erl.run.preflight.SweepPreflight
  # one run per directory: <algo>_<mp>_<task>, then every override that changes what is trained
  # (erl.run.rundir.override_suffix: e.g. ",algo.policy_lr=0.001"), then the seed
  run:
    dir: logs/${name}/${hydra:runtime.choices.algo}_${hydra:runtime.choices.mp}_${hydra:runtime.choices.task}${erl_overrides:${hydra:overrides.task}}/seed_${seed}
  sweep:
    dir: logs/${name}
    subdir: ${hydra:runtime.choices.algo}_${hydra:runtime.choices.mp}_${hydra:runtime.choices.task}${erl_overrides:${hydra:overrides.task}}/seed_${seed}
  job:
    chdir: false
  # a run's directory may be another live run's, which its lock refuses: erl.train writes Hydra's
  # record (.hydra/) itself once it holds the lock (erl.run.rundir.write_hydra_record), and the
  # job's log file opens at its first line, so that a refused job writes nothing there
  output_subdir: null
  job_logging:
    handlers:
      file:
        delay: true
  help:
    app_name: erl.train
    # the groups a user picks from, listed by hand: Hydra's $APP_CONFIG_GROUPS would also list
    # the schemas (schema/*) and the experiments' configs that share conf/
    # (tests/erl/test_config.py checks that this list matches conf/<group>/*.yaml)
    template: |-
      ${hydra.help.header}
      == Configuration groups ==
      Compose your configuration from these groups (group=option):

      mp: bmp, bmp_hopper, bmp_metaworld, prodmp, prodmp_hopper_reference, prodmp_metaworld_reference, prodmp_reference, promp
      algo: bbrl, bbrl_reference, tce, tce_reference, top_erl
      task: box_pushing_dense, box_pushing_friction_change, box_pushing_mass_change, box_pushing_random_init_dense, box_pushing_random_init_temporal_sparse, box_pushing_random_init_temporal_spatial_sparse, box_pushing_temporal_sparse, box_pushing_temporal_spatial_sparse, hopper_jump, hopper_jump_sparse, metaworld, via_point
      logger: csv, mcap, none, rerun, tensorboard, wandb
      budget: full, small
      collector: local, multiprocess, ray

      logger takes a list for several (logger=[rerun,mcap]); metrics.csv is always written.
      Live views: logger.rerun.spawn=true, or logger.rerun.stream=rerun+http://HOST:9876/proxy.
      collector=multiprocess (or ray) splits each batch's episodes over collector.workers workers,
      with the same results as local.
      A sweep: -m mp=bmp,prodmp seed=0,1 runs one job after another; add hydra/launcher=local
      for 2 at once (joblib) or hydra/launcher=slurm for a cluster.

      == Config ==
      Override anything in the config (foo.bar=value)

      $CONFIG

      ${hydra.help.footer}
