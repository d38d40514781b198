# Step 2.1, one network per failure case (s21_case1 .. s21_case5 set `cases` to [N]):
# three camera experts + LiDAR_full + soft gate + head (paper: lr 1e-4, alpha 0.002, beta 0).
network: s21
per_case: true
lr: 1.0e-4
alpha: 0.002
beta: 0.0
