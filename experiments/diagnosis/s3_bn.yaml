# Diagnosis (f): step 3 with the camera experts' BatchNorm statistics kept from s21_case2. MMEN trains each
# expert on the sub-batch the main gate routes to it, a handful of samples for a camera, and s3 re-estimates
# BatchNorm's statistics from those; here the camera experts' stay in eval mode (their scale and shift, and
# every weight, still train). The LiDAR expert's sub-batch is most of the batch, so it is left as in s3.
extends: s3
frozen_bn: [cam_experts]
