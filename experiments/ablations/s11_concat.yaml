# Step 1.1 with the gated window features concatenated into the head (the earlier reading of
# section III-B) instead of summed as equation 4's mixture: compared with s11 in the ablation table.
extends: s11
network: s11_concat
