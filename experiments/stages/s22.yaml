# Step 2.2: the main gate, student of the five s21 teachers (KD T = 4, weight 0.9; student CE on argmax labels).
network: main_gate
objective: distill_main_gate
cases: [1, 2, 3, 4, 5]
needs: [s21_case1, s21_case2, s21_case3, s21_case4, s21_case5]
lr: 1.0e-3
kd_temperature: 4.0
