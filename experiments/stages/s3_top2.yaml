# Beyond the paper: MMEN with its main gate's two largest choices (mmx_bench/nets/topk.py), trained as
# step 3 is: the same parts, both gates frozen, the same cases and learning rate.
extends: s3
network: mmen_top2
