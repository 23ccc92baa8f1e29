# The paper's method as published (Aktas et al., RA-L 2024): p drawn uniformly, the Gaussian likelihood
# from the first step, states scaled by each dimension's mean and std, the appendix's network sizes,
# mean pooling, the phase alone as the decoders' input, no mixup, the likelihood's std as it comes
# (no calibration on held-out demonstrations). The paper states neither learning
# rate, batch size nor step count: those are TrainConfig's defaults. Not chosen on any data.
method: blend
mixup: 0.0
mse_warmup: 0
isolate_std: false
normalization: state
aggregation: mean
phase_features: 0
linear_paths: 0
calibrate_std: false
encoder_layers: [32, 64, 64, 128, 256, 128]
decoder_layers: [512, 216, 128, 32]
