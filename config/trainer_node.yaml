# trainer_node parameters: ~/train fits a model on `dataset` and writes `output` atomically.
# The training and search settings below are corr-transfer train's (corr_transfer/model/config.py),
# each at its default; with recipe auto, those set away from their defaults are kept, the rest searched.
trainer_node:
  ros__parameters:
    robots: robots_c.yaml     # robot-set file the dataset was recorded for
    dataset: demonstrations   # folder of MCAP bags (as recorder_node writes them)
    output: model.safetensors
    recipe: auto              # auto (cross-validated search) | a preset of config/train/ | a YAML file
    predictor: network        # network | head | gp | head+network (auto chooses among them)
    method: blend
    steps: 2000
    seed: 0
    batch_size: 32
    learning_rate: 0.001
    lr_decay: 0.0
    max_observations: 10
    targets_per_sample: 10
    grid_size: 128
    acnmp_lambda: 1.0
    eval_every: 100
    eval_observations: 5
    validation_fraction: 0.2
    min_demos_for_validation: 4
    device: auto
    calibrate_std: true
    refit: true
    mixup: 1.0
    mixup_parts: 2
    mixup_neighbours: 0
    mse_warmup: 500
    isolate_std: false
    encoder_layers: [32, 64, 64, 128, 256, 128]
    decoder_layers: [512, 216, 128, 32]
    aggregation: mean
    phase_features: 0
    linear_paths: 0
    normalization: state
    search_budget: 300.0
    search_trials: 24
    folds: 3
    search_confirm: 3
    search_jobs: 2
    study_storage: ""
    study_name: ""
    threads: 1                # torch CPU threads
    save_on_cancel: false
    resume: true              # ~/train continues a killed training from <output>.training
