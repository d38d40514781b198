# Section 8's failure-sensitivity property: the baseline trained on clean data only (case 0);
# its worst failure case over its clean test MSE must be >= 1.3 for the failures to matter.
extends: baseline
cases: [0]
