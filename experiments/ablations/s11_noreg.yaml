# Section IV-D: step 1.1 with alpha = beta = 0 (neither the sparsity nor the negative-entropy loss).
extends: s11
alpha: 0.0
beta: 0.0
