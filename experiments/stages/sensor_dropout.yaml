# Sensor Dropout (Liu et al. 2017): clean inputs, its own feature-block dropout over the
# 15 non-empty sensor subsets, auxiliary loss lambda ||y_subset - stopgrad(y_full)||^2.
network: sensor_dropout
sd_lambda: 0.1
