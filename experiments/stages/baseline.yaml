# Baseline (BL): the four features concatenated, trained end to end on cases 1-5 mixed.
network: baseline
cases: [1, 2, 3, 4, 5]
