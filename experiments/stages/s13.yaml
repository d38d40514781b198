# Step 1.3, "LiDAR with gating": frozen G^L from s12, crop, LiDAR expert + head.
network: lidar_gating
needs: [s12]
init: {lidar_gate: "s12:"}
frozen: [lidar_gate]
lr: 1.0e-3
