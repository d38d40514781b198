# A meaningful result on 2 CPU cores: `make table2` from nothing, data included, within 45 minutes.
# bf16 autocast + channels_last train about 2.2x faster than fp32 on a CPU with AVX-512 BF16 / AMX;
# on a CPU without native bf16 the suite falls back to fp32 and says so.
seeds: [0]
data: {train: 8000, val: 600, test: 1500, seed: 0, maps_train: 16, maps_val: 3, maps_test: 4}
train: {batch_size: 64, epochs: 8, samples_per_bin: 500, precision: bf16-mixed, channels_last: true}
