# Precision check (issue #6): the baseline trained and evaluated in fp32 with the contiguous
# layout, to compare with the profile's precision and layout (cpu: fp32 + channels_last; paper: bf16
# autocast + channels_last) over seeds (make table-precision).
extends: baseline
precision: 32-true
channels_last: false
