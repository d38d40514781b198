# Is the profile's schedule sufficient (docs/design.md section 8)? lidar_only trained with twice its epochs;
# make fitness compares its test MSE with lidar_only's seed spread.
extends: lidar_only
schedule_factor: 2
