# Step 1.1 without the negative-entropy loss (beta = 0): the paper says the selection then
# collapses onto the left, center and rightmost windows.
extends: s11
beta: 0.0
