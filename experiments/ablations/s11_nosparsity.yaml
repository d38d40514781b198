# Step 1.1 without the sparsity loss (alpha = 0): the paper says the gate is then less confident.
extends: s11
alpha: 0.0
