# TrainConfig's own defaults (corr_transfer/model/config.py), unchanged: what `--recipe defaults` trains
# and the first trial of `--recipe auto`'s search.
{}
