# Step 1.2: distil the s11 gate into G^L (KD T = 2, weight 0.9; student MSE on g_L = sum g_i r_i).
network: lidar_gate
objective: distill_lidar_gate
needs: [s11]
lr: 1.0e-3
kd_temperature: 2.0
