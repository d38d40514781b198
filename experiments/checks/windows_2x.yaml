# Is the profile's schedule sufficient (docs/design.md section 8)? windows trained with twice its epochs;
# make fitness compares its test MSE with windows's seed spread.
extends: windows
schedule_factor: 2
