# Is the profile's schedule sufficient (docs/design.md section 8)? single_camera trained with twice its epochs;
# make fitness compares its test MSE with single_camera's seed spread.
extends: single_camera
schedule_factor: 2
