# Fig. 8(a): the MMEN architecture trained end to end in one stage, on cases 1-5 mixed, as the
# end-to-end baselines are (lr 1e-3). Training relaxes the main gate's choice to its softmax:
# every expert runs and the head sees [sum_i g_i v_i, g]; validation and test take the argmax
# and run only the chosen expert, exactly like `mmen`. The sparsity loss (s21's alpha) pushes
# the soft gate towards the one-hot choices it is tested with. The s21 networks are needed
# only to score its choices the way Table I scores the main gate (gate_acc_caseN).
network: mmen
gate_relaxation: soft
cases: [1, 2, 3, 4, 5]
needs: [s21_case1, s21_case2, s21_case3, s21_case4, s21_case5]
lr: 1.0e-3
alpha: 0.002
