# Diagnosis (c): s13's LiDAR expert and head cropping where the s11 teacher's gate points,
# against where its student G^L points (what the distillation of step 1.2 costs).
network: lidar_gating
objective: diagnose
diagnosis: teacher_crop
needs: [s11, s13]
