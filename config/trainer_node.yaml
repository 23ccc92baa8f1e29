# trainer_node parameters: ~/train fits a model on `dataset` and writes `output` atomically
trainer_node:
  ros__parameters:
    robots: robots_c.yaml     # robot-set file the dataset was recorded for
    dataset: demonstrations   # folder of MCAP bags (as recorder_node writes them)
    output: model.safetensors
    method: blend             # blend | binary | acnmp
    steps: 2000
    seed: 0
    batch_size: 32
    learning_rate: 0.001
    lr_decay: 0.0             # final share of the steps over which the learning rate falls to 0 (0: constant)
    eval_every: 100           # progress messages and cancel checks happen at evaluations
    acnmp_lambda: 1.0
    validation_fraction: 0.2  # share of bags held out to choose the step kept (0: train on all, keep the last)
    refit: true               # after choosing the step count on held-out bags, refit on all
    mixup: 1.0                # share of samples mixing two paired demonstrations
    mse_warmup: 500           # first steps fit the means by squared error
    isolate_std: false        # in those steps the std's likelihood trains only the std's own output weights
    mixup_neighbours: 0       # mix each demonstration only with its k nearest (0: with any)
    normalization: state      # state | task | centred (deviations from the mean demonstration)
    aggregation: mean         # mean | weighted (encoders pool observations by a learned score)
    phase_features: 0         # sin/cos frequencies of the phase for the decoders (0: the phase alone)
    linear_paths: 0           # phase bumps of a linear path beside each encoder and decoder (0: none)
    encoder_layers: [32, 64, 64, 128, 256, 128]   # the paper's appendix
    decoder_layers: [512, 216, 128, 32]
    threads: 1                # torch CPU threads
    save_on_cancel: false
    resume: true              # ~/train continues a killed training from <output>.training
