# A meaningful result on 2 CPU cores. fp32 on every machine: bf16 autocast trains about 2.2x faster
# where the CPU has AVX-512 BF16 / AMX, but the same command must give the same table on any CPU
# (and fp32 trained the camera networks far more reproducibly: docs/calibration.md, "The schedule").
# 16 epochs: 8 were not enough for the camera networks (docs/calibration.md).
# 24,000 training frames from 48 maps: with 8,000 from 16 both reference networks were limited by the
# data, and LiDAR stayed too close to one camera (docs/calibration.md, "Round 3"). Results: SEEDS="0 1 2".
data: {train: 24000, val: 600, test: 1500, seed: 0, maps_train: 48, maps_val: 3, maps_test: 4}
train: {batch_size: 64, epochs: 16, samples_per_bin: 500, precision: 32-true, channels_last: true}
robustness: {test_samples: 500}  # of 1500: 56 evaluations per network (clean, 11 corruptions x 5 severities)
