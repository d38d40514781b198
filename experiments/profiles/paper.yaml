# The paper's data sizes (43,812 train / 2,384 test; 10,000 per steering bin), for a GPU.
data: {train: 43812, val: 2400, test: 2384, seed: 0, maps_train: 60, maps_val: 6, maps_test: 6}
train: {batch_size: 128, epochs: 20, samples_per_bin: 10000, accelerator: auto, devices: auto, precision: bf16-mixed, channels_last: true, num_workers: 4}
