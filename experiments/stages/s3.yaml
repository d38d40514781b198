# Step 3: MMEN. LiDAR gate and expert from s13, camera experts from s21_case2 (LiDAR off),
# main gate from s22; both gates frozen; trained on all five cases (paper: lr 1e-4).
network: mmen
cases: [1, 2, 3, 4, 5]
needs: [s13, s21_case2, s22]
init:
  lidar_gate: "s13:lidar_gate"
  lidar_expert: "s13:lidar_expert"
  cam_experts: "s21_case2:features.cam_experts"
  main_gate: "s22:"
frozen: [lidar_gate, main_gate]
lr: 1.0e-4
