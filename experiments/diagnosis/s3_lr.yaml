# Diagnosis (f): step 3 at the learning rate of steps 1 and 2 (1e-3) instead of the paper's 1e-4.
# Step 3's head is new; it must learn anew to read the experts' features and g_L (diagnosis f
# compares this stage's test MSE per case with s3's). Everything else as s3: same start, same frozen gates.
extends: s3
lr: 1.0e-3
