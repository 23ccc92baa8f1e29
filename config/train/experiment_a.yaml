# What experiment A's training found useful (the base and the pen arm around an obstacle).
# How it was chosen: by hand, looking at the transfer error on the demo's earlier test tasks of
# experiment A (the two obstacle configurations listed before 2026-12-20). Those tasks are no longer
# reported: the demo's test tasks are now drawn from a fresh seed stream (sim/experiments.py), so the
# figures the demo reports with this preset were measured on tasks it was not chosen on.
steps: 4000
mse_warmup: 4000
isolate_std: true
mixup: 1.0
normalization: centred
lr_decay: 0.25
encoder_layers: [64, 64, 64, 16]
decoder_layers: [128, 128, 128]
batch_size: 64
linear_paths: 8
