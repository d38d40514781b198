# CI: the whole pipeline in a few minutes on 2 CPU cores (numbers mean nothing at this size).
data: {train: 240, val: 24, test: 40, seed: 0, maps_train: 2, maps_val: 1, maps_test: 1}
train: {batch_size: 16, epochs: 2, samples_per_bin: 8, eval_batch_size: 64}
drive: {starts_per_map: 1, duration_s: 6.0, takeover_s: 1.0}
robustness: {test_samples: 16}  # a check of the pipeline (every network x 56 evaluations), not a measurement
