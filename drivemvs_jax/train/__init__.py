"""Training: optimiser groups and schedules, sharding, train state, checkpoints, step, loop.

  optim       default_optim_config(), build_optimizer(cfg, params, total_steps) -> (tx, lr_fns)
  sharding    initialize_distributed, check_layout, make_mesh, state_shardings, shard_batch,
              jit_train_step
  state       TrainState, create_train_state
  checkpoint  Checkpointer (state + Grain iterator + config), resolve_init, load_params
  step        train_step / make_train_step, make_eval_step
  builder     build_training(config, batch_shapes, mesh): the step the loop and bench share
  loop        train_and_evaluate(config, workdir)
"""
