# CI check of the multi-process path the paper profile can take on GPUs: the tiny profile
# trained with DDP on 2 CPU processes (gloo). Not part of the matrix.
data: {train: 240, val: 60, test: 80, seed: 0, maps_train: 2, maps_val: 1, maps_test: 1}
train: {batch_size: 8, epochs: 2, samples_per_bin: 8, eval_batch_size: 64, strategy: ddp, devices: 2}
