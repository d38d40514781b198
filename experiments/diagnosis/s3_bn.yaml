# Diagnosis (f): step 3 with the experts' BatchNorm statistics kept from their stages (s13's LiDAR expert,
# s21_case2's camera experts). MMEN trains each expert on the sub-batch the main gate routes to it, a handful
# of samples for a camera, and s3 re-estimates BatchNorm's statistics from those; here they stay in eval mode
# (their scale and shift, and every weight, still train). Everything else as s3.
extends: s3
frozen_bn: [lidar_expert, cam_experts]
