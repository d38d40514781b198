# Fig. 8(b): step 2.1 without the sparsity loss (alpha = 0; beta is already 0), one network per case.
extends: s21
alpha: 0.0
