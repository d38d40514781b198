# A meaningful result on 2 CPU cores. fp32 on every machine: bf16 autocast trains about 2.2x faster
# where the CPU has AVX-512 BF16 / AMX, but the same command must give the same table on any CPU
# (and fp32 trained the camera networks far more reproducibly: docs/calibration.md, "The schedule").
# 16 epochs: 8 were not enough for the camera networks (docs/calibration.md).
# 44,000 training frames from 88 maps, about the paper's 43,812: with 8,000 from 16 and then 24,000 from 48
# the reference networks were limited by the data, and LiDAR stayed too close to one camera (docs/calibration.md,
# rounds 3 and 4). The first 48 maps are round 3's, the test split is unchanged. 1,200 validation frames from
# 6 maps (was 600 from 3) so that the best-on-val checkpoint is chosen on more of the building. SEEDS="0 1 2".
data: {train: 44000, val: 1200, test: 1500, seed: 0, maps_train: 88, maps_val: 6, maps_test: 4}
train: {batch_size: 64, epochs: 16, samples_per_bin: 500, precision: 32-true, channels_last: true}
robustness: {test_samples: 500}  # of 1500: 56 evaluations per network (clean, 11 corruptions x 5 severities)
