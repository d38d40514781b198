# CI: the whole pipeline in a few minutes on 2 CPU cores.
seeds: [0]
data: {train: 400, val: 120, test: 120, seed: 0, maps_train: 4, maps_val: 2, maps_test: 2}
train: {batch_size: 32, epochs: 2, samples_per_bin: 32}
