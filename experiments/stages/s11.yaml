# Step 1.1: five LiDAR window experts + soft gate + head (paper: Adam lr 1e-3, alpha 0.001, beta 0.0016).
network: s11
lr: 1.0e-3
alpha: 0.001
beta: 0.0016
