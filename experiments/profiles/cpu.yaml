# A meaningful result on 2 CPU cores. fp32 on every machine: bf16 autocast trains about 2.2x faster
# where the CPU has AVX-512 BF16 / AMX, but the same command must give the same table on any CPU
# (and fp32 trained the camera networks far more reproducibly: docs/calibration.md, "The schedule").
# 16 epochs: 8 were not enough for the camera networks (docs/calibration.md).
seeds: [0]
data: {train: 8000, val: 600, test: 1500, seed: 0, maps_train: 16, maps_val: 3, maps_test: 4}
train: {batch_size: 64, epochs: 16, samples_per_bin: 500, precision: 32-true, channels_last: true}
robustness: {test_samples: 500}  # of 1500: 56 evaluations per network (clean, 11 corruptions x 5 severities)
