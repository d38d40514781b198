# Is the profile's schedule sufficient (docs/design.md section 8)? three_cameras trained with twice its epochs;
# make fitness compares its test MSE with three_cameras's seed spread.
extends: three_cameras
schedule_factor: 2
