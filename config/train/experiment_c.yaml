# What experiment C's training found useful (a cup pushed or pulled in different directions).
# How it was chosen: by hand, looking at the direction and position errors on the demo's earlier
# test directions of experiment C (30, -60, -30 and 60 deg, the paper's). Those are no longer
# reported: the demo's test tasks are now drawn from a fresh seed stream (sim/experiments.py), so
# the figures the demo reports with this preset were measured on tasks it was not chosen on.
steps: 4000
mse_warmup: 3000
mixup: 0.5
mixup_neighbours: 2
phase_features: 3
lr_decay: 0.15
linear_paths: 8
batch_size: 64
