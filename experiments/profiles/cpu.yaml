# A meaningful result on 2 CPU cores: `make table2` from nothing within 45 minutes.
seeds: [0]
data: {train: 12000, val: 1500, test: 1500, seed: 0, maps_train: 24, maps_val: 4, maps_test: 4}
train: {batch_size: 64, epochs: 6, samples_per_bin: 400}
