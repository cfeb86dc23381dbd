"""The public API of a run, one module per question:

    config        ReproduceConfig, the shipped presets (`presets/*.toml`), config files, user terrains
    policies      policy specs (baselines, demonstrators, checkpoints with their z_demo, a fixed action)
    evaluate      the evaluation seeds, trials and their metrics
    jobs          training and fine-tuning jobs a worker runs alone, the episodes they read
    fixed_action  the fixed-action baseline's grid search
    reproduce     `Pipeline`: the stages of `excavrl reproduce`, and `summarize_evaluation`
    plan          the predicted wall time of a run on N workers
    commands      one function per learning command of the CLI (train, fine-tune, evaluate)

The seed ranges of every use of the testbed are in `runtime.seeds`.
"""
