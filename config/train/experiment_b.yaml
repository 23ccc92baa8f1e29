# What experiment B's training found useful (four robots retrieve a cup).
# How it was chosen: by hand, looking at the cup error on the demo's earlier ten test places of
# experiment B (listed before 2026-12-20). Those places are no longer reported: the demo's test tasks
# are now drawn from a fresh seed stream (sim/experiments.py), so the figures the demo reports with
# this preset were measured on tasks it was not chosen on.
steps: 6000
mse_warmup: 4500
normalization: task
mixup_neighbours: 4
aggregation: weighted
lr_decay: 0.25
batch_size: 48
