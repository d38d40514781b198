# Step 2.1 with the gated sensor features concatenated into the head (NetGated's form) instead of
# summed as equation 4's mixture, one network per case: compared with s21_caseN in the ablation table.
extends: s21
network: s21_concat
