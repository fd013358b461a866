# flip_libero recipe defaults. Every field of flip_rl/config.py can be overridden on the command line,
# Hydra-style: `python recipes/flip_libero.py preset=paper env.tasks=[0,1,5] action.train.steps=2000`.
# `preset` names a preset of flip_rl.config.PRESETS (tiny: CPU, minutes; paper: FLIP's settings, GPU).
preset: tiny
# the stages to run, in order; finished stages are skipped on a rerun (delete run_dir/stages/<stage>.json to redo)
stages: [collect, annotate, train_autoencoder, train_action, train_dynamics, train_value, train_policy,
  evaluate_modules, long_horizon, eval, report]
# opt-in stages, run only when named: stages=[train_ladder_policies,ladder] trains one policy per variant the
# ladder.rows need (run_dir/policy_<variant>) and evaluates the acting ladder (run_dir/ladder/ladder.md)
optional_stages: [train_ladder_policies, ladder]
# the stages a preset runs when stages= is not given (other presets: `stages` above)
preset_stages:
  ladder_task5: [collect, annotate, train_autoencoder, train_action, train_dynamics, train_value,
    train_ladder_policies, evaluate_modules, ladder, report]
